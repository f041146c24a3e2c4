//! The event-driven supervisor (SPEC §7): a blocking statig machine that owns the workflow's
//! transitions. The phase code (see `phases`) reports what it achieved as events; the watchdog,
//! timeouts and the operator add theirs. The supervisor's state decides which motion mode the
//! controller and the gate are granted.
//!
//! statig's async machines are not `Send` (upstream issue #78), so the machine is blocking and
//! is fed from the run loop (or, in real time, from tokio tasks through a channel).

use devices::MotionMode;
use statig::prelude::*;

/// The phases the procedure moves through.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Phase {
    Approach,
    TrocarRegistration,
    Rcm,
    Calibration,
    Insertion,
    Hold,
    Retract,
}

/// What can happen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Event {
    Start,
    /// The running phase reached its goal.
    PhaseDone(Phase),
    /// The running phase exceeded its time budget.
    Timeout,
    /// The watchdog latched a trip; `motion_allowed`: the fault leaves the robot trustworthy
    /// enough to retract.
    SafetyTrip {
        motion_allowed: bool,
    },
    /// The operator (or the abort logic) asks to abort.
    AbortRequested,
    RcmRegistered,
    CalibrationAccepted,
    CalibrationRejected,
    /// The watchdog runs, its heartbeat is fresh and its insertion monitors are active.
    WatchdogArmed,
    OperatorApprove,
    OperatorReject,
    OperatorAcknowledge,
    /// Whether the needle tip is below the ILM.
    NeedleInTissue(bool),
    /// The hold at the start of an abort has elapsed.
    AbortHoldElapsed,
    /// The abort retraction has finished.
    AbortRetractDone,
}

/// Facts the supervisor has established (its shared storage).
#[derive(Debug, Clone, Default, PartialEq, Eq, Hash)]
pub struct Supervisor {
    pub rcm_registered: bool,
    pub calibration_valid: bool,
    pub watchdog_armed: bool,
    /// A safety trip is latched and not yet acknowledged.
    pub trip_latched: bool,
    pub needle_in_tissue: bool,
    /// The abort may retract (no fault that forbids motion).
    pub abort_motion_allowed: bool,
}

#[state_machine(initial = "State::idle()", state(derive(Debug, Clone, Copy, PartialEq, Eq, Hash)), superstate(derive(Debug)))]
impl Supervisor {
    /// Before the procedure: a trip latched here (e.g. SR-CONFIG at load) keeps it from starting
    /// until an operator acknowledges.
    #[state]
    fn idle(&mut self, event: &Event) -> Outcome<State> {
        match event {
            Event::Start if !self.trip_latched => Transition(State::approach()),
            Event::SafetyTrip { .. } => {
                self.trip_latched = true;
                Handled
            }
            Event::OperatorAcknowledge => {
                self.trip_latched = false;
                Handled
            }
            _ => Handled,
        }
    }

    /// Events every active (non-terminal, non-abort) phase shares.
    #[superstate]
    fn procedure(&mut self, event: &Event) -> Outcome<State> {
        match event {
            Event::SafetyTrip { motion_allowed } => {
                self.trip_latched = true;
                self.abort_motion_allowed = *motion_allowed;
                Transition(State::abort_hold())
            }
            Event::Timeout | Event::AbortRequested | Event::CalibrationRejected => {
                self.abort_motion_allowed = true;
                Transition(State::abort_hold())
            }
            Event::NeedleInTissue(inside) => {
                self.needle_in_tissue = *inside;
                Handled
            }
            Event::WatchdogArmed => {
                self.watchdog_armed = true;
                Handled
            }
            _ => Handled,
        }
    }

    #[state(superstate = "procedure")]
    fn approach(event: &Event) -> Outcome<State> {
        match event {
            Event::PhaseDone(Phase::Approach) => Transition(State::trocar_registration()),
            _ => Super,
        }
    }

    #[state(superstate = "procedure")]
    fn trocar_registration(&mut self, event: &Event) -> Outcome<State> {
        match event {
            Event::RcmRegistered => {
                self.rcm_registered = true;
                Handled
            }
            Event::PhaseDone(Phase::TrocarRegistration) if self.rcm_registered => Transition(State::rcm()),
            _ => Super,
        }
    }

    #[state(superstate = "procedure")]
    fn rcm(event: &Event) -> Outcome<State> {
        match event {
            Event::PhaseDone(Phase::Rcm) => Transition(State::calibration()),
            _ => Super,
        }
    }

    #[state(superstate = "procedure")]
    fn calibration(&mut self, event: &Event) -> Outcome<State> {
        match event {
            Event::CalibrationAccepted => {
                self.calibration_valid = true;
                Handled
            }
            Event::PhaseDone(Phase::Calibration) if self.calibration_valid => Transition(State::awaiting_approval()),
            _ => Super,
        }
    }

    /// The conditional-autonomy gate: insertion starts only on approval, and only with the RCM
    /// registered, the calibration valid and the watchdog armed.
    #[state(superstate = "procedure")]
    fn awaiting_approval(&mut self, event: &Event) -> Outcome<State> {
        match event {
            Event::OperatorApprove if self.rcm_registered && self.calibration_valid && self.watchdog_armed && !self.trip_latched => {
                Transition(State::insertion())
            }
            // A refused insertion ends the procedure by the abort path: hold, then out of the
            // eye's way (the needle is still above the ILM, so no retraction is needed).
            Event::OperatorReject => {
                self.abort_motion_allowed = true;
                Transition(State::abort_hold())
            }
            _ => Super,
        }
    }

