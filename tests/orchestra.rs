//! The orchestra (SPEC §0, §4): the robot adapter, the OCT adapter, the perception worker, the
//! operator console and the logger as tasks behind bounded channels. On simulated time it must
//! give exactly the lockstep run (same digest); on the wall clock it must be paced by it; an
//! unanswered approval must end in a safe abort, never in an insertion.

mod common;

use subretinal::control_core::procedure::{run_procedure_in, RunConfig, RunMode, RunSummary};

// The tests of this file run one at a time (`common::one_at_a_time`). Two of them run on the
// wall clock with the control thread at SCHED_FIFO on a pinned CPU and memory locked, which is
// process-wide: another test's `mlockall` or its simulated-time threads on the same two cores
// would stall that thread and trip SR-TIMING where no fault was injected.
use common::one_at_a_time;

fn config(scenario: &str, seed: u64, faults: &[&str]) -> RunConfig {
    common::builtin_config(scenario, seed, faults)
}

fn run(config: &RunConfig, mode: RunMode) -> RunSummary {
    let sink = subretinal::control_core::engine::NullSink;
    let outcome = run_procedure_in(config, &sink, &mut |_| true, &mut |_| false, mode).expect("run");
    outcome.summary
}

/// The same scenario and seed through the channels on simulated time and in-line give the same
/// control outputs, bit for bit, and nothing is lost on the channels.
#[test]
fn orchestrated_nominal_run_matches_lockstep_bit_for_bit() {
    let _one = one_at_a_time();
    let config = config("nominal", 3, &[]);
    let inline = run(&config, RunMode::LOCKSTEP);
    let orchestrated = run(&config, RunMode::ORCHESTRATED);
    println!("lockstep {:.2} s wall, orchestrated {:.2} s wall, {:?}", inline.wall_s, orchestrated.wall_s, orchestrated.orchestra);
    assert_eq!(inline.outcome, subretinal::control_core::procedure::Outcome::Done);
    assert_eq!(orchestrated.digest, inline.digest);
    assert_eq!(orchestrated.cycles, inline.cycles);
    assert_eq!(orchestrated.true_final_depth_um, inline.true_final_depth_um);
    assert_eq!(orchestrated.final_depth_um, inline.final_depth_um);
    assert_eq!(inline.orchestra, None);
    let stats = orchestrated.orchestra.expect("orchestra counters");
    assert_eq!((stats.robot_messages_lost, stats.oct_frames_dropped, stats.log_events_dropped), (0, 0, 0));
}

/// Faults injected into the simulated hardware reach it through the adapter's channel, and OCT
/// faults the worker, with the same effect as in-line: same digest, same trips, same outcome.
#[test]
fn orchestrated_faults_match_lockstep() {
    let _one = one_at_a_time();
    for fault in ["encoder.freeze@phase=insertion+1", "oct.blank@phase=insertion+0.5", "motor.runaway@phase=rcm+2"] {
        let config = config("nominal", 5, &[fault]);
        let inline = run(&config, RunMode::LOCKSTEP);
        let orchestrated = run(&config, RunMode::ORCHESTRATED);
        let reqs = |s: &RunSummary| s.trips.iter().map(|t| (t.requirement.clone(), t.cycle)).collect::<Vec<_>>();
        println!("{fault}: {} {:?}", inline.outcome, reqs(&inline));
        assert!(!inline.trips.is_empty(), "{fault} was not detected");
        assert_eq!(orchestrated.digest, inline.digest, "{fault}");
        assert_eq!(reqs(&orchestrated), reqs(&inline), "{fault}");
        assert_eq!(orchestrated.final_state, inline.final_state, "{fault}");
        assert!(orchestrated.safe_state_reached, "{fault}");
    }
}

/// With the operator console attached and taking answers, an approval nobody gives times out
/// (in held control cycles) into a safe abort: the insertion is never started.
#[test]
fn unanswered_approval_times_out_into_a_safe_abort() {
    let _one = one_at_a_time();
    let mut config = config("nominal", 2, &[]);
    config.scenario.timeouts.approval_s = 2.0;
    // stdin of a test is not the operator: the console is attached, nothing is typed.
    let mode = RunMode { console: true, read_stdin: true, ..RunMode::ORCHESTRATED };
    let summary = run(&config, mode);
    println!("{:?}: {:?}", summary.outcome, summary.abort_reason);
    assert_eq!(summary.outcome, subretinal::control_core::procedure::Outcome::Aborted);
    assert!(summary.safe_state_reached);
    assert!(summary.abort_reason.as_deref().is_some_and(|r| r.contains("rejected")), "{:?}", summary.abort_reason);
    assert_eq!(summary.true_final_depth_um, None, "an insertion was started");
    let waiting = summary.phases.iter().find(|p| p.name == "awaiting_approval").expect("approval phase");
    let waited = waiting.end_s - waiting.start_s;
    assert!((2.0..2.5).contains(&waited), "waited {waited:.2} s for an approval with a 2 s timeout");
    assert!(!summary.phases.iter().any(|p| p.name == "insertion"));
}

