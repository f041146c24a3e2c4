//! The orchestra (SPEC §0, §4): the device adapters (robot, OCT engine, operator console) as
//! async tasks on a small tokio runtime, perception on a worker of the runtime's blocking pool,
//! a logger task, and the control core on its own thread, all joined by bounded channels.
//!
//! The control core is the same in every run; what differs is how it reaches its devices
//! ([`RobotLink`], [`PerceptionLink`]), which clock paces it ([`ControlClock`]) and where it logs
//! ([`LogPort`]). The default for `run`, tests and campaigns is lockstep: the robot and the
//! watchdog in-line, perception on a worker thread and logging on a logger thread, each behind a
//! bounded channel (no runtime); `run --realtime` uses the orchestra on the wall clock;
//! `run --orchestrated` the orchestra on simulated time, which gives the same digest as the
//! lockstep run (tested).

pub mod clock;
pub mod log;
pub mod operator;
pub mod perception_link;
pub mod robot_link;
pub mod safety_link;

pub use clock::{ControlClock, SimulatedClock, Timing, WallClock};
pub use log::{LogEvent, LogPort};
pub use operator::OperatorCommand;
pub use perception_link::{PerceptionDone, PerceptionJob, PerceptionLink, RemotePerception, ScanQueue};
pub use robot_link::{LinkFaultSwitches, NetworkRobot, RemoteRobot, RobotLink, RobotPacket, ToRobot};
pub use safety_link::SafetyLink;

use crate::estimator::Estimator;
use devices::SimRobot;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;

/// Capacity of the control thread → robot adapter queue (a cycle sends at most four messages).
const ROBOT_QUEUE: usize = 64;
/// Capacity of the log queue.
const LOG_QUEUE: usize = 1024;

