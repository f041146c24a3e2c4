//! One complete procedure on the simulator: the phases in order under the supervisor, abort
//! handling, and the run summary (SPEC §7). Used by `run`, the tests and the campaigns.

use crate::campaign::faults::{FaultSpec, FaultTimeline};
use crate::control_core::engine::{Engine, NullSink, RecordSink, TripEntry};
use crate::control_core::orchestra::{
    Orchestra, OrchestraOptions, OrchestraStats, PerceptionLink, RemotePerception, RobotLink, SimulatedClock, Timing, WallClock,
};
use crate::control_core::phases::{self, Interrupted};
use crate::control_core::supervisor::State;
use crate::control_core::tuning::WorkflowTuning;
use crate::estimator::{Estimator, SimulatedSurrogate};
use crate::image_estimator::{ImageEstimator, ImagePipeline, RejectingEstimator};
use crate::scenario::{PerceptionMode, Scenario};
use devices::{EyeModel, EyeParams, RobotParams, SimRobot};
use safety::Limits;
use serde::Serialize;

/// Perception on the simulator: the scenario's estimator, with the simulated OCT (image
/// pipeline) or the surrogate reading the simulated world's scenes from the returned feed.
fn simulated_perception(config: &RunConfig, eye: &EyeModel, scene_queue: usize) -> (devices::oct_device::SceneFeed, Box<dyn Estimator>) {
    let (feed, scenes) = devices::oct_device::scene_feed(scene_queue);
    let s = &config.scenario.surrogate;
    let estimator: Box<dyn Estimator> = match config.scenario.perception {
        PerceptionMode::Surrogate => {
            Box::new(SimulatedSurrogate::new(devices::SurrogateEstimator::new(config.seed, s.depth_sigma_um * 1e-6, s.tip_sigma_um * 1e-6), scenes))
        }
        PerceptionMode::Image => {
            let o = &config.scenario.oct;
            let needle = &config.scenario.needle;
            // A validated scenario always sets up; if one does not, every volume is rejected with
            // the reason and the run aborts safely rather than running on no perception.
            let estimator = ImageEstimator::new(needle, [o.a_scans, o.b_scans, o.depth_px]).and_then(|e| e.with_flexible_tip(config.scenario.flexible_tip));
            match (estimator, perception::NeedleModel::builtin(needle)) {
                (Ok(estimator), Some(mounted)) => {
                    let oct = devices::SimulatedOct::new(eye.clone(), mounted, config.seed, scenes);
                    Box::new(ImagePipeline::new(Box::new(oct), estimator))
                }
                (Err(e), _) => Box::new(RejectingEstimator::new(format!("image estimator: {e}"))),
                (Ok(_), None) => Box::new(RejectingEstimator::new(format!("simulated OCT: needle `{needle}` is not a built-in model"))),
            }
        }
    };
    (feed, estimator)
}

/// Everything one run needs.
#[derive(Debug, Clone)]
pub struct RunConfig {
    pub scenario: Scenario,
    pub scenario_path: String,
    pub robot: RobotParams,
    pub limits: Limits,
    pub eye: EyeParams,
    pub seed: u64,
    pub faults: Vec<FaultSpec>,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PhaseSpan {
    pub name: String,
    pub start_s: f64,
    pub end_s: f64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CalibrationSummary {
    pub mean_error_um: f64,
    pub max_error_um: f64,
    pub accepted: bool,
    /// Solver, trajectory, volumes and the phase's simulated and wall time.
    pub run: Option<crate::control_core::engine::CalibrationRecord>,
}

/// How a run ended: the procedure done, or aborted (in a safe state or not, `final_state` says).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    Done,
    Aborted,
}

impl Outcome {
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Done => "done",
            Outcome::Aborted => "aborted",
        }
    }
}