    #[state(superstate = "procedure")]
    fn insertion(event: &Event) -> Outcome<State> {
        match event {
            Event::PhaseDone(Phase::Insertion) => Transition(State::hold()),
            _ => Super,
        }
    }

    /// The injection dwell at the target depth.
    #[state(superstate = "procedure")]
    fn hold(event: &Event) -> Outcome<State> {
        match event {
            Event::PhaseDone(Phase::Hold) => Transition(State::retract()),
            _ => Super,
        }
    }

    #[state(superstate = "procedure")]
    fn retract(event: &Event) -> Outcome<State> {
        match event {
            Event::PhaseDone(Phase::Retract) => Transition(State::done()),
            _ => Super,
        }
    }

    #[state]
    fn done(event: &Event) -> Outcome<State> {
        let _ = event;
        Handled
    }

    /// Events every abort state shares: a later trip only updates what the abort may do.
    #[superstate]
    fn aborting(&mut self, event: &Event) -> Outcome<State> {
        match event {
            Event::SafetyTrip { motion_allowed } => {
                self.trip_latched = true;
                self.abort_motion_allowed &= *motion_allowed;
                Handled
            }
            Event::NeedleInTissue(inside) => {
                self.needle_in_tissue = *inside;
                Handled
            }
            _ => Handled,
        }
    }

    /// First reaction to any abort: hold where the needle is.
    #[state(superstate = "aborting")]
    fn abort_hold(&mut self, event: &Event) -> Outcome<State> {
        match event {
            Event::AbortHoldElapsed if self.needle_in_tissue && self.abort_motion_allowed => Transition(State::abort_retract()),
            Event::AbortHoldElapsed if !self.needle_in_tissue && !self.trip_latched => Transition(State::aborted()),
            Event::AbortHoldElapsed => Transition(State::estop()),
            _ => Super,
        }
    }

    /// Slider outward until the tip is above the ILM.
    #[state(superstate = "aborting")]
    fn abort_retract(&mut self, event: &Event) -> Outcome<State> {
        match event {
            Event::AbortRetractDone => {
                self.needle_in_tissue = false;
                if self.trip_latched {
                    Transition(State::estop())
                } else {
                    Transition(State::aborted())
                }
            }
            Event::SafetyTrip { motion_allowed: false } => {
                self.trip_latched = true;
                self.abort_motion_allowed = false;
                Transition(State::estop())
            }
            _ => Super,
        }
    }

    /// Held until an operator acknowledges the trip.
    #[state(superstate = "aborting")]
    fn estop(&mut self, event: &Event) -> Outcome<State> {
        match event {
            Event::OperatorAcknowledge => {
                self.trip_latched = false;
                if self.needle_in_tissue {
                    self.abort_motion_allowed = true;
                    Transition(State::abort_retract())
                } else {
                    Transition(State::aborted())
                }
            }
            _ => Super,
        }
    }

    /// The run ended safely without completing.
    #[state]
    fn aborted(event: &Event) -> Outcome<State> {
        let _ = event;
        Handled
    }
}

impl State {
    pub fn name(&self) -> &'static str {
        match self {
            State::Idle {} => "idle",
            State::Approach {} => "approach",
            State::TrocarRegistration {} => "trocar_registration",
            State::Rcm {} => "rcm",
            State::Calibration {} => "calibration",
            State::AwaitingApproval {} => "awaiting_approval",
            State::Insertion {} => "insertion",
            State::Hold {} => "hold",
            State::Retract {} => "retract",
            State::Done {} => "done",
            State::AbortHold {} => "abort_hold",
            State::AbortRetract {} => "abort_retract",
            State::Estop {} => "estop",
            State::Aborted {} => "aborted",
        }
    }

    /// The motion modes this state permits (the phase code picks among them).
    pub fn permitted_modes(&self) -> &'static [MotionMode] {
        match self {
            State::Approach {} => &[MotionMode::Free, MotionMode::Hold],
            State::Rcm {} | State::Calibration {} => &[MotionMode::Rcm, MotionMode::Hold],
            State::Insertion {} => &[MotionMode::Insertion, MotionMode::Hold],
            State::Retract {} => &[MotionMode::Retract, MotionMode::Rcm, MotionMode::Hold],
            State::AbortRetract {} => &[MotionMode::Retract, MotionMode::Hold],
            _ => &[MotionMode::Hold],
        }
    }

    /// Safe states: no forward motion, the needle held or out.
    pub fn is_safe(&self) -> bool {
        matches!(self, State::Idle {} | State::Hold {} | State::AbortHold {} | State::Estop {} | State::Done {} | State::Aborted {})
    }

    /// States that move the needle forward (into the eye or the tissue).
    pub fn is_forward_motion(&self) -> bool {
        matches!(self, State::Approach {} | State::Rcm {} | State::Calibration {} | State::Insertion {})
    }

    pub fn is_terminal(&self) -> bool {
        matches!(self, State::Done {} | State::Aborted {})
    }
}
