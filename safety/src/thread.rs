//! Running the watchdog on its own thread for real time (SPEC §8), fed through bounded
//! channels. The core stays [`Watchdog::tick`]; this is only the plumbing. If the thread dies
//! or stalls, its heartbeat stops and the gate holds the robot.

use crate::context::SafetyContext;
use crate::requirement::Trip;
use crate::watchdog::{AcknowledgeError, Acknowledgement, Watchdog, WatchdogStatus};
use devices::{MotorCommand, RobotState};
use perception::PerceptionResult;
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// One cycle's inputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleInput {
    pub cycle: u64,
    pub time: f64,
    pub state: RobotState,
    pub command: Option<MotorCommand>,
    pub context: SafetyContext,
}

/// What the watchdog thread consumes.
#[derive(Debug, Clone, PartialEq)]
pub enum WatchdogInput {
    Cycle(CycleInput),
    Perception(PerceptionResult),
    Acknowledge {
        operator: String,
    },
    /// A trip found outside the watchdog's own monitors (SR-CAL at calibration, SR-CONFIG at
    /// load): latched like its own. The sender already knows it, so no event comes back.
    Raise(Trip),
    Shutdown,
}

/// What the watchdog thread reports. Status messages are dropped (never block the watchdog)
/// when the consumer lags; trips are also kept in the watchdog returned by `stop`.
#[derive(Debug, Clone, PartialEq)]
// A trip travels inline: the bounded channel's slots are made once, so sending never allocates.
#[allow(clippy::large_enum_variant)]
pub enum WatchdogEvent {
    Status(WatchdogStatus),
    Trip(Trip),
    Acknowledged(Result<Acknowledgement, AcknowledgeError>),
}

#[derive(Debug, thiserror::Error)]
pub enum WatchdogThreadError {
    #[error("cannot spawn the watchdog thread: {0}")]
    Spawn(#[from] std::io::Error),
    #[error("the watchdog thread panicked")]
    Panicked,
    #[error("the watchdog thread has stopped")]
    Stopped,
}

/// A running watchdog thread.
#[derive(Debug)]
pub struct WatchdogThread {
    inputs: SyncSender<WatchdogInput>,
    events: Receiver<WatchdogEvent>,
    join: JoinHandle<Watchdog>,
}

impl WatchdogThread {
    /// A sender for the feeding threads (robot reader, perception worker, supervisor).
    pub fn sender(&self) -> SyncSender<WatchdogInput> {
        self.inputs.clone()
    }

    /// Send without blocking; `false` if the queue is full or the thread is gone.
    pub fn try_send(&self, input: WatchdogInput) -> bool {
        self.inputs.try_send(input).is_ok()
    }

    pub fn send(&self, input: WatchdogInput) -> Result<(), WatchdogThreadError> {
        self.inputs.send(input).map_err(|_| WatchdogThreadError::Stopped)
    }

    pub fn events(&self) -> &Receiver<WatchdogEvent> {
        &self.events
    }

    /// Stop the thread and get the watchdog back (with its trip list and acknowledgements).
    pub fn stop(self) -> Result<Watchdog, WatchdogThreadError> {
        let _ = self.inputs.send(WatchdogInput::Shutdown);
        self.join.join().map_err(|_| WatchdogThreadError::Panicked)
    }
}

/// Spawn the watchdog on its own thread. `input_capacity` bounds the input queue,
/// `event_capacity` the event queue.
pub fn run_watchdog_thread(watchdog: Watchdog, input_capacity: usize, event_capacity: usize) -> Result<WatchdogThread, WatchdogThreadError> {
    run_watchdog_thread_with(watchdog, input_capacity, event_capacity, || {}, Silence::Unwatched)
}

/// Whether the watchdog thread itself notices a control loop that stopped feeding it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Silence {
    /// Only the cycles' own time stamps are judged (simulated time: a cycle may take any wall
    /// time).
    Unwatched,
    /// On the wall clock: no cycle for `safety.loop_deadline` of wall time trips SR-TIMING here
    /// and latches the gate, even if the control thread never runs again.
    WallClock,
}