impl std::fmt::Display for Outcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RunSummary {
    pub outcome: Outcome,
    /// The supervisor's final state ("done", "aborted", "estop").
    pub final_state: String,
    pub safe_state_reached: bool,
    pub scenario: String,
    pub seed: u64,
    pub perception: String,
    pub target_depth_um: f64,
    /// The last depth estimate (what the workflow believed), µm below the ILM.
    pub final_depth_um: Option<f64>,
    /// The simulator's ground truth at the end of the insertion, µm below the ILM.
    pub true_final_depth_um: Option<f64>,
    pub max_d_rcm_um: f64,
    pub max_tip_speed_mm_s: f64,
    /// The deepest the tip went below the ILM (ground truth, µm) while it was in the retina's
    /// region (behind the ora serrata; not the sclera at the trocar); `None` if it never was.
    pub peak_depth_um: Option<f64>,
    /// The least margin above the RPE (ground truth, µm) over the same cycles.
    pub min_rpe_margin_um: Option<f64>,
    pub phases: Vec<PhaseSpan>,
    pub trips: Vec<TripEntry>,
    pub faults: Vec<String>,
    /// Requested faults whose trigger never came (a time past the run's end, a phase the run
    /// never entered): they changed nothing.
    pub faults_not_fired: Vec<String>,
    pub calibration: Option<CalibrationSummary>,
    pub abort_reason: Option<String>,
    pub simulated_s: f64,
    pub cycles: u64,
    pub gate_holds: u64,
    /// Heap allocations the control thread made inside the control cycles (`Engine::step`),
    /// not between them; counted only where the counting allocator is installed (the
    /// `subretinal` binary), 0 elsewhere.
    pub control_cycle_allocations: u64,
    pub digest: String,
    pub recording: Option<String>,
    pub recording_dropped: u64,
    /// "simulated" (lockstep) or "wall" (`--realtime`).
    pub clock: String,
    /// Channel counters when the devices ran as tasks (`--realtime`, `--orchestrated`).
    pub orchestra: Option<OrchestraStats>,
    /// The network link's counters when the robot ran behind a robot server (`--robot-link`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub link: Option<devices::link::ClientStats>,
    /// Wake-up latency, heartbeat age and state age over the whole run, and what the OS granted
    /// (`--realtime` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub realtime: Option<crate::control_core::realtime::RealtimeRunStats>,
    pub commit: String,
    pub wall_s: f64,
}

/// A finished run: the summary and the engine's final state for inspection.
pub struct RunOutcome<'s> {
    pub summary: RunSummary,
    pub engine: Engine<'s>,
}

/// How a run reaches its devices and which clock paces it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunMode {
    /// Devices as tasks behind channels (the orchestra) instead of in-line.
    pub orchestrated: bool,
    pub timing: Timing,
    /// Attach the operator console (Ctrl-C aborts; with `read_stdin` it also takes typed answers
    /// to the approval and acknowledgement questions, which then wait in held cycles).
    pub console: bool,
    pub read_stdin: bool,
    /// SIGINT/SIGTERM abort the procedure safely (the CLI's runs; the handler is
    /// [`crate::recording::install_ctrlc_flush`]).
    pub abort_on_signal: bool,
}

impl RunMode {
    /// The default: in-line devices, simulated lockstep time, deterministic.
    pub const LOCKSTEP: RunMode = RunMode { orchestrated: false, timing: Timing::Simulated, console: false, read_stdin: false, abort_on_signal: false };

    /// `run --realtime`: the orchestra on the wall clock, with the console.
    pub fn realtime(interactive: bool) -> Self {
        RunMode { orchestrated: true, timing: Timing::WallClock, console: true, read_stdin: interactive, abort_on_signal: true }
    }

    /// `run --orchestrated`: the orchestra on simulated time (same digest as lockstep).
    pub const ORCHESTRATED: RunMode = RunMode { orchestrated: true, timing: Timing::Simulated, console: false, read_stdin: false, abort_on_signal: false };

    /// This mode, with SIGINT/SIGTERM as a safe abort (what the CLI's `run` uses).
    pub fn with_abort_on_signal(self) -> Self {
        RunMode { abort_on_signal: true, ..self }
    }
}

/// Why a run could not start.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Watchdog(#[from] safety::WatchdogError),
    #[error(transparent)]
    Orchestra(#[from] crate::control_core::orchestra::OrchestraError),
    #[error("cannot start the perception worker or the logger thread: {0}")]
    LockstepThread(std::io::Error),
    #[error(
        "fault `{0}` acts on the robot link's datagrams or its server: it runs only in a campaign case over the loopback link (see specs/campaigns/link.toml)"
    )]
    LinkFaultWithoutLink(crate::campaign::faults::FaultKind),
}

