//! Shared setup of the end-to-end tests: a run of a built-in scenario with the built-in robot,
//! limits and eye.

use subretinal::campaign::faults::{FaultCatalogue, FaultSpec};
use subretinal::control_core::procedure::RunConfig;
use subretinal::scenario::Scenario;

/// The run of built-in `scenario` with `seed` and the faults given in `--fault` syntax.
#[allow(dead_code)]
pub fn builtin_config(scenario: &str, seed: u64, faults: &[&str]) -> RunConfig {
    let (scenario, _) = Scenario::builtin(scenario).expect("built-in scenario");
    let catalogue = FaultCatalogue::builtin();
    RunConfig {
        scenario_path: format!("specs/scenarios/{}.toml", scenario.name),
        scenario,
        robot: devices::RobotParams::builtin(),
        limits: safety::Limits::builtin(),
        eye: devices::EyeParams::builtin(),
        seed,
        faults: faults.iter().map(|f| FaultSpec::parse(f, &catalogue).expect("fault spec")).collect(),
    }
}

/// An empty scratch directory for one test of this process: `TMP/subretinal-{prefix}-{name}-{pid}`.
#[allow(dead_code)]
pub fn scratch(prefix: &str, name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("subretinal-{prefix}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

/// Held by a test that must not run beside the others of its binary (libtest runs them on
/// several threads): one measuring wall-clock reactions, or one whose real-time layout
/// (`mlockall`, SCHED_FIFO threads pinned to one CPU) is process-wide.
#[allow(dead_code)]
pub fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    ONE_AT_A_TIME.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}
