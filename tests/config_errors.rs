//! SR-CONFIG at the edges: malformed or out-of-range specs files give an error naming the file,
//! the key and the allowed range.

use devices::RobotParams;
use safety::Limits;
use std::path::Path;

const ROBOT: &str = include_str!("../specs/robot.toml");
const LIMITS: &str = include_str!("../specs/limits.toml");

fn replace_line(text: &str, key: &str, new_line: &str) -> String {
    let mut found = false;
    let out: Vec<String> = text
        .lines()
        .map(|l| {
            if l.trim_start().starts_with(&format!("{key} ")) || l.trim_start().starts_with(&format!("{key}=")) {
                found = true;
                new_line.to_string()
            } else {
                l.to_string()
            }
        })
        .collect();
    assert!(found, "key {key} not in the file");
    out.join("\n")
}

fn robot_error(key: &str, line: &str) -> String {
    RobotParams::from_toml_str(Path::new("specs/robot.toml"), &replace_line(ROBOT, key, line)).unwrap_err().to_string()
}

fn limits_error(key: &str, line: &str) -> String {
    Limits::from_toml_str(Path::new("specs/limits.toml"), &replace_line(LIMITS, key, line)).unwrap_err().to_string()
}

#[test]
fn builtin_files_are_valid() {
    RobotParams::from_toml_str(Path::new("specs/robot.toml"), ROBOT).unwrap();
    Limits::from_toml_str(Path::new("specs/limits.toml"), LIMITS).unwrap();
}

#[test]
fn negative_motor_speed_names_file_key_and_range() {
    let e = robot_error("max_speed", "max_speed = -0.01");
    assert!(e.contains("specs/robot.toml") && e.contains("motors.max_speed") && e.contains("(0, 0.1] m/s"), "{e}");
}

#[test]
fn needle_length_in_millimetres_is_caught() {
    let e = robot_error("needle_length", "needle_length = 30.0");
    assert!(e.contains("geometry.needle_length") && e.contains("(0, 0.1] m"), "{e}");
}

#[test]
fn inverted_travel_is_rejected() {
    let text = replace_line(&replace_line(ROBOT, "travel_min", "travel_min = 0.0"), "travel_max", "travel_max = 0.0");
    let e = RobotParams::from_toml_str(Path::new("specs/robot.toml"), &text).unwrap_err().to_string();
    assert!(e.contains("motors.travel_max") && e.contains("greater than motors.travel_min"), "{e}");
}

#[test]
fn home_outside_travel_is_rejected() {
    let e = robot_error("motors", "motors = [0.004, 0.012, 0.002, 0.001, 0.5]");
    assert!(e.contains("home.motors[4]") && e.contains("[0, 0.03]"), "{e}");
}

#[test]
fn unknown_key_is_rejected_with_its_name() {
    let text = ROBOT.replace("[geometry]\n", "[geometry]\nd_c = 0.01\n");
    let e = RobotParams::from_toml_str(Path::new("specs/robot.toml"), &text).unwrap_err().to_string();
    assert!(e.contains("specs/robot.toml") && e.contains("d_c"), "{e}");
}

#[test]
fn wrong_type_is_a_parse_error_naming_the_file() {
    let e = robot_error("d_a", "d_a = \"twenty\"");
    assert!(e.contains("specs/robot.toml") && e.contains("d_a"), "{e}");
}

#[test]
fn control_rate_out_of_range_names_the_range() {
    let e = limits_error("rate_hz", "rate_hz = 5000.0");
    assert!(e.contains("specs/limits.toml") && e.contains("control.rate_hz") && e.contains("[50, 2000] Hz"), "{e}");
}

#[test]
fn kappa_above_one_is_rejected() {
    let e = limits_error("kappa", "kappa = 1.5");
    assert!(e.contains("control.kappa") && e.contains("(0, 1]"), "{e}");
}

#[test]
fn inside_speed_above_outside_speed_is_rejected() {
    let e = limits_error("tip_inside", "tip_inside = 0.004");
    assert!(e.contains("speed.tip_inside") && e.contains("must not exceed speed.tip_outside"), "{e}");
}