/// Build the engine of a run in `mode` (and start its orchestra when the mode has one): the
/// eye, the estimator the scenario asks for on a perception worker, the devices in-line (with a
/// logger thread) or as tasks, the clock.
/// Returns the scenario as run (after configuration faults).
pub fn prepare<'s>(config: &RunConfig, sink: &'s dyn RecordSink, mode: RunMode) -> Result<(Engine<'s>, Option<Orchestra>, Scenario), RunError> {
    prepare_with(config, sink, mode, None)
}

/// [`prepare`], with the robot behind a robot server's session instead of the simulator when
/// `network` is given (the server holds the simulator; the OCT and the estimator stay here).
pub fn prepare_with<'s>(
    config: &RunConfig,
    sink: &'s dyn RecordSink,
    mode: RunMode,
    network: Option<crate::control_core::orchestra::NetworkRobot>,
) -> Result<(Engine<'s>, Option<Orchestra>, Scenario), RunError> {
    if let Some(link_fault) = config.faults.iter().find(|f| crate::campaign::faults::FaultCatalogue::builtin().definition(f.id).is_some_and(|d| d.link)) {
        if network.as_ref().is_none_or(|n| !n.has_fault_switches()) {
            return Err(RunError::LinkFaultWithoutLink(link_fault.id));
        }
    }
    let eye = EyeModel::new(config.scenario.eye_params(&config.eye), config.seed);
    let tuning = WorkflowTuning::builtin().procedure;
    let (scene_feed, estimator) = simulated_perception(config, &eye, tuning.scene_queue);
    let mut scenario = config.scenario.clone();
    // Misconfiguration faults act on the configuration itself.
    for f in &config.faults {
        if let crate::campaign::faults::FaultParams::ConfigTargetBelowRpe(misconfigured) = f.params {
            scenario.target_depth_um = misconfigured.target_depth_um;
        }
    }
    let robot = SimRobot::new(config.robot.clone(), config.seed);
    let (robot, perception, orchestra, log, operator) = if mode.orchestrated {
        let options = OrchestraOptions {
            timing: mode.timing,
            console: mode.console,
            read_stdin: mode.read_stdin,
            // Lockstep waits as long as the adapter needs; real time counts a late packet as lost.
            robot_reply_timeout: match mode.timing {
                Timing::Simulated => std::time::Duration::from_secs_f64(tuning.lockstep_reply_timeout),
                Timing::WallClock => {
                    std::time::Duration::from_secs_f64(tuning.realtime_reply_fraction / scenario.control_rate_hz.unwrap_or(config.limits.control.rate_hz))
                }
            },
        };
        let (orchestra, ports) = Orchestra::start(robot, estimator, options)?;
        (ports.robot, ports.perception, Some(orchestra), ports.log, ports.operator)
    } else {
        let perception = RemotePerception::spawn_worker(estimator).map_err(RunError::LockstepThread)?;
        let log = crate::control_core::orchestra::LogPort::spawn_thread().map_err(RunError::LockstepThread)?;
        (RobotLink::Inline(robot), PerceptionLink::Remote(perception), None, log, None)
    };
    // The orchestra's robot adapter task, if any, ends at once when its unused port drops.
    let robot = match network {
        Some(network) => RobotLink::Network(Box::new(network)),
        None => robot,
    };
    let mut engine =
        Engine::new(scenario.clone(), config.limits.clone(), config.robot.clone(), eye, robot, perception, FaultTimeline::new(config.faults.clone()), sink)?;
    engine.perception.scene_feed = Some(scene_feed);
    engine.log = log;
    engine.operator.commands = operator;
    engine.operator.answers = mode.console && mode.read_stdin;
    engine.operator.abort_on_signal = mode.abort_on_signal;
    if mode.timing == Timing::WallClock {
        // Real time: the watchdog gets its own thread (SPEC §8), real-time above the control
        // thread on its core, so that after any stall it catches up before the controller runs
        // on, and above the device adapters.
        // The layout (crate::control_core::realtime_layout): this thread locks memory and takes the real-time
        // core at SCHED_FIFO; what the OS refuses is reported now, with what it means.
        let layout = crate::control_core::realtime_layout::enter_control();
        eprintln!("{}", layout.describe());
        for warning in &layout.warnings {
            eprintln!("real time: {warning}");
        }
        engine.watchdog.spawn_thread(true).map_err(crate::control_core::orchestra::OrchestraError::from)?;
        engine.clock = Box::new(WallClock::new(engine.period, layout.control_fifo));
        engine.meter = Some(Box::new(crate::control_core::realtime::RunMeter::new(layout)));
    } else {
        engine.clock = Box::new(SimulatedClock);
    }
    Ok((engine, orchestra, scenario))
}

