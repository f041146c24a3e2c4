//! SIGINT and SIGTERM sent to a real `subretinal run` child: the first aborts the procedure
//! safely and the run still writes its summary and a complete recording; a second one exits at
//! once with 128 + the signal and still finishes the recording; after `kill -9` the recording
//! reads back up to its last chunk and `replay` says how much it recovered.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};
use subretinal::recording::read_recording;

const BIN: &str = env!("CARGO_BIN_EXE_subretinal");

mod common;

fn scratch(name: &str) -> PathBuf {
    common::scratch("signals", name)
}

/// Start `run` (surrogate perception: a whole procedure in a few seconds) and wait until its
/// procedure is under way: the recording has begun (the handler is installed before it).
fn start_run(out: &Path, extra: &[&str]) -> Child {
    let mut child = Command::new(BIN)
        .args(["run", "--perception", "surrogate", "--seed", "3", "--out"])
        .arg(out)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn subretinal run");
    let started = Instant::now();
    let marker = if extra.contains(&"--no-recording") { None } else { Some(out.join("run.mcap")) };
    loop {
        let begun = marker.as_ref().map_or(started.elapsed() > Duration::from_millis(200), |m| m.metadata().map(|md| md.len() > 0).unwrap_or(false));
        if begun {
            break;
        }
        assert!(child.try_wait().expect("poll child").is_none(), "the run ended before it could be signalled");
        assert!(started.elapsed() < Duration::from_secs(60), "the run did not start");
        std::thread::sleep(Duration::from_millis(10));
    }
    // Into the procedure proper (the approach), well before its end.
    std::thread::sleep(Duration::from_millis(300));
    assert!(child.try_wait().expect("poll child").is_none(), "the run ended before it could be signalled");
    child
}

fn signal(child: &Child, signal: libc::c_int) {
    // SAFETY: sending a signal to our own child process by its pid.
    let rc = unsafe { libc::kill(child.id() as libc::pid_t, signal) };
    assert_eq!(rc, 0, "kill failed");
}

fn wait(child: Child) -> (ExitStatus, String) {
    let output = child.wait_with_output().expect("wait for the run");
    let text = format!("{}{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
    (output.status, text)
}

fn summary(out: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(out.join("summary.json")).expect("summary.json written");
    serde_json::from_str(&text).expect("summary.json parses")
}

fn assert_safe_abort(out: &Path, status: ExitStatus, log: &str, signal_name: &str) {
    assert_eq!(status.code(), Some(3), "exit status of a safely aborted run (3); log:\n{log}");
    let s = summary(out);
    assert_eq!(s["outcome"], "aborted", "{s}");
    assert_eq!(s["safe_state_reached"], true, "{s}");
    assert_eq!(s["final_state"], "aborted", "hold and retract, not an e-stop: {s}");
    let reason = s["abort_reason"].as_str().unwrap_or_default();
    assert!(reason.contains(signal_name), "abort reason {reason:?} names {signal_name}");
    let recording = read_recording(&out.join("run.mcap")).expect("recording reads");
    assert!(recording.is_complete(), "recording not finished: {:?}", recording.truncated);
    let recorded = recording.summary.as_ref().expect("the recording carries the summary");
    assert_eq!(recorded["outcome"], "aborted");
    assert!(recording.transitions.iter().any(|t| t.to == "abort_hold"), "no abort_hold transition in the recording");
}

#[test]
fn sigint_aborts_a_lockstep_run_safely_and_keeps_everything() {
    let out = scratch("sigint");
    let child = start_run(&out, &[]);
    signal(&child, libc::SIGINT);
    let (status, log) = wait(child);
    assert_safe_abort(&out, status, &log, "SIGINT");
}

#[test]
fn sigterm_aborts_an_orchestrated_run_safely_and_keeps_everything() {
    let out = scratch("sigterm-orchestrated");
    let child = start_run(&out, &["--orchestrated"]);
    signal(&child, libc::SIGTERM);
    let (status, log) = wait(child);
    assert_safe_abort(&out, status, &log, "SIGTERM");
}

/// The second signal must come while the abort of the first is still under way: on the wall
/// clock (`--realtime`) the abort's hold alone lasts half a second, so 50 ms later it is.
#[test]
fn a_second_signal_exits_at_once_and_still_finishes_the_recording() {
    let out = scratch("second");
    let child = start_run(&out, &["--realtime"]);
    signal(&child, libc::SIGTERM);
    std::thread::sleep(Duration::from_millis(50));
    signal(&child, libc::SIGTERM);
    let (status, log) = wait(child);
    assert_eq!(status.code(), Some(128 + libc::SIGTERM), "exit status after a second SIGTERM; log:\n{log}");
    let recording = read_recording(&out.join("run.mcap")).expect("recording reads");
    assert!(recording.is_complete(), "recording not finished: {:?}", recording.truncated);
    assert_eq!(recording.metadata.get("recorder").and_then(|r| r.get("finished_by")).map(String::as_str), Some("ctrl_c"));
}

#[test]
fn a_second_signal_exits_a_run_without_a_recording() {
    let out = scratch("second-norec");
    let child = start_run(&out, &["--no-recording", "--realtime"]);
    signal(&child, libc::SIGINT);
    std::thread::sleep(Duration::from_millis(50));
    signal(&child, libc::SIGINT);
    let (status, log) = wait(child);
    assert_eq!(status.code(), Some(128 + libc::SIGINT), "log:\n{log}");
}

#[test]
fn after_kill_9_replay_recovers_the_complete_chunks() {
    let out = scratch("kill9");
    // On the wall clock: a lockstep run can finish its whole recording within the wait.
    let mut child = start_run(&out, &["--realtime"]);
    // Past the recorder's first flush (1 s), so at least one chunk is on disk.
    std::thread::sleep(Duration::from_millis(1500));
    child.kill().expect("kill -9");
    let _ = child.wait();
    let recording = read_recording(&out.join("run.mcap")).expect("a truncated recording still reads");
    assert!(!recording.is_complete());
    assert!(recording.cycles.total > 0, "nothing recovered");
    let replay = Command::new(BIN).arg("replay").arg(out.join("run.mcap")).output().expect("replay");
    let text = String::from_utf8_lossy(&replay.stdout);
    assert!(replay.status.success(), "replay of a truncated recording: {text}");
    assert!(text.contains("TRUNCATED") && text.contains("recovered"), "{text}");
}
