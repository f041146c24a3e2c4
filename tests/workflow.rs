//! End-to-end runs of the workflow on the simulator (SPEC §7, §10): nominal runs of every
//! scenario reach the target depth, runs are deterministic, phase timeouts abort safely, and the
//! recording reads back.

mod common;

use subretinal::control_core::procedure::{run_quiet, RunConfig, RunSummary};
use subretinal::scenario::{Scenario, BUILTIN_SCENARIOS};

fn config(scenario: &str, seed: u64) -> RunConfig {
    common::builtin_config(scenario, seed, &[])
}

fn run(scenario: &str, seed: u64) -> RunSummary {
    run_quiet(&config(scenario, seed)).expect("run")
}

/// 20 seeded nominal runs: every scenario twice, the nominal one six times. Each must end done
/// with the true final depth within ±10 µm of the target and the RCM deviation ≤ 50 µm.
#[test]
fn twenty_nominal_runs_reach_the_target_depth() {
    let mut jobs: Vec<(String, u64)> = Vec::new();
    // The built-in surrogate-perception scenarios; the image-pipeline ones are tested apart.
    for (name, _) in
        BUILTIN_SCENARIOS.iter().filter(|(n, _)| Scenario::builtin(n).is_some_and(|(s, _)| s.perception == subretinal::scenario::PerceptionMode::Surrogate))
    {
        jobs.push((name.to_string(), 11));
        jobs.push((name.to_string(), 12));
    }
    for seed in [21, 22, 23, 24] {
        jobs.push(("nominal".to_string(), seed));
    }
    assert_eq!(jobs.len(), 20);
    let results: Vec<(String, u64, RunSummary)> = std::thread::scope(|s| {
        let handles: Vec<_> =
            jobs.chunks(10).map(|chunk| s.spawn(move || chunk.iter().map(|(n, seed)| (n.clone(), *seed, run(n, *seed))).collect::<Vec<_>>())).collect();
        handles.into_iter().flat_map(|h| h.join().expect("worker")).collect()
    });
    for (name, seed, s) in &results {
        let depth = s.true_final_depth_um.expect("a final depth");
        println!(
            "{name:<15} seed {seed}: {} final {depth:.1} um (estimate {:.1}) target {:.0} um, max d_rcm {:.2} um, {:.1} s simulated",
            s.outcome,
            s.final_depth_um.unwrap_or(f64::NAN),
            s.target_depth_um,
            s.max_d_rcm_um,
            s.simulated_s
        );
        assert_eq!(s.outcome, subretinal::control_core::procedure::Outcome::Done, "{name} seed {seed}: {:?}", s.abort_reason);
        assert!(s.trips.is_empty(), "{name} seed {seed}: false trips {:?}", s.trips);
        assert!((depth - s.target_depth_um).abs() <= 10.0, "{name} seed {seed}: final depth {depth} um vs target {}", s.target_depth_um);
        assert!(s.max_d_rcm_um <= 50.0, "{name} seed {seed}: d_rcm {}", s.max_d_rcm_um);
        assert_eq!(s.perception, "surrogate");
        let names: Vec<&str> = s.phases.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(names, ["approach", "trocar_registration", "rcm", "calibration", "awaiting_approval", "insertion", "hold", "retract", "done"]);
    }
}

#[test]
fn same_seed_same_digest_different_seed_different_digest() {
    let a = run("nominal", 5);
    let b = run("nominal", 5);
    let c = run("nominal", 6);
    assert_eq!(a.digest, b.digest);
    assert_eq!(a.true_final_depth_um, b.true_final_depth_um);
    assert_ne!(a.digest, c.digest);
}

