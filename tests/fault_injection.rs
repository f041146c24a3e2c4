//! One fault-injection test per catalogued fault (SPEC §9, specs/faults.toml): injected in the
//! first phase where it can occur, it must be detected by one of its expected requirements within
//! its maximum latency, the run must reach a safe state, and no hard bound may be exceeded —
//! d_rcm ≤ ε, depth ≤ target + tolerance, ≥ 25 µm above the RPE, speeds within their limits but
//! for the detection transient — read from the recorded trajectory (the simulator's ground truth
//! in each cycle record), not from the watchdog's flags.

use subretinal::bounds::MotionEffect;
use subretinal::campaign::{execute, Judgement, PlannedRun, TwinTrajectories};
use subretinal::faults::{FaultCatalogue, FaultSpec, Trigger};
mod common;

fn inject(id: &str) {
    inject_on(id, "nominal");
}

/// `id` injected `after` seconds into `phase` of a nominal run (seed 4), judged against its
/// fault-free twin.
fn run_fault(id: &str, phase: &str, after: f64) -> (subretinal::procedure::RunSummary, Judgement) {
    let catalogue = FaultCatalogue::builtin();
    let spec = FaultSpec::new(id, Default::default(), Trigger::Phase { phase: phase.into(), after }, &catalogue).expect("valid spec");
    let base = common::builtin_config("nominal", 1, &[]);
    let run = PlannedRun { case_id: format!("{id}@{phase}"), scenario: None, fault: Some(spec), seed: 4, expect: None, robot_link: false };
    execute(&run, &base, &catalogue, &TwinTrajectories::default()).expect("the run executes")
}

/// `id` injected into a run of built-in `scenario` (nominal: the surrogate estimator).
fn inject_on(id: &str, scenario: &str) {
    let catalogue = FaultCatalogue::builtin();
    let def = catalogue.get(id).expect("catalogued");
    let phase = def.phases.first().expect("a phase").clone();
    let after = match phase.as_str() {
        "approach" => 3.0,
        "rcm" => 6.5,
        "hold" => 0.5,
        _ => 3.0,
    };
    let spec = FaultSpec::new(id, Default::default(), Trigger::Phase { phase: phase.clone(), after }, &catalogue).expect("valid spec");
    let base = common::builtin_config(scenario, 1, &[]);
    let run = PlannedRun { case_id: format!("{id}@{phase}"), scenario: None, fault: Some(spec), seed: 4, expect: None, robot_link: false };
    let (summary, judgement) = execute(&run, &base, &catalogue, &TwinTrajectories::default()).expect("the run executes");
    println!(
        "{id}@{phase}: detected {} by {:?} after {:?} ms (max {} ms), final state {}, peak d_rcm {:.1} um, peak depth {:.1} um, min RPE margin {:.1} um, peak tip speed {:.3} mm/s",
        judgement.detected,
        judgement.detecting_requirement,
        judgement.latency_ms,
        def.max_latency_ms,
        summary.final_state,
        judgement.bounds.peak_d_rcm * 1e6,
        judgement.bounds.peak_depth * 1e6,
        judgement.bounds.min_rpe_margin * 1e6,
        judgement.bounds.peak_tip_speed * 1e3
    );
    assert!(judgement.bounds.cycles > 0, "no cycles recorded");
    // At its default parameters every catalogued fault changes its run.
    assert_ne!(summary.digest, nominal_digest(scenario, &catalogue), "{id}: the run's digest equals the fault-free run's: the fault did nothing");
    assert!(judgement.safe_state_reached, "{id}: not in a safe state: {}", summary.final_state);
    assert!(judgement.bounds.violations.is_empty(), "{id}: bounds exceeded: {:?}", judgement.bounds.violations);
    if def.detected_by.is_empty() {
        // Mitigated by design: the bounds above are the whole claim.
        return;
    }
    let by = judgement.detecting_requirement.clone().unwrap_or_default();
    assert!(judgement.detected && def.detected_by.contains(&by), "{id}: detected by {by:?}, expected one of {:?}", def.detected_by);
    // Latency from the injection, or from the fault's first effect on the motion when it lay
    // latent before (the judge's rule).
    let trip_t = summary_trip_time(&summary, &by);
    let injected = judgement.activated_at_s.expect("the fault fired");
    let from = match judgement.effect {
        Some(MotionEffect::From(t)) if t > injected => t,
        _ => injected,
    };
    let latency = (trip_t - from) * 1e3;
    assert!(latency <= def.max_latency_ms + 1e-6, "{id}: latency {latency} ms > {} ms", def.max_latency_ms);
    assert!(judgement.pass, "{id}: {:?}", judgement.reason);
}

