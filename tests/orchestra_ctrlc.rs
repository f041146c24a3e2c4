//! Ctrl-C during an orchestrated run reaches the control core as an abort: the procedure
//! leaves by its abort path into a safe state and still returns its summary (nothing lost).
//! A test binary of its own: the signal flag is process-wide.

use subretinal::control_core::procedure::{run_procedure_in, RunConfig, RunMode};
use subretinal::scenario::Scenario;

#[test]
fn ctrl_c_aborts_an_orchestrated_run_safely() {
    let (scenario, _) = Scenario::builtin("nominal").expect("built-in scenario");
    let config = RunConfig {
        scenario_path: "specs/scenarios/nominal.toml".into(),
        scenario,
        robot: devices::RobotParams::builtin(),
        limits: safety::Limits::builtin(),
        eye: devices::EyeParams::builtin(),
        seed: 4,
        faults: Vec::new(),
    };
    subretinal::recording::install_ctrlc_flush().expect("signal handler");
    let sink = subretinal::control_core::engine::NullSink;
    let mode = RunMode::ORCHESTRATED.with_abort_on_signal();
    let signaller = std::thread::spawn(|| {
        std::thread::sleep(std::time::Duration::from_millis(300));
        // SAFETY: raising a signal whose handler (installed above) only sets an atomic flag.
        unsafe { libc::raise(libc::SIGINT) };
    });
    let outcome = run_procedure_in(&config, &sink, &mut |_| true, &mut |_| false, mode).expect("run");
    signaller.join().expect("signaller");
    let s = outcome.summary;
    println!("{} in {}: {:?} after {:.1} s simulated", s.outcome, s.final_state, s.abort_reason, s.simulated_s);
    assert!(subretinal::recording::ctrlc_requested());
    assert_eq!(s.outcome, subretinal::control_core::procedure::Outcome::Aborted);
    assert!(s.safe_state_reached);
    assert_eq!(s.abort_reason.as_deref(), Some("operator abort: SIGINT received"));
    assert!(outcome.engine.transitions.iter().any(|t| t.reason == "operator abort (signal)"), "no operator abort among the transitions");
}