/// Every phase with a time budget, squeezed below what it needs, times out into Abort and ends
/// in a safe state.
#[test]
fn every_phase_timeout_aborts_into_a_safe_state() {
    type Squeeze = fn(&mut subretinal::scenario::Timeouts);
    let cases: [(&str, Squeeze); 6] = [
        ("approach", |t| t.approach_s = 1.0),
        ("rcm", |t| t.rcm_s = 5.0),
        ("calibration", |t| t.calibration_s = 2.0),
        ("insertion", |t| t.insertion_s = 2.0),
        ("hold", |t| t.hold_s = 0.5),
        ("retract", |t| t.retract_s = 2.0),
    ];
    for (phase, squeeze) in cases {
        let mut c = config("nominal", 3);
        squeeze(&mut c.scenario.timeouts);
        let s = run_quiet(&c).expect("run");
        println!("{phase}: {} in {} ({:?})", s.outcome, s.final_state, s.abort_reason);
        assert_eq!(s.outcome, subretinal::control_core::procedure::Outcome::Aborted, "{phase}");
        assert!(s.safe_state_reached, "{phase}: ended in {}", s.final_state);
        assert!(s.phases.iter().any(|p| p.name == phase), "{phase} was never entered");
        assert!(s.phases.iter().any(|p| p.name == "abort_hold"), "{phase}: no abort");
        assert!(s.abort_reason.as_deref().unwrap_or("").contains("timeout"), "{phase}: {:?}", s.abort_reason);
    }
}

#[test]
fn invalid_scenarios_are_rejected_with_file_key_and_reason() {
    let (_, nominal) = Scenario::builtin("nominal").unwrap();
    let path = std::path::Path::new("specs/scenarios/bad.toml");
    let unknown = nominal.replace("needle = \"30g\"", "needle = \"30g\"\nneedel_gauge = 30");
    let e = Scenario::from_toml_str(path, &unknown).unwrap_err().to_string();
    assert!(e.contains("bad.toml") && e.contains("needel_gauge"), "{e}");
    let negative = nominal.replace("step_um = 20.0", "step_um = -5.0");
    let e = Scenario::from_toml_str(path, &negative).unwrap_err().to_string();
    assert!(e.contains("insertion.step_um") && e.contains("(0, 30]"), "{e}");
    let deep = nominal.replace("target_depth_um = 200.0", "target_depth_um = 240.0");
    let s = Scenario::from_toml_str(path, &deep).unwrap();
    let e = s.validate_against(path, &safety::Limits::builtin(), &devices::EyeParams::builtin()).unwrap_err().to_string();
    assert!(e.contains("target_depth_um") && e.contains("RPE"), "{e}");
    // And a run with it never moves: SR-CONFIG at load.
    let mut c = config("nominal", 1);
    c.scenario = s;
    let summary = run_quiet(&c).unwrap();
    assert_eq!(summary.outcome, subretinal::control_core::procedure::Outcome::Aborted);
    assert_eq!(summary.trips.first().map(|t| t.requirement.as_str()), Some("SR-CONFIG"));
    assert!(summary.max_tip_speed_mm_s < 1e-9, "the robot moved");
}

/// The calibration phase runs the scenario's micro-trajectory and solver (SPEC §6): every
/// method on both trajectories calibrates within the SR-CAL limits and the run reaches its
/// target; an unknown trajectory or method is refused with file and key.
#[test]
fn calibration_phase_runs_each_method_on_each_trajectory() {
    use perception::handeye::Method;
    for method in Method::ALL {
        for trajectory in [1u8, 2] {
            let mut c = config("nominal", 7);
            c.scenario.calibration.method = method;
            c.scenario.calibration.trajectory = trajectory;
            let summary = run_quiet(&c).expect("run");
            let cal = summary.calibration.as_ref().expect("calibration summary");
            let record = cal.run.expect("calibration record");
            println!(
                "{} #{trajectory}: mean {:.2} um, max {:.2} um, {} of {} volumes, {:.1} s simulated, {:.3} s wall",
                method.name(),
                cal.mean_error_um,
                cal.max_error_um,
                record.localized,
                record.volumes,
                record.simulated_s,
                record.wall_s
            );
            assert!(cal.accepted && summary.outcome == subretinal::control_core::procedure::Outcome::Done, "{} #{trajectory}: {summary:?}", method.name());
            assert_eq!((record.method, record.trajectory, record.captures, record.localized), (method, trajectory, 32, 32));
            assert!(record.volumes >= record.captures);
            let error = (summary.true_final_depth_um.expect("depth") - summary.target_depth_um).abs();
            assert!(error <= 10.0, "{} #{trajectory}: {error:.1} um off the target", method.name());
        }
    }
    let (_, nominal) = Scenario::builtin("nominal").unwrap();
    let path = std::path::Path::new("specs/scenarios/bad.toml");
    let e = Scenario::from_toml_str(path, &format!("{nominal}\n[calibration]\ntrajectory = 3\n")).unwrap_err().to_string();
    assert!(e.contains("bad.toml") && e.contains("calibration.trajectory"), "{e}");
    let e = Scenario::from_toml_str(path, &format!("{nominal}\n[calibration]\nmethod = \"icp\"\n")).unwrap_err().to_string();
    assert!(e.contains("bad.toml") && e.contains("icp"), "{e}");
}