/// Run the whole procedure in simulated lockstep time.
pub fn run_procedure<'s>(
    config: &RunConfig,
    sink: &'s dyn RecordSink,
    approver: &mut dyn FnMut(&Engine) -> bool,
    acknowledge: &mut dyn FnMut(&Engine) -> bool,
) -> Result<RunOutcome<'s>, RunError> {
    run_procedure_in(config, sink, approver, acknowledge, RunMode::LOCKSTEP)
}

/// [`run_procedure`] in any [`RunMode`].
pub fn run_procedure_in<'s>(
    config: &RunConfig,
    sink: &'s dyn RecordSink,
    approver: &mut dyn FnMut(&Engine) -> bool,
    acknowledge: &mut dyn FnMut(&Engine) -> bool,
    mode: RunMode,
) -> Result<RunOutcome<'s>, RunError> {
    run_procedure_with(config, sink, approver, acknowledge, mode, None)
}

/// [`run_procedure_in`], with the robot behind a robot server when `network` is given
/// (`run --robot-link`).
pub fn run_procedure_with<'s>(
    config: &RunConfig,
    sink: &'s dyn RecordSink,
    approver: &mut dyn FnMut(&Engine) -> bool,
    acknowledge: &mut dyn FnMut(&Engine) -> bool,
    mode: RunMode,
    network: Option<crate::control_core::orchestra::NetworkRobot>,
) -> Result<RunOutcome<'s>, RunError> {
    let wall = std::time::Instant::now();
    let (mut engine, orchestra, scenario) = prepare_with(config, sink, mode, network)?;
    engine.start();
    // Misconfiguration faults are in force from the start.
    for f in config.faults.iter().filter(|f| f.id == crate::campaign::faults::FaultKind::ConfigTargetBelowRpe) {
        engine.faults.fired.push((f.clone(), 0.0));
    }
    // SR-CONFIG at load: a scenario whose target lies below the RPE margin never moves the robot.
    let config_ok = match scenario.validate_against(std::path::Path::new(&config.scenario_path), &engine.limits, &config.eye) {
        Ok(()) => true,
        Err(e) => {
            let limit = scenario.retina_thickness_um * 1e-6 - engine.limits.safety.rpe_margin;
            engine.raise_trip(safety::RequirementId::Config, scenario.target_depth_um * 1e-6, limit, &e.to_string());
            engine.dispatch(crate::control_core::supervisor::Event::SafetyTrip { motion_allowed: true }, "configuration rejected");
            false
        }
    };

    let mut slider_at_entry = None;
    let result: Result<(), Interrupted> = (|| {
        if !config_ok {
            return Err(Interrupted { state: "abort_hold", reason: "configuration rejected (SR-CONFIG)".into() });
        }
        let alignment = phases::approach(&mut engine)?;
        let registration = phases::register_trocar(&mut engine, alignment)?;
        let above = phases::rcm_to_target(&mut engine, registration)?;
        let calibration = phases::calibrate(&mut engine, above)?;
        let approval = phases::approve_insertion(&mut engine, calibration, approver)?;
        slider_at_entry = Some(engine.controller.reference()[devices::kinematics::SLIDER]);
        let reached = phases::insert(&mut engine, approval)?;
        engine.world.final_true_depth = Some(engine.true_depth());
        engine.final_estimated_depth = Some(reached.depth());
        let complete = phases::hold(&mut engine, reached)?;
        phases::retract(&mut engine, complete)?;
        Ok(())
    })();
    let abort_reason = match &result {
        Ok(()) => None,
        Err(interrupted) => {
            if engine.world.final_true_depth.is_none() && slider_at_entry.is_some() {
                engine.world.final_true_depth = Some(engine.true_depth());
                engine.final_estimated_depth = engine.perception.last_estimate.as_ref().and_then(|e| e.depth);
            }
            let reason = match engine.trips.first() {
                Some(t) => format!("{}: {}", t.requirement, t.message),
                None => match engine.aborted_by_signal() {
                    Some(signal) => format!("operator abort: {signal} received"),
                    None if engine.operator_aborts() > 0 => "operator abort (console)".into(),
                    None => interrupted.reason.clone(),
                },
            };
            phases::handle_abort(&mut engine, slider_at_entry, acknowledge);
            Some(reason)
        }
    };
    let link_stats = engine.robot.network_stats();
    let orchestra_stats = match orchestra {
        Some(orchestra) => Some(orchestra.shutdown(&mut engine)?),
        None => None,
    };
    engine.perception.link.stop_worker();
    engine.log.finish();
    let mut summary = summarize(&engine, config, abort_reason, wall.elapsed().as_secs_f64());
    summary.clock = match mode.timing {
        Timing::Simulated => "simulated",
        Timing::WallClock => "wall",
    }
    .into();
    summary.orchestra = orchestra_stats;
    summary.link = link_stats;
    Ok(RunOutcome { summary, engine })
}