#[derive(Debug, thiserror::Error)]
pub enum OrchestraError {
    #[error("cannot start the tokio runtime: {0}")]
    Runtime(#[from] std::io::Error),
    #[error("the watchdog thread: {0}")]
    Watchdog(#[from] safety::WatchdogThreadError),
    #[error("the {0} task failed: {1}")]
    Task(&'static str, String),
}

/// How to start the orchestra.
#[derive(Debug, Clone, Copy)]
pub struct OrchestraOptions {
    pub timing: Timing,
    /// Attach the operator console (with `read_stdin`, typed answers).
    pub console: bool,
    pub read_stdin: bool,
    /// How long the control core waits for a robot state packet before it counts as missing.
    pub robot_reply_timeout: Duration,
}

/// The control core's ends of the orchestra's channels.
pub struct Ports {
    pub robot: RobotLink,
    pub perception: PerceptionLink<'static>,
    pub log: LogPort,
    pub operator: Option<Receiver<OperatorCommand>>,
}

/// Counters of a finished orchestra.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct OrchestraStats {
    pub robot_messages_lost: u64,
    pub oct_frames_dropped: u64,
    pub log_events_dropped: u64,
    /// Cycle inputs the watchdog thread's full queue refused (`--realtime` only).
    pub watchdog_inputs_lost: u64,
}

/// The running tasks.
pub struct Orchestra {
    runtime: tokio::runtime::Runtime,
    robot_task: tokio::task::JoinHandle<SimRobot>,
    oct_task: tokio::task::JoinHandle<()>,
    worker: tokio::task::JoinHandle<Box<dyn Estimator>>,
    logger: tokio::task::JoinHandle<()>,
    console: Option<tokio::task::JoinHandle<()>>,
    log_dropped: Arc<AtomicU64>,
}

impl Orchestra {
    /// Move the simulated robot and the estimator into their tasks and return the ports the
    /// control core uses instead.
    pub fn start(robot: SimRobot, estimator: Box<dyn Estimator>, options: OrchestraOptions) -> Result<(Self, Ports), OrchestraError> {
        let mut builder = tokio::runtime::Builder::new_multi_thread();
        builder.worker_threads(2).thread_name("subretinal-io").enable_all();
        if options.timing == Timing::WallClock {
            // The device adapters answer the control thread within a period: they run real-time
            // too, on its core one priority below it (where permitted). The perception worker
            // moves itself to the background core(s) at SCHED_BATCH (its work is long and must
            // not starve anything).
            builder.on_thread_start(crate::control_core::realtime_layout::enter_io);
        }
        let runtime = builder.build()?;
        let kind = estimator.kind();

        let (to_robot, robot_inbox) = mpsc::channel(ROBOT_QUEUE);
        let (robot_outbox, from_robot) = sync_channel(8);
        let robot_task = runtime.spawn(robot_link::robot_adapter(robot, robot_inbox, robot_outbox));

        let (scans, scan_inbox) = mpsc::channel(perception_link::FRAME_QUEUE);
        let (to_worker, mut worker_inbox) = mpsc::channel(perception_link::FRAME_QUEUE);
        let (results_tx, results) = sync_channel(perception_link::FRAME_QUEUE * 2);
        let dropped = Arc::new(AtomicU64::new(0));
        let oct_task = runtime.spawn(perception_link::oct_adapter(scan_inbox, to_worker, dropped.clone()));
        let background = options.timing == Timing::WallClock;
        let waiter = std::thread::current();
        let worker = runtime
            .spawn_blocking(move || perception_link::perception_worker(estimator, || worker_inbox.blocking_recv(), results_tx, background, Some(waiter)));

        let (log_tx, log_rx) = mpsc::channel(LOG_QUEUE);
        let log_dropped = Arc::new(AtomicU64::new(0));
        let logger = runtime.spawn(log::logger(log_rx));

        let (operator, console) = if options.console {
            let (tx, rx) = sync_channel(8);
            (Some(rx), Some(runtime.spawn(operator::operator_console(tx, options.read_stdin))))
        } else {
            (None, None)
        };

        let ports = Ports {
            robot: RobotLink::Remote(RemoteRobot::new(to_robot, from_robot, options.robot_reply_timeout)),
            perception: PerceptionLink::Remote(RemotePerception::new(kind, ScanQueue::Adapter(scans), results, dropped)),
            log: LogPort::Queued { sender: log_tx, dropped: log_dropped.clone() },
            operator,
        };
        Ok((Self { runtime, robot_task, oct_task, worker, logger, console, log_dropped }, ports))
    }

    /// Close the control core's ends, let the tasks finish, and give the engine its simulator
    /// and estimator back (so the finished engine can still be inspected).
    pub fn shutdown(self, engine: &mut crate::control_core::engine::Engine<'_>) -> Result<OrchestraStats, OrchestraError> {
        let mut stats = OrchestraStats {
            robot_messages_lost: engine.robot.lost_messages(),
            oct_frames_dropped: engine.perception.link.dropped_frames(),
            ..Default::default()
        };
        if let Some(console) = &self.console {
            console.abort();
        }
        // Dropping the senders ends each task's receive loop.
        let placeholder = RobotLink::Inline(SimRobot::new(engine.robot_params.clone(), 0));
        drop(std::mem::replace(&mut engine.robot, placeholder));
        let robot = self.runtime.block_on(self.robot_task).map_err(|e| OrchestraError::Task("robot adapter", e.to_string()))?;
        engine.robot = RobotLink::Inline(robot);
        let placeholder = PerceptionLink::Stopped(Box::new(crate::image_estimator::RejectingEstimator::new("orchestra shut down")));
        drop(std::mem::replace(&mut engine.perception.link, placeholder));
        self.runtime.block_on(self.oct_task).map_err(|e| OrchestraError::Task("OCT adapter", e.to_string()))?;
        let estimator = self.runtime.block_on(self.worker).map_err(|e| OrchestraError::Task("perception worker", e.to_string()))?;
        engine.perception.link = PerceptionLink::Stopped(estimator);
        engine.log = LogPort::Inline;
        engine.operator.commands = None;
        self.runtime.block_on(self.logger).map_err(|e| OrchestraError::Task("logger", e.to_string()))?;
        stats.log_events_dropped = self.log_dropped.load(Ordering::Relaxed);
        // A console blocked reading stdin must not hold the process.
        self.runtime.shutdown_timeout(Duration::from_millis(100));
        Ok(stats)
    }
}