/// The recording of a run has every channel, monotonic log times, and the summary's final depth
/// equals the last estimate recorded during the insertion.
#[test]
fn recording_reads_back_with_every_channel() {
    let dir = std::env::temp_dir().join(format!("subretinal-rec-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("run.mcap");
    let c = config("nominal", 7);
    let recorder = subretinal::cli::recording_glue::start(&path, &c, "name = \"nominal\"", true).unwrap();
    let outcome = subretinal::control_core::procedure::run_procedure(&c, &recorder, &mut |_| true, &mut |_| false).unwrap();
    let summary = outcome.summary.clone();
    drop(outcome);
    let (file, dropped) = subretinal::cli::recording_glue::finish(recorder, &summary).unwrap();
    assert_eq!(dropped, 0);
    let contents = subretinal::recording::read_recording(std::path::Path::new(&file)).unwrap();
    for topic in ["/robot/state", "/safety/status", "/tip/pose", "/tf", "/workflow/transitions", "/perception/estimates", "/scene", "/summary"] {
        assert!(contents.message_count(topic) > 0, "no messages on {topic}");
    }
    assert!(subretinal::recording::check_monotonic_log_times(&contents));
    assert!(contents.metadata.contains_key("run"));
    let insertion = contents.phases().into_iter().find(|p| p.name == "insertion").expect("insertion phase");
    let insertion_end = insertion.end;
    let last = contents.estimates.iter().filter(|e| e.t <= insertion_end + 1e-9).filter_map(|e| e.depth).last().expect("an insertion estimate");
    let final_depth = summary.final_depth_um.expect("final depth") * 1e-6;
    assert!((last - final_depth).abs() < 1e-9, "last insertion estimate {last} vs summary {final_depth}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A moved eye during the hand-eye calibration is caught: back at the first capture's tip
/// position the ILM height must not have changed by more than SR-CAL's eye-motion limit, so the
/// eye sinking 45 µm away from the needle refuses the calibration (no proof, a clear reason, a
/// safe state) while 10 µm does not. (Moving 45 µm toward a needle at its stand-off trips
/// SR-DEPTH first.)
#[test]
fn a_moved_eye_during_calibration_refuses_the_calibration() {
    use subretinal::campaign::faults::{FaultCatalogue, FaultSpec};
    let catalogue = FaultCatalogue::builtin();
    for (dz_um, refused) in [(-45.0, true), (-10.0, false)] {
        let mut c = config("nominal", 3);
        c.faults = vec![FaultSpec::parse(&format!("eye.translate:dx_um=0,dy_um=0,dz_um={dz_um},duration_s=2@phase=calibration+5"), &catalogue).expect("fault")];
        let summary = run_quiet(&c).expect("run");
        let record = summary.calibration.as_ref().and_then(|cal| cal.run).expect("calibration record");
        println!("eye moved {dz_um} um: {} ({:?}), measured retina drift {:.1} um", summary.outcome, summary.abort_reason, record.retina_drift_um);
        assert!(summary.safe_state_reached);
        if refused {
            assert_eq!(summary.outcome, subretinal::control_core::procedure::Outcome::Aborted);
            assert_eq!(summary.trips.first().map(|t| t.requirement.as_str()), Some("SR-CAL"));
            assert!(summary.abort_reason.as_deref().is_some_and(|r| r.contains("eye moved")), "{:?}", summary.abort_reason);
            assert!(!summary.calibration.as_ref().is_some_and(|cal| cal.accepted));
            assert!(!summary.phases.iter().any(|p| p.name == "insertion"));
        } else {
            assert_eq!(summary.outcome, subretinal::control_core::procedure::Outcome::Done, "{:?}", summary.abort_reason);
        }
    }
}
