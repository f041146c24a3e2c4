//! The configuration a run was recorded with (its run metadata): the scenario, the limits and
//! the robot parameters, parsed as their files would be, so a replay or a plot of a recording
//! judges it by what it ran with.

use std::path::Path;

/// A configuration file stored in a recording's run metadata (`KEY` = `scenario_toml`,
/// `limits_toml`, `robot_toml`), parsed as `FILE#WHAT` for its error messages; `None` when the
/// recording does not carry it.
fn recorded<T>(
    contents: &crate::recording::RecordingContents,
    key: &str,
    what: &str,
    parse: impl Fn(&Path, &str) -> Result<T, devices::config::ConfigError>,
) -> Result<Option<T>, devices::config::ConfigError> {
    let Some(text) = contents.metadata.get("run").and_then(|m| m.get(key)) else { return Ok(None) };
    parse(&std::path::PathBuf::from(format!("{}#{what}", contents.path.display())), text).map(Some)
}

/// The scenario a recording was made with.
pub fn recorded_scenario(contents: &crate::recording::RecordingContents) -> Result<Option<crate::scenario::Scenario>, devices::config::ConfigError> {
    recorded(contents, "scenario_toml", "scenario", crate::scenario::Scenario::from_toml_str)
}

/// The limits a recording was made with.
pub fn recorded_limits(contents: &crate::recording::RecordingContents) -> Result<Option<safety::Limits>, devices::config::ConfigError> {
    recorded(contents, "limits_toml", "limits", safety::Limits::from_toml_str)
}

/// The robot parameters a recording was made with.
pub fn recorded_robot(contents: &crate::recording::RecordingContents) -> Result<Option<devices::RobotParams>, devices::config::ConfigError> {
    recorded(contents, "robot_toml", "robot", devices::RobotParams::from_toml_str)
}