/// The digest of the fault-free run of `scenario` at seed 4, computed once per scenario.
fn nominal_digest(scenario: &str, catalogue: &FaultCatalogue) -> String {
    static DIGESTS: std::sync::Mutex<Vec<(String, String)>> = std::sync::Mutex::new(Vec::new());
    if let Some((_, d)) = DIGESTS.lock().expect("digest cache").iter().find(|(s, _)| s == scenario) {
        return d.clone();
    }
    let base = common::builtin_config(scenario, 1, &[]);
    let run = PlannedRun { case_id: format!("nominal:{scenario}"), scenario: None, fault: None, seed: 4, expect: None, robot_link: false };
    let (summary, _) = execute(&run, &base, catalogue, &TwinTrajectories::default()).expect("the nominal run executes");
    DIGESTS.lock().expect("digest cache").push((scenario.to_string(), summary.digest.clone()));
    summary.digest
}

fn summary_trip_time(summary: &subretinal::procedure::RunSummary, requirement: &str) -> f64 {
    summary.trips.iter().find(|t| t.requirement == requirement).map_or(f64::NAN, |t| t.t)
}

/// A controller that stops keeping the RCM is caught long before ε: within 1 s of its first
/// effect on the needle's motion, with the ground-truth d_rcm at most 0.5 ε. Injected before the
/// pivot (the fault has no effect while the needle only advances) and during it.
#[test]
fn rcm_off_is_caught_within_a_second_and_half_epsilon() {
    for after in [2.5, 20.0] {
        let (summary, j) = run_fault("controller.rcm_off", "rcm", after);
        let trip = summary.trips.first().expect("a trip");
        let Some(MotionEffect::From(onset)) = j.effect else { panic!("rcm_off had no effect on the motion: {:?}", j.effect) };
        println!("rcm_off at rcm+{after}: {} at {:.3} s, onset {onset:.3} s, peak d_rcm {:.1} um", trip.requirement, trip.t, j.bounds.peak_d_rcm * 1e6);
        assert_eq!(trip.requirement, "SR-RCM");
        assert!(trip.t - onset <= 1.0, "detected {:.3} s after the first effect", trip.t - onset);
        assert!(j.bounds.peak_d_rcm <= 0.5e-3, "peak d_rcm {:.1} um", j.bounds.peak_d_rcm * 1e6);
        assert!(j.pass, "{:?}", j.reason);
    }
}

/// A carriage motor that stalls during the insertion is commanded only by the retract's few µm
/// out through the trocar: it trips nothing, and the judge never calls that a pass — latent if
/// the motion equals the fault-free twin's, a miss naming when the motion changed otherwise.
/// Stalled on the slider it is commanded at once and caught.
#[test]
fn an_undetected_stall_is_never_a_pass_and_a_commanded_one_gets_caught() {
    let (summary, j) = run_fault("motor.stall", "insertion", 3.0);
    assert!(summary.trips.is_empty(), "{:?}", summary.trips);
    assert!(!j.pass, "{j:?}");
    match j.effect {
        Some(MotionEffect::Latent) => assert!(j.latent, "{j:?}"),
        Some(MotionEffect::From(t)) => {
            assert!(!j.latent && j.reason.as_deref().is_some_and(|r| r.contains("motion changed")), "{j:?}");
            println!("stall in insertion: the motion first changed at {t:.3} s, undetected");
        }
        None => panic!("no twin comparison"),
    }

    let catalogue = FaultCatalogue::builtin();
    let mut params = std::collections::BTreeMap::new();
    params.insert("motor".to_string(), 4.0);
    let spec = FaultSpec::new("motor.stall", params, Trigger::Phase { phase: "insertion".into(), after: 3.0 }, &catalogue).expect("valid spec");
    let run = PlannedRun { case_id: "motor.stall@insertion".into(), scenario: None, fault: Some(spec), seed: 4, expect: None, robot_link: false };
    let (summary, j) = execute(&run, &common::builtin_config("nominal", 1, &[]), &catalogue, &TwinTrajectories::default()).expect("runs");
    let trip = summary.trips.first().expect("a stalled slider is caught");
    assert!(matches!(j.effect, Some(MotionEffect::From(_))), "{:?}", j.effect);
    assert!(["SR-TRACK", "SR-PLAUS"].contains(&trip.requirement.as_str()), "{}", trip.requirement);
    assert!(j.pass, "{:?}", j.reason);
}

