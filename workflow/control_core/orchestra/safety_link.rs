//! How the control core reaches the watchdog: in-line (its tick called in the cycle, the
//! deterministic default) or on its own thread (SPEC §8, `run --realtime`), fed the raw robot
//! state, the command and the context of each cycle through a bounded queue. On its thread the
//! watchdog holds the gate itself the moment it trips and keeps beating the gate's heartbeat;
//! the control core learns of trips and status one queue hop later and only for the workflow's
//! sake (abort handling, the recording) — safety does not wait for it.

use devices::{MotorCommand, RobotState};
use perception::PerceptionResult;
use safety::{CycleInput, SafetyContext, Trip, Watchdog, WatchdogEvent, WatchdogInput, WatchdogStatus, WatchdogThread, WatchdogThreadError};
use std::time::Duration;

/// Queue capacities of the watchdog thread (inputs: one per cycle; events: a status per cycle).
const INPUT_QUEUE: usize = 64;
const EVENT_QUEUE: usize = 256;

/// The watchdog on its own thread, with the control side's copy of its trips.
pub struct WatchdogOnThread {
    thread: WatchdogThread,
    trips: Vec<Trip>,
    last_status: Option<WatchdogStatus>,
    /// Cycle inputs the full queue refused (the watchdog then misses cycles; its state-age and
    /// heartbeat checks see that).
    pub inputs_lost: u64,
}

impl WatchdogOnThread {
    /// Take what the thread has reported; true if a trip arrived.
    fn drain(&mut self) -> bool {
        let mut tripped = false;
        while let Ok(event) = self.thread.events().try_recv() {
            match event {
                WatchdogEvent::Status(status) => self.last_status = Some(status),
                WatchdogEvent::Trip(trip) => {
                    self.trips.push(trip);
                    tripped = true;
                }
                WatchdogEvent::Acknowledged(_) => {}
            }
        }
        tripped
    }
}

/// The watchdog as the engine sees it.
pub enum SafetyLink {
    Inline(Box<Watchdog>),
    Thread(Box<WatchdogOnThread>),
    /// Between moves (never observed by a running cycle).
    Moving,
}

impl SafetyLink {
    /// One cycle's inputs. Returns the latest status and whether new trips arrived with it.
    pub fn tick(
        &mut self,
        cycle: u64,
        time: f64,
        state: &RobotState,
        command: Option<&MotorCommand>,
        context: &SafetyContext,
    ) -> Option<(WatchdogStatus, bool)> {
        match self {
            SafetyLink::Inline(watchdog) => {
                let status = watchdog.tick(cycle, time, state, command, context);
                let tripped = !status.new_trips.is_empty();
                Some((status, tripped))
            }
            SafetyLink::Thread(on_thread) => {
                let input = WatchdogInput::Cycle(CycleInput { cycle, time, state: *state, command: command.copied(), context: *context });
                if !on_thread.thread.try_send(input) {
                    on_thread.inputs_lost += 1;
                }
                let tripped = on_thread.drain();
                on_thread.last_status.map(|s| (s, tripped))
            }
            SafetyLink::Moving => None,
        }
    }

    pub fn on_perception(&mut self, result: &PerceptionResult) {
        match self {
            SafetyLink::Inline(watchdog) => watchdog.on_perception(result),
            SafetyLink::Thread(on_thread) => {
                if !on_thread.thread.try_send(WatchdogInput::Perception(result.clone())) {
                    on_thread.inputs_lost += 1;
                }
            }
            SafetyLink::Moving => {}
        }
    }

    pub fn raise(&mut self, trip: Trip) {
        match self {
            SafetyLink::Inline(watchdog) => watchdog.raise(trip),
            SafetyLink::Thread(on_thread) => {
                on_thread.trips.push(trip);
                if on_thread.thread.send(WatchdogInput::Raise(trip)).is_err() {
                    on_thread.inputs_lost += 1;
                }
            }
            SafetyLink::Moving => {}
        }
    }

    /// Operator acknowledgement; true when the watchdog accepted it.
    pub fn acknowledge(&mut self, operator: &str) -> bool {
        match self {
            SafetyLink::Inline(watchdog) => watchdog.acknowledge(operator).is_ok(),
            SafetyLink::Thread(on_thread) => {
                if on_thread.thread.send(WatchdogInput::Acknowledge { operator: operator.into() }).is_err() {
                    return false;
                }
                let deadline = std::time::Instant::now() + Duration::from_millis(200);
                loop {
                    let left = deadline.saturating_duration_since(std::time::Instant::now());
                    match on_thread.thread.events().recv_timeout(left) {
                        Ok(WatchdogEvent::Acknowledged(result)) => return result.is_ok(),
                        Ok(WatchdogEvent::Status(status)) => on_thread.last_status = Some(status),
                        Ok(WatchdogEvent::Trip(trip)) => on_thread.trips.push(trip),
                        Err(_) => return false,
                    }
                }
            }
            SafetyLink::Moving => false,
        }
    }

    /// Every trip so far, in order.
    pub fn trips(&self) -> &[Trip] {
        match self {
            SafetyLink::Inline(watchdog) => watchdog.trips(),
            SafetyLink::Thread(on_thread) => &on_thread.trips,
            SafetyLink::Moving => &[],
        }
    }

    /// Cycle inputs lost on the way to the watchdog thread (0 in-line).
    pub fn inputs_lost(&self) -> u64 {
        match self {
            SafetyLink::Thread(on_thread) => on_thread.inputs_lost,
            _ => 0,
        }
    }

    /// Move the watchdog onto its own thread; with `realtime`, pinned to the real-time core at
    /// SCHED_FIFO above the control loop where permitted ([`crate::control_core::realtime_layout`]), and
    /// tripping SR-TIMING itself when the loop goes silent on the wall clock.
    pub fn spawn_thread(&mut self, realtime: bool) -> Result<(), WatchdogThreadError> {
        let silence = if realtime { safety::Silence::WallClock } else { safety::Silence::Unwatched };
        let on_start = move || {
            if realtime {
                crate::control_core::realtime_layout::enter_watchdog();
            }
        };
        match std::mem::replace(self, SafetyLink::Moving) {
            SafetyLink::Inline(watchdog) => match safety::run_watchdog_thread_with(*watchdog, INPUT_QUEUE, EVENT_QUEUE, on_start, silence) {
                Ok(thread) => {
                    *self = SafetyLink::Thread(Box::new(WatchdogOnThread { thread, trips: Vec::new(), last_status: None, inputs_lost: 0 }));
                    Ok(())
                }
                Err(e) => Err(e),
            },
            other => {
                *self = other;
                Ok(())
            }
        }
    }

    /// Stop the thread and hold the watchdog in-line again (for inspection after the run).
    pub fn join_thread(&mut self) -> Result<(), WatchdogThreadError> {
        match std::mem::replace(self, SafetyLink::Moving) {
            SafetyLink::Thread(on_thread) => {
                let watchdog = on_thread.thread.stop()?;
                *self = SafetyLink::Inline(Box::new(watchdog));
                Ok(())
            }
            other => {
                *self = other;
                Ok(())
            }
        }
    }
}
