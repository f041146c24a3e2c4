//! The two clocks of the one control core (SPEC §4): simulated lockstep time, where a cycle
//! begins as soon as the previous one ends (deterministic, faster than real time), and the
//! wall clock of `run --realtime`, where each cycle waits for its deadline.

use crate::control_core::realtime::{LoopStats, PeriodicClock};

/// Which clock a run uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Timing {
    Simulated,
    WallClock,
}

/// A source of control-cycle starts.
pub trait ControlClock: Send {
    /// Block until the next cycle may begin; returns the control periods since the previous
    /// cycle began (1 on time; more after a stall — the robot and the eye did not wait). Must not
    /// allocate (it runs in the control loop).
    fn wait_for_cycle(&mut self) -> u64;
    fn timing(&self) -> Timing;
    /// Wake-up statistics, for clocks that have any.
    fn stats(&self) -> Option<LoopStats> {
        None
    }
}

/// Lockstep time: no waiting.
#[derive(Debug, Clone, Copy, Default)]
pub struct SimulatedClock;

impl ControlClock for SimulatedClock {
    fn wait_for_cycle(&mut self) -> u64 {
        1
    }

    fn timing(&self) -> Timing {
        Timing::Simulated
    }
}

/// The wall clock: spin-then-sleep to each deadline ([`PeriodicClock`]).
pub struct WallClock {
    clock: PeriodicClock,
    sched_fifo: bool,
    started: bool,
}

impl WallClock {
    pub fn new(period_s: f64, sched_fifo: bool) -> Self {
        Self { clock: PeriodicClock::new(std::time::Duration::from_secs_f64(period_s)), sched_fifo, started: false }
    }
}

impl ControlClock for WallClock {
    fn wait_for_cycle(&mut self) -> u64 {
        if !self.started {
            // The run's set-up since the clock was made is not a stall.
            self.started = true;
            self.clock.restart();
        }
        self.clock.wait();
        1 + self.clock.skipped_periods()
    }

    fn timing(&self) -> Timing {
        Timing::WallClock
    }

    fn stats(&self) -> Option<LoopStats> {
        Some(self.clock.stats(self.sched_fifo, 0))
    }
}