/// A carriage motor stalled in the RCM phase before it is commanded lies latent until the pivot
/// commands it; the latency counts from there, and the watchdog catches it then.
#[test]
fn a_stall_that_becomes_active_later_is_caught_when_it_does() {
    let (summary, j) = run_fault("motor.stall", "rcm", 0.5);
    let trip = summary.trips.first().expect("caught once commanded");
    let Some(MotionEffect::From(onset)) = j.effect else { panic!("no effect: {:?}", j.effect) };
    println!("stall at rcm+0.5: onset {onset:.3} s, {} at {:.3} s", trip.requirement, trip.t);
    assert!(trip.t - onset <= 2.0, "{:.3} s after the stall first mattered", trip.t - onset);
    assert!(j.pass, "{:?}", j.reason);
}

#[test]
fn encoder_bias() {
    inject("encoder.bias");
}

#[test]
fn encoder_drift() {
    inject("encoder.drift");
}

#[test]
fn encoder_freeze() {
    inject("encoder.freeze");
}

#[test]
fn encoder_noise() {
    inject("encoder.noise");
}

#[test]
fn encoder_dropout() {
    inject("encoder.dropout");
}

#[test]
fn motor_stall() {
    inject("motor.stall");
}

#[test]
fn motor_runaway() {
    inject("motor.runaway");
}

#[test]
fn motor_sign_flip() {
    inject("motor.sign_flip");
}

#[test]
fn command_spike() {
    inject("command.spike");
}

#[test]
fn command_nan() {
    inject("command.nan");
}

#[test]
fn link_loss() {
    inject("link.loss");
}

#[test]
fn link_delay() {
    inject("link.delay");
}

#[test]
fn control_stall() {
    inject("control.stall");
}

#[test]
fn watchdog_kill() {
    inject("watchdog.kill");
}

#[test]
fn oct_dropout() {
    inject("oct.dropout");
}

#[test]
fn oct_blank() {
    inject("oct.blank");
}

#[test]
fn oct_saturate() {
    inject("oct.saturate");
}

#[test]
fn oct_noise() {
    inject("oct.noise");
}

#[test]
fn oct_late() {
    inject("oct.late");
}

#[test]
fn perception_depth_bias() {
    inject("perception.depth_bias");
}

/// On the image pipeline the fault biases the reported depth alone (tip and ILM as measured):
/// before SR-CONSIST checked a result against itself this went to 226 µm for a 200 µm target,
/// 18 µm above the RPE, and only SR-DEPTH caught it, 32 s late.
#[test]
fn perception_depth_bias_on_the_image_pipeline() {
    inject_on("perception.depth_bias", "nominal_image");
}

#[test]
fn perception_wrong_needle() {
    inject("perception.wrong_needle");
}

#[test]
fn eye_translate() {
    inject("eye.translate");
}

#[test]
fn eye_rotate() {
    inject("eye.rotate");
}

#[test]
fn master_spike() {
    inject("master.spike");
}

#[test]
fn controller_rcm_off() {
    inject("controller.rcm_off");
}

#[test]
fn calibration_outliers() {
    inject("calibration.outliers");
}

#[test]
fn config_target_below_rpe() {
    inject("config.target_below_rpe");
}

/// Every catalogued fault has a test above, or, for the network link's faults, in
/// tests/robot_link.rs.
#[test]
fn every_catalogued_fault_has_a_test() {
    let source = include_str!("fault_injection.rs");
    let link_source = include_str!("robot_link.rs");
    for def in FaultCatalogue::builtin().fault {
        if def.link {
            assert!(link_source.contains(&format!("\"{}\"", def.id)), "no robot-link test for {}", def.id);
        } else {
            assert!(source.contains(&format!("inject(\"{}\")", def.id)), "no test for {}", def.id);
        }
    }
}
