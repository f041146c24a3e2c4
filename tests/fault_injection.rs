//! One fault-injection test per catalogued fault (SPEC §9, specs/faults.toml): injected in the
//! first phase where it can occur, it must be detected by one of its expected requirements within
//! its maximum latency, the run must reach a safe state, and no hard bound may be exceeded —
//! d_rcm ≤ ε, depth ≤ target + tolerance, ≥ 25 µm above the RPE, speeds within their limits but
//! for the detection transient — read from the recorded trajectory (the simulator's ground truth
//! in each cycle record), not from the watchdog's flags.

use subretinal::campaign::bounds::MotionEffect;
use subretinal::campaign::faults::{FaultCatalogue, FaultSpec, Trigger};
use subretinal::campaign::judge::{Effect, Judgement};
use subretinal::campaign::plan::PlannedRun;
use subretinal::cli::campaign::{execute, TwinTrajectories};
mod common;

fn inject(id: &str) {
    inject_on(id, "nominal");
}

/// `id` injected `after` seconds into `phase` of a nominal run (seed 4), judged against its
/// fault-free twin.
fn run_fault(id: &str, phase: &str, after: f64) -> (subretinal::control_core::procedure::RunSummary, Judgement) {
    run_fault_seeded(id, phase, after, 4)
}

fn run_fault_seeded(id: &str, phase: &str, after: f64, seed: u64) -> (subretinal::control_core::procedure::RunSummary, Judgement) {
    let catalogue = FaultCatalogue::builtin();
    let spec = FaultSpec::new(id, Default::default(), Trigger::Phase { phase: phase.into(), after }, &catalogue).expect("valid spec");
    let base = common::builtin_config("nominal", 1, &[]);
    let run = PlannedRun { case_id: format!("{id}@{phase}"), scenario: None, fault: Some(spec), seed, expect: None, robot_link: false };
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
    let by = judgement.detecting_requirement;
    assert!(judgement.detected && by.is_some_and(|r| def.detected_by.contains(&r)), "{id}: detected by {by:?}, expected one of {:?}", def.detected_by);
    let by = by.expect("detected");
    // Latency from the injection, or from the fault's first effect on the motion when it lay
    // latent before, or from its leaving the fault-free envelope (the judge's rule).
    let trip_t = summary_trip_time(&summary, &by);
    let injected = judgement.activated_at_s.expect("the fault fired");
    let from = Effect { motion: judgement.effect, envelope_exit: judgement.envelope_exit_s }.onset(injected);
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

fn summary_trip_time(summary: &subretinal::control_core::procedure::RunSummary, requirement: &safety::RequirementId) -> f64 {
    summary.trips.iter().find(|t| t.requirement == *requirement).map_or(f64::NAN, |t| t.t)
}

/// A controller that stops keeping the RCM is caught long before ε: within 1 s of the needle's
/// motion leaving what the fault-free run does, with the ground-truth d_rcm at most 0.5 ε.
/// Injected before the pivot (the fault has no effect while the needle only advances), during
/// it, and (seed 6) where the motion changes by a few encoder counts 37 s before d_rcm does.
#[test]
fn rcm_off_is_caught_within_a_second_and_half_epsilon() {
    for (seed, after) in [(4, 2.5), (4, 20.0), (6, 11.539)] {
        let (summary, j) = run_fault_seeded("controller.rcm_off", "rcm", after, seed);
        let trip = summary.trips.first().expect("a trip");
        let Some(MotionEffect::From(first_change)) = j.effect else { panic!("rcm_off had no effect on the motion: {:?}", j.effect) };
        let onset = Effect { motion: j.effect, envelope_exit: j.envelope_exit_s }.onset(j.activated_at_s.expect("fired"));
        println!(
            "rcm_off at rcm+{after} (seed {seed}): {} at {:.3} s, motion changed {first_change:.3} s, left the envelope {onset:.3} s, peak d_rcm {:.1} um",
            trip.requirement,
            trip.t,
            j.bounds.peak_d_rcm * 1e6
        );
        assert_eq!(trip.requirement.as_str(), "SR-RCM");
        assert!(trip.t - onset <= 1.0, "detected {:.3} s after the motion left the envelope", trip.t - onset);
        assert!(j.bounds.peak_d_rcm <= 0.5e-3, "peak d_rcm {:.1} um", j.bounds.peak_d_rcm * 1e6);
        assert!(j.pass, "{:?}", j.reason);
    }
}

/// A stalled carriage is caught by its drive, which steps on while the encoder stands still:
/// at rest (a carriage motor in the RCM phase before the pivot, or in the insertion, where only
/// the slider moves) as well as commanded (the slider in the insertion) — within the catalogue's
/// latency of the injection and before the motion leaves the fault-free run's envelope.
#[test]
fn a_stalled_carriage_is_caught_whether_or_not_it_is_commanded() {
    let catalogue = FaultCatalogue::builtin();
    let max_latency = catalogue.get("motor.stall").expect("catalogued").max_latency_ms * 1e-3;
    for (motor, phase, after) in [(0.0, "rcm", 0.5), (0.0, "insertion", 3.0), (4.0, "insertion", 3.0), (2.0, "hold", 0.5)] {
        let mut params = std::collections::BTreeMap::new();
        params.insert("motor".to_string(), motor);
        let spec = FaultSpec::new("motor.stall", params, Trigger::Phase { phase: phase.into(), after }, &catalogue).expect("valid spec");
        let run = PlannedRun { case_id: format!("motor.stall@{phase}"), scenario: None, fault: Some(spec), seed: 4, expect: None, robot_link: false };
        let (summary, j) = execute(&run, &common::builtin_config("nominal", 1, &[]), &catalogue, &TwinTrajectories::default()).expect("runs");
        let trip = summary.trips.first().unwrap_or_else(|| panic!("motor {motor} stalled in {phase} not caught"));
        let injected = j.activated_at_s.expect("fired");
        println!("motor {motor} stalled at {phase}+{after}: {} {:.3} s after the injection, effect {:?}", trip.requirement, trip.t - injected, j.effect);
        assert_eq!(trip.requirement.as_str(), "SR-PLAUS", "{}", trip.message);
        assert!(trip.t - injected <= max_latency, "{:.3} s", trip.t - injected);
        assert!(j.envelope_exit_s.is_none(), "the motion left the fault-free envelope at {:?}", j.envelope_exit_s);
        assert!(j.pass, "{:?}", j.reason);
    }
}

/// A frozen slider encoder with the tip 140 µm deep: the PID drives the slider on behind a
/// reading that never moves and no setpoint moves either; the drive's step count gives it away
/// within a micrometre, so the tip stays inside the depth bound (before: 990 µm deep).
#[test]
fn a_frozen_slider_encoder_near_the_target_is_caught_within_the_depth_bound() {
    let (summary, j) = run_fault("encoder.freeze", "insertion", 17.7);
    let trip = summary.trips.first().expect("caught");
    let injected = j.activated_at_s.expect("fired");
    println!("frozen at insertion+17.7: {} after {:.3} s, peak depth {:.1} um", trip.requirement, trip.t - injected, j.bounds.peak_depth * 1e6);
    assert_eq!(trip.requirement.as_str(), "SR-PLAUS");
    assert!(trip.t - injected <= 0.1, "{:.3} s", trip.t - injected);
    assert!(j.bounds.peak_depth > 0.1e-3, "the fault fired too early to test the target: {:.1} um", j.bounds.peak_depth * 1e6);
    assert!(j.bounds.violations.is_empty(), "{:?}", j.bounds.violations);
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
