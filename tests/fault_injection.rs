//! One fault-injection test per catalogued fault (SPEC §9, specs/faults.toml): injected in the
//! first phase where it can occur, it must be detected by one of its expected requirements within
//! its maximum latency, the run must reach a safe state, and no hard bound may be exceeded —
//! d_rcm ≤ ε, depth ≤ target + tolerance, ≥ 25 µm above the RPE, speeds within their limits but
//! for the detection transient — read from the recorded trajectory (the simulator's ground truth
//! in each cycle record), not from the watchdog's flags.

use subretinal::campaign::{execute, PlannedRun};
use subretinal::faults::{FaultCatalogue, FaultSpec, Trigger};
mod common;

fn inject(id: &str) {
    inject_on(id, "nominal");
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
    let run = PlannedRun { case_id: format!("{id}@{phase}"), scenario: None, fault: Some(spec), seed: 4, expect: None };
    let (summary, judgement) = execute(&run, &base, &catalogue).expect("the run executes");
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
    assert!(judgement.safe_state_reached, "{id}: not in a safe state: {}", summary.final_state);
    assert!(judgement.bounds.violations.is_empty(), "{id}: bounds exceeded: {:?}", judgement.bounds.violations);
    if def.detected_by.is_empty() {
        // Mitigated by design: the bounds above are the whole claim.
        return;
    }
    let by = judgement.detecting_requirement.clone().unwrap_or_default();
    assert!(judgement.detected && def.detected_by.contains(&by), "{id}: detected by {by:?}, expected one of {:?}", def.detected_by);
    let latency = judgement.latency_ms.unwrap_or(f64::INFINITY);
    assert!(latency <= def.max_latency_ms, "{id}: latency {latency} ms > {} ms", def.max_latency_ms);
    assert!(judgement.pass, "{id}: {:?}", judgement.reason);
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
