//! The recording survives the ways a process ends badly (SPEC §10): Ctrl-C finishes the file
//! and exits 130; a killed process (here SIGABRT, no destructors) leaves every flushed chunk
//! readable. Each case runs in a child process (this test binary re-executed) because signal
//! dispositions and exits are process-wide.

use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;
use subretinal::recording::events::{CycleRecord, RecordEvent, RunMetadata, SceneRecord};
use subretinal::recording::{install_ctrlc_flush, read_recording, Recorder, RecorderOptions};

const CHILD_ENV: &str = "SUBRETINAL_RECORDING_CHILD";
const CYCLES: u64 = 2000;

fn cycle(i: u64) -> CycleRecord {
    CycleRecord {
        cycle: i,
        t: i as f64 * 1e-3,
        phase: "insert",
        mode: "rcm",
        encoders: [0.0; 5],
        setpoint: [0.0; 5],
        tip_w: [0.0, 0.0, -0.01],
        base_w: [0.0, 0.01, 0.01],
        axis_w: [0.0, -0.6, -0.8],
        d_rcm: 1e-6,
        lambda: 0.5,
        tip_speed: 1e-4,
        angular_speed: 0.0,
        slider_speed: 1e-4,
        predicted_depth: f64::NAN,
        depth_margin: f64::NAN,
        true_depth: 1e-4,
        true_rpe_margin: 1e-4,
        true_tip_w: [0.0, 0.0, -0.011],
        true_tip_room: [0.0, 0.0, -0.011],
        true_d_rcm: 1e-6,
        gate_held: false,
        tripped: false,
    }
}

fn start(path: &std::path::Path) -> subretinal::recording::RecorderHandle {
    let metadata = RunMetadata {
        scenario_name: "signals".into(),
        scenario_toml: String::new(),
        limits_toml: String::new(),
        robot_toml: String::new(),
        seed: 3,
        commit: "test".into(),
        perception: "surrogate".into(),
    };
    let scene = SceneRecord {
        globe_radius: 0.012,
        ilm_radius: 0.011,
        target: [0.0, 0.0, -0.011],
        trocar: [0.0, 0.008, 0.008],
        retina_patch: vec![[0.0, 0.0, -0.011]; 7],
        needle_diameter: 3e-4,
        needle_length: 0.03,
        rcm_tolerance: 1e-3,
        target_depth: 200e-6,
    };
    let options = RecorderOptions { queue_capacity: 10_000, flush_interval: Duration::from_millis(20), ..RecorderOptions::default() };
    let (handle, join) = Recorder::start_with(path, metadata, scene, options).expect("start recorder");
    // The child never joins: the process ends by signal or exit.
    std::mem::forget(join);
    handle
}

/// Runs only inside the child process: records, then ends the process as told.
#[test]
fn recording_signals_child_entry() {
    let Ok(spec) = std::env::var(CHILD_ENV) else { return };
    let (mode, path) = spec.split_once(':').expect("mode:path");
    let path = PathBuf::from(path);
    if mode == "ctrlc" {
        install_ctrlc_flush().expect("install handler");
    }
    let handle = start(&path);
    for i in 0..CYCLES {
        handle.record(RecordEvent::Cycle(cycle(i)));
    }
    // Let the writer catch up and close its chunks.
    std::thread::sleep(Duration::from_secs(1));
    match mode {
        "ctrlc" => {
            // SAFETY: raising a signal in our own process.
            unsafe {
                libc::raise(libc::SIGINT);
            }
            // The writer finishes the file and exits the process with 130.
            std::thread::sleep(Duration::from_secs(20));
            panic!("the recorder did not exit after Ctrl-C");
        }
        _ => {
            // No core file in the working tree.
            let none = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
            // SAFETY: setrlimit on our own process with a valid struct.
            unsafe {
                libc::setrlimit(libc::RLIMIT_CORE, &none);
            }
            std::process::abort()
        }
    }
}

fn run_child(mode: &str) -> (std::process::ExitStatus, PathBuf) {
    let dir = std::env::temp_dir().join(format!("subretinal-recording-signals-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join(format!("{mode}.mcap"));
    let exe = std::env::current_exe().expect("test binary");
    let output = Command::new(exe)
        .args(["recording_signals_child_entry", "--exact", "--nocapture", "--test-threads", "1"])
        .env(CHILD_ENV, format!("{mode}:{}", path.display()))
        .output()
        .expect("spawn child");
    (output.status, path)
}

#[test]
fn recording_ctrlc_finishes_the_file_and_exits_130() {
    let (status, path) = run_child("ctrlc");
    assert_eq!(status.code(), Some(130), "child status {status:?}");
    let c = read_recording(&path).expect("read");
    assert!(c.is_complete(), "{:?}", c.truncated);
    assert_eq!(c.cycles.total, CYCLES);
    assert_eq!(c.metadata.get("recorder").and_then(|r| r.get("finished_by")).map(String::as_str), Some("ctrl_c"));
}

#[test]
fn recording_killed_process_leaves_a_readable_prefix() {
    let (status, path) = run_child("abort");
    assert!(!status.success(), "child should have aborted");
    let c = read_recording(&path).expect("a killed recording still reads");
    assert!(!c.is_complete());
    assert!(c.summary_stats.is_none());
    assert_eq!(c.metadata.get("run").and_then(|r| r.get("seed")).map(String::as_str), Some("3"));
    // What the writer flushed before the kill (normally everything: it had a second) reads back
    // in order.
    assert!(c.cycles.total > 0 && c.cycles.total <= CYCLES, "recovered {}", c.cycles.total);
    assert!(c.cycles.cycle.iter().enumerate().all(|(i, &n)| n == i as u64));
}