#[test]
fn missing_file_names_the_path() {
    let e = RobotParams::load(Path::new("specs/does-not-exist.toml")).unwrap_err().to_string();
    assert!(e.contains("specs/does-not-exist.toml") && e.contains("cannot read"), "{e}");
}

/// A scenario on the image pipeline at the quarter OCT size, where the pipeline cannot localize
/// the needle, is refused up front with the file, key and range instead of aborting the run
/// later for want of an estimate.
#[test]
fn image_perception_at_quarter_resolution_names_file_key_and_range() {
    let text = include_str!("../specs/scenarios/nominal.toml").replace("perception = \"surrogate\"", "perception = \"image\"");
    let e = subretinal::scenario::Scenario::from_toml_str(Path::new("my_image.toml"), &text).unwrap_err().to_string();
    assert!(e.contains("my_image.toml") && e.contains("oct.a_scans") && e.contains("[256, 1024]"), "{e}");
    // The half size is accepted.
    let half = text.replace("a_scans = 128", "a_scans = 256").replace("b_scans = 32", "b_scans = 64").replace("depth_px = 256", "depth_px = 512");
    subretinal::scenario::Scenario::from_toml_str(Path::new("my_image.toml"), &half).unwrap();
}

/// Flags whose value would make a command run forever or allocate without bound are refused up
/// front with the flag and its range, and a non-zero exit.
#[test]
fn unbounded_flag_values_are_refused_with_their_range() {
    let bin = env!("CARGO_BIN_EXE_subretinal");
    let refused = |args: &[&str]| {
        let out = std::process::Command::new(bin).args(args).output().expect("subretinal runs");
        assert!(!out.status.success(), "{args:?} was accepted");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let jobs = refused(&["campaign", "--quick", "--jobs", "0", "--out", "/tmp/subretinal-jobs0-refused"]);
    assert!(jobs.contains("--jobs 0: must be in [1, 1024]"), "{jobs}");
    let speed = refused(&["pivot", "--speed", "1e-9"]);
    assert!(speed.contains("speed = 0.000000001 deg/s: must be in [0.2034, 30]"), "{speed}");
}

/// A scenario's control rate never loosens the watchdog: the deadlines stay the limits' (seconds
/// from the motion budget), a period longer than a deadline is refused, and a rate whose two
/// command intervals break the budget is refused unless the scenario states its own budget.
#[test]
fn a_scenario_control_rate_keeps_the_deadlines_and_its_motion_budget() {
    use subretinal::scenario::Scenario;
    let limits = Limits::builtin();
    let robot = RobotParams::builtin();
    let (thesis_loop, _) = Scenario::builtin("loop_15ms").expect("built-in scenario");
    let run_limits = thesis_loop.limits_for(limits.clone(), &robot).expect("loop_15ms states the budget it runs under");
    assert_eq!(run_limits.safety.loop_deadline, limits.safety.loop_deadline);
    assert_eq!(run_limits.safety.state_deadline, limits.safety.state_deadline);
    assert_eq!(run_limits.safety.heartbeat_timeout, limits.safety.heartbeat_timeout);
    assert!((run_limits.period() - 0.015).abs() < 1e-6);
    assert!(safety::budget::first_broken(&run_limits).is_none());

    let mut no_budget = thesis_loop.clone();
    no_budget.motion_budget = None;
    let e = no_budget.limits_for(limits.clone(), &robot).unwrap_err().to_string();
    assert!(e.contains("scenario loop_15ms") && e.contains("motion_budget") && e.contains("over the budget"), "{e}");

    let mut too_slow = thesis_loop.clone();
    too_slow.control_rate_hz = Some(50.0);
    let e = too_slow.limits_for(limits, &robot).unwrap_err().to_string();
    assert!(e.contains("control_rate_hz") && e.contains("20.00 ms is longer than safety.loop_deadline"), "{e}");
}