/// On the wall clock the orchestra is paced by real time (a run is never faster than its
/// simulated duration) and a run that aborts at once still ends in a safe state.
#[test]
fn realtime_orchestra_is_paced_by_the_wall_clock() {
    let _one = one_at_a_time();
    let config = config("nominal", 1, &["config.target_below_rpe@t=0"]);
    let summary = run(&config, RunMode::realtime(false));
    println!("{} cycles, {:.3} s simulated in {:.3} s wall, {:?}", summary.cycles, summary.simulated_s, summary.wall_s, summary.orchestra);
    assert_eq!(summary.clock, "wall");
    assert_eq!(summary.outcome, subretinal::control_core::procedure::Outcome::Aborted);
    assert!(summary.safe_state_reached);
    assert!(summary.trips.iter().any(|t| t.requirement.as_str() == "SR-CONFIG"));
    assert!(summary.simulated_s > 0.5);
    assert!(summary.wall_s >= 0.95 * summary.simulated_s, "{:.3} s wall for {:.3} s of real time", summary.wall_s, summary.simulated_s);
}

/// A real stall of the control thread longer than the motion budget's deadlines (the fault hook
/// `control.stall` really stops the thread on the wall clock: 50 ms against 16 ms) trips
/// SR-TIMING on the watchdog's own thread one loop deadline into the silence (the gate is
/// latched while the control thread is still stopped), the drive is cut when it wakes, and the
/// run ends in a safe state with a complete recording that holds the trip and the run's
/// real-time statistics.
#[test]
fn a_real_50_ms_stall_of_the_control_thread_trips_and_ends_safely_recorded() {
    let _one = one_at_a_time();
    let dir = std::env::temp_dir().join(format!("subretinal-rt-stall-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let path = dir.join("run.mcap");
    let c = config("nominal", 1, &["control.stall:duration_s=0.05@t=1"]);
    let recorder = subretinal::cli::recording_glue::start(&path, &c, "name = \"nominal\"", false).expect("recorder");
    let outcome = run_procedure_in(&c, &recorder, &mut |_| true, &mut |_| false, RunMode::realtime(false)).expect("run");
    let summary = outcome.summary.clone();
    drop(outcome);
    let (file, dropped) = subretinal::cli::recording_glue::finish(recorder, &summary).expect("finish");
    assert_eq!(summary.clock, "wall");
    assert_eq!(summary.outcome, subretinal::control_core::procedure::Outcome::Aborted);
    assert!(summary.safe_state_reached, "{}", summary.final_state);
    let timing = summary.trips.first().expect("a trip");
    assert_eq!(timing.requirement.as_str(), "SR-TIMING", "{timing:?}");
    assert!((1.0..1.0 + 0.05).contains(&timing.t), "tripped at {} s, during the stall: {timing:?}, {:?}", timing.t, summary.realtime);
    assert!(timing.measured > timing.limit && timing.message.contains("no control cycle"), "{timing:?}");
    let rt = summary.realtime.as_ref().expect("real-time statistics");
    println!(
        "{} cycles, {:.3} s simulated; wake-up {:?}, state age {:?}, lost {}",
        summary.cycles, summary.simulated_s, rt.wake_up, rt.state_age, rt.lost_periods
    );
    assert!(rt.lost_periods >= 49, "the stall's periods are counted: {}", rt.lost_periods);
    assert!(rt.wake_up.samples > 1000 && rt.state_age.samples > 1000, "{rt:?}");
    let contents = subretinal::recording::read_recording(std::path::Path::new(&file)).expect("recording readable");
    assert_eq!(dropped, 0);
    assert!(contents.is_complete(), "{:?}", contents.truncated);
    assert!(contents.trips.iter().any(|t| t.requirement.as_str() == "SR-TIMING"));
    let recorded = contents.summary.as_ref().expect("summary message");
    assert!(recorded["realtime"]["lost_periods"].as_u64().is_some_and(|n| n >= 49), "{}", recorded["realtime"]);
    let _ = std::fs::remove_dir_all(&dir);
}