/// [`run_watchdog_thread`], running `on_start` on the new thread first (a real-time caller sets
/// the thread's scheduling class there, so the watchdog keeps its deadlines under load).
pub fn run_watchdog_thread_with(
    watchdog: Watchdog,
    input_capacity: usize,
    event_capacity: usize,
    on_start: impl FnOnce() + Send + 'static,
    silence: Silence,
) -> Result<WatchdogThread, WatchdogThreadError> {
    let (inputs, input_rx) = sync_channel::<WatchdogInput>(input_capacity.max(1));
    let (event_tx, events) = sync_channel::<WatchdogEvent>(event_capacity.max(1));
    let join = std::thread::Builder::new().name("safety-watchdog".into()).spawn(move || {
        on_start();
        watchdog_loop(watchdog, input_rx, event_tx, silence)
    })?;
    Ok(WatchdogThread { inputs, events, join })
}

/// The next input; with [`Silence::WallClock`], after the first cycle, a silence of the loop
/// deadline raises SR-TIMING (once per silence) and the wait goes on.
fn next_input(
    watchdog: &mut Watchdog,
    inputs: &Receiver<WatchdogInput>,
    events: &SyncSender<WatchdogEvent>,
    silence: Silence,
    last_cycle: Option<(Instant, f64, u64)>,
) -> Option<WatchdogInput> {
    let Some((at, time, cycle)) = last_cycle.filter(|_| silence == Silence::WallClock) else {
        return inputs.recv().ok();
    };
    let deadline = Duration::from_secs_f64(watchdog.limits().safety.loop_deadline);
    match inputs.recv_timeout(deadline.saturating_sub(at.elapsed())) {
        Ok(input) => Some(input),
        Err(RecvTimeoutError::Disconnected) => None,
        Err(RecvTimeoutError::Timeout) => {
            let silent = at.elapsed().as_secs_f64();
            if !watchdog.is_tripped() {
                let trip = Trip {
                    requirement: crate::RequirementId::Timing,
                    cycle,
                    time: time + silent,
                    measured: silent,
                    limit: deadline.as_secs_f64(),
                    message: crate::inline_text!(
                        "no control cycle for {:.2} ms of wall time (loop deadline {:.2} ms): the gate holds",
                        silent * 1e3,
                        deadline.as_secs_f64() * 1e3
                    ),
                };
                watchdog.raise(trip);
                let _ = events.try_send(WatchdogEvent::Trip(trip));
            }
            inputs.recv().ok()
        }
    }
}

fn watchdog_loop(mut watchdog: Watchdog, inputs: Receiver<WatchdogInput>, events: SyncSender<WatchdogEvent>, silence: Silence) -> Watchdog {
    let mut last_cycle = None;
    while let Some(input) = next_input(&mut watchdog, &inputs, &events, silence, last_cycle) {
        if let WatchdogInput::Cycle(c) = &input {
            last_cycle = Some((Instant::now(), c.time, c.cycle));
        }
        match input {
            WatchdogInput::Cycle(c) => {
                let before = watchdog.trips().len();
                let status = watchdog.tick(c.cycle, c.time, &c.state, c.command.as_ref(), &c.context);
                for trip in &watchdog.trips()[before..] {
                    if let Err(TrySendError::Disconnected(_)) = events.try_send(WatchdogEvent::Trip(*trip)) {
                        break;
                    }
                }
                let _ = events.try_send(WatchdogEvent::Status(status));
            }
            WatchdogInput::Perception(result) => watchdog.on_perception(&result),
            WatchdogInput::Acknowledge { operator } => {
                let _ = events.try_send(WatchdogEvent::Acknowledged(watchdog.acknowledge(&operator)));
            }
            WatchdogInput::Raise(trip) => watchdog.raise(trip),
            WatchdogInput::Shutdown => break,
        }
    }
    watchdog
}
