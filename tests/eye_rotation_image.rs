//! The eye-rotation check of SR-CONSIST on the image pipeline: the image estimator registers each
//! volume's ILM against a reference volume's (`perception::retina_motion`), and the watchdog turns
//! the retina's slide into the trocar's displacement. An `eye.rotate` during the insertion must
//! trip SR-CONSIST within the fault's latency, with the trocar's estimated displacement near the
//! true one (the rotation is known from the fault), no hard bound exceeded in ground truth; a
//! nominal image run must not trip it.

use nalgebra::{UnitQuaternion, Vector3};
use subretinal::campaign::faults::{FaultCatalogue, FaultSpec};
use subretinal::campaign::plan::PlannedRun;
use subretinal::cli::campaign::{execute, TwinTrajectories};
mod common;

const SEED: u64 = 4;

fn run(fault: Option<&str>) -> (subretinal::control_core::procedure::RunSummary, subretinal::campaign::judge::Judgement) {
    let catalogue = FaultCatalogue::builtin();
    let base = common::builtin_config("nominal_image", SEED, &[]);
    let fault = fault.map(|f| FaultSpec::parse(f, &catalogue).expect("fault spec"));
    let run = PlannedRun { case_id: "eye_rotation_image".into(), scenario: None, fault, seed: SEED, expect: None, robot_link: false };
    execute(&run, &base, &catalogue, &TwinTrajectories::default()).expect("the run executes")
}

/// The trocar's true displacement by a rotation of `angle_deg` about the eye centre and W's y.
fn true_trocar_displacement(angle_deg: f64) -> f64 {
    let eye = devices::EyeModel::new(devices::EyeParams::builtin(), SEED);
    let trocar = eye.trocar();
    let rotation = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), angle_deg.to_radians());
    (rotation * trocar - trocar).norm()
}

#[test]
fn an_eye_rotation_on_the_image_pipeline_trips_sr_consist() {
    let catalogue = FaultCatalogue::builtin();
    let def = catalogue.get("eye.rotate").expect("catalogued");
    let (summary, judgement) = run(Some("eye.rotate@phase=insertion+3"));
    let trip = summary.trips.iter().find(|t| t.requirement.as_str() == "SR-CONSIST").expect("SR-CONSIST tripped");
    let injected = judgement.activated_at_s.expect("the fault fired");
    let latency = (trip.t - injected) * 1e3;
    let truth = true_trocar_displacement(2.0);
    println!(
        "eye.rotate 2 deg: SR-CONSIST after {latency:.0} ms (max {} ms), trocar {:.0} um estimated, {:.0} um true; {}",
        def.max_latency_ms,
        trip.measured * 1e6,
        truth * 1e6,
        trip.message
    );
    assert_eq!(judgement.detecting_requirement.map(|r| r.as_str()), Some("SR-CONSIST"), "{:?}", summary.trips);
    assert!(latency <= def.max_latency_ms, "latency {latency} ms");
    assert!(judgement.safe_state_reached, "not in a safe state: {}", summary.final_state);
    assert!(judgement.bounds.violations.is_empty(), "bounds exceeded: {:?}", judgement.bounds.violations);
    // The trip reads the displacement at the first volume beyond the tolerance: at least the
    // tolerance, and not more than the registration's measured error above the truth (≤ 35 %).
    assert!(trip.measured > 100e-6 && trip.measured < 1.35 * truth, "estimated {} m, true {} m", trip.measured, truth);
}

#[test]
fn a_nominal_image_run_does_not_trip_the_eye_rotation_check() {
    let (summary, judgement) = run(None);
    println!("nominal_image seed {SEED}: {} trips {:?}", summary.final_state, summary.trips);
    assert!(summary.trips.is_empty(), "{:?}", summary.trips);
    assert!(judgement.pass, "{:?}", judgement.reason);
}