/// The phases as spans, from the supervisor's transitions.
pub fn phase_spans(engine: &Engine) -> Vec<PhaseSpan> {
    let mut spans: Vec<PhaseSpan> = Vec::new();
    for t in &engine.transitions {
        if let Some(last) = spans.last_mut() {
            last.end_s = t.t;
        }
        spans.push(PhaseSpan { name: t.to.clone(), start_s: t.t, end_s: engine.time });
    }
    spans
}

fn summarize(engine: &Engine, config: &RunConfig, abort_reason: Option<String>, wall_s: f64) -> RunSummary {
    let state = engine.state();
    let outcome = if state == (State::Done {}) { Outcome::Done } else { Outcome::Aborted };
    RunSummary {
        outcome,
        final_state: state.name().into(),
        safe_state_reached: state.is_safe(),
        scenario: config.scenario.name.clone(),
        seed: config.seed,
        perception: config.scenario.perception.name().into(),
        target_depth_um: engine.scenario.target_depth_um,
        final_depth_um: engine.final_estimated_depth.map(|d| d * 1e6),
        true_final_depth_um: engine.world.final_true_depth.map(|d| d * 1e6),
        max_d_rcm_um: engine.world.peaks.d_rcm * 1e6,
        max_tip_speed_mm_s: engine.world.peaks.tip_speed * 1e3,
        peak_depth_um: engine.world.peaks.min_rpe_margin.is_finite().then_some(engine.world.peaks.depth * 1e6),
        min_rpe_margin_um: engine.world.peaks.min_rpe_margin.is_finite().then_some(engine.world.peaks.min_rpe_margin * 1e6),
        phases: phase_spans(engine),
        trips: engine.trips.clone(),
        faults: config.faults.iter().map(FaultSpec::to_arg).collect(),
        faults_not_fired: config.faults.iter().filter(|f| !engine.faults.fired.iter().any(|(fired, _)| fired == *f)).map(FaultSpec::to_arg).collect(),
        calibration: engine.calibration_report.map(|(mean, max, accepted)| CalibrationSummary {
            mean_error_um: mean * 1e6,
            max_error_um: max * 1e6,
            accepted,
            run: engine.calibration_record,
        }),
        abort_reason,
        simulated_s: engine.time,
        cycles: engine.cycle,
        gate_holds: engine.gate_holds,
        control_cycle_allocations: engine.cycle_allocations,
        digest: engine.digest(),
        recording: None,
        recording_dropped: 0,
        clock: "simulated".into(),
        orchestra: None,
        link: None,
        realtime: match (&engine.meter, engine.clock.stats()) {
            (Some(meter), Some(clock)) => Some(meter.stats(&clock, &engine.limits)),
            _ => None,
        },
        commit: crate::provenance::commit_id(),
        wall_s,
    }
}

/// Run without recording, auto-approving, never acknowledging (tests and campaigns).
pub fn run_quiet(config: &RunConfig) -> Result<RunSummary, RunError> {
    let sink = NullSink;
    let outcome = run_procedure(config, &sink, &mut |_| true, &mut |_| false)?;
    Ok(outcome.summary)
}
