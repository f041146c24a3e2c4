//! The documented exit statuses (README "Exit statuses") of the real binary: 0 done, 1 a negative
//! result (a campaign run failed, a fault that never fired), 2 bad input, 3 aborted safely
//! (tests/cli_signals.rs), 4 e-stop; `replay` of a file that is not MCAP is bad input.

use std::path::PathBuf;
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_subretinal");

mod common;

fn scratch(name: &str) -> PathBuf {
    common::scratch("exit", name)
}

fn subretinal(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().expect("run subretinal")
}

fn code_and_stderr(out: &Output) -> (Option<i32>, String) {
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn bad_input_exits_2_and_names_what_is_wrong() {
    let dir = scratch("bad-input");
    let limits = dir.join("limits.toml");
    std::fs::write(&limits, include_str!("../specs/limits.toml").replace("kappa = 0.8", "kappa = 0.0")).expect("write limits");
    let limits = limits.to_string_lossy().into_owned();
    let cases: [(&[&str], &str); 5] = [
        (&["run", "--limits", &limits, "--no-recording"], "control.kappa"),
        (&["run", "--fault", "link.loss:duration_s=-1@t=5", "--no-recording"], "duration_s"),
        (&["run", "--fault", "calibration.outliers:count=2.5@phase=calibration+1", "--no-recording"], "whole number"),
        (&["kin", "fk", "--motors", "1,2"], "expected 5"),
        (&["campaign", "--jobs", "0", "--quick"], "--jobs 0"),
    ];
    for (args, expected) in cases {
        let (code, stderr) = code_and_stderr(&subretinal(args));
        assert_eq!(code, Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(expected), "{args:?}: {stderr:?} does not name {expected:?}");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
}

#[test]
fn replay_of_a_file_that_is_not_mcap_exits_2() {
    let dir = scratch("replay");
    let file = dir.join("random.mcap");
    let bytes: Vec<u8> = (0..4096u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect();
    std::fs::write(&file, bytes).expect("write");
    let (code, stderr) = code_and_stderr(&subretinal(&["replay", &file.to_string_lossy()]));
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("not an MCAP recording"), "{stderr}");
}

#[test]
fn a_fault_whose_trigger_never_comes_is_not_a_silent_success() {
    let dir = scratch("never-fired");
    let out = subretinal(&["run", "--perception", "surrogate", "--no-recording", "--fault", "encoder.bias@t=100000", "--out", &dir.to_string_lossy()]);
    let (code, stderr) = code_and_stderr(&out);
    assert_eq!(code, Some(1), "{stderr}");
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).expect("summary")).expect("json");
    assert_eq!(summary["faults_not_fired"].as_array().map(Vec::len), Some(1), "{summary}");
}

#[test]
fn an_emergency_stop_exits_4_and_a_campaign_with_a_failed_run_exits_1() {
    let dir = scratch("estop");
    // A motor running away during the approach is cut off (e-stop), whatever else trips first.
    let out = subretinal(&["run", "--perception", "surrogate", "--no-recording", "--fault", "motor.runaway@phase=approach+3", "--out", &dir.to_string_lossy()]);
    let (code, stderr) = code_and_stderr(&out);
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).expect("summary")).expect("json");
    assert_eq!(summary["final_state"], "estop", "{summary}");
    assert_eq!(code, Some(4), "{stderr}");

    // The same fault expected (wrongly) to be caught by SR-CAL: the campaign's run fails.
    let campaign = dir.join("failing.toml");
    std::fs::write(
        &campaign,
        "name = \"failing\"\ndescription = \"a run that fails its expectation\"\n\n[[case]]\nfault = \"motor.runaway\"\ntrigger = \"phase=approach+3\"\nseeds = [1]\nexpect_detected_by = [\"SR-CAL\"]\n",
    )
    .expect("write campaign");
    let out = subretinal(&["campaign", "--campaign", &campaign.to_string_lossy(), "--jobs", "1", "--out", &dir.join("campaign").to_string_lossy()]);
    let (code, stderr) = code_and_stderr(&out);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("1 of 1 runs failed"), "{stderr}");
}
