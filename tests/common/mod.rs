//! Shared setup of the end-to-end tests: a run of a built-in scenario with the built-in robot,
//! limits and eye.

use subretinal::faults::{FaultCatalogue, FaultSpec};
use subretinal::procedure::RunConfig;
use subretinal::scenario::Scenario;

/// The run of built-in `scenario` with `seed` and the faults given in `--fault` syntax.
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
