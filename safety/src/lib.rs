//! The independent safety monitor: its own validated limits, the watchdog's monitors, and the
//! safety gate between the controller and the robot adapter (SPEC §8).
//!
//! `safety` never depends on the workflow: it reads raw device streams (robot state packets,
//! the commands that reach the robot), perception results and the supervisor's
//! [`SafetyContext`] — never controller internals.
//!
//! - [`Watchdog::tick`] evaluates one monitor per requirement ([`RequirementId`]) per cycle and
//!   latches the first [`Trip`] until [`Watchdog::acknowledge`].
//! - [`SafetyGate::filter`] passes or holds every command in the same cycle, sharing only atomics
//!   with the watchdog's [`GateHandle`].
//! - [`run_watchdog_thread`] runs the same `tick` on its own thread for real time.
//!
//! # One lockstep cycle
//!
//! Read the robot state, tick the watchdog (it trips the gate at once), let the controller
//! compute its command, filter it through the gate, send what the gate returns, and hand that
//! command to the watchdog at the next tick. The supervisor grants the mode through a
//! [`GateHandle`] and describes the phase in a [`SafetyContext`].
//!
//! ```
//! use devices::{MotionMode, MotorCommand, RobotParams, RobotState, RobotStatus};
//! use safety::{safety_gate, Limits, SafetyContext, Watchdog};
//!
//! let (limits, robot) = (Limits::builtin(), RobotParams::builtin());
//! let mut watchdog = Watchdog::new(limits.clone(), &robot)?;
//! let (mut gate, handle) = safety_gate(&limits, &robot);
//! watchdog.attach_gate(handle.clone());
//! handle.grant(MotionMode::Hold, false);
//! let context = SafetyContext::new(MotionMode::Hold, "approach");
//!
//! let encoders = robot.home_motors();
//! let mut sent: Option<MotorCommand> = None;
//! for cycle in 0..10u64 {
//!     let time = cycle as f64 * limits.period();
//!     let state = RobotState { seq: cycle + 1, time, encoders, status: RobotStatus::Ok, drive_travel: None };
//!     let status = watchdog.tick(cycle, time, &state, sent.as_ref(), &context);
//!     assert!(!status.tripped);
//!     let command = MotorCommand { seq: cycle + 1, time, setpoint: encoders, mode: MotionMode::Hold };
//!     let decision = gate.filter(command, time, &state.encoders);
//!     assert!(decision.passed());
//!     sent = Some(*decision.command()); // → robot.send_command(decision.command())
//! }
//! # Ok::<(), safety::WatchdogError>(())
//! ```

// Limits are checked as `!(value <= limit)` on purpose: a NaN measurement must fail the check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// Motor loops index several parallel 5-vectors (encoders, setpoints, names) by motor number.
#![allow(clippy::needless_range_loop)]

pub mod budget;
pub mod context;
pub mod gate;
pub mod limits;
pub mod monitors;
pub mod motion;
pub mod requirement;
pub mod stopping;
pub mod text;
pub mod thread;
pub mod watchdog;

pub use context::{HandEye, SafetyContext};
pub use gate::{safety_gate, GateDecision, GateHandle, HoldReason, SafetyGate};
pub use limits::Limits;
pub use monitors::{
    check_calibration, check_calibration_eye_motion, check_mode_change, validate_against_robot, validate_scenario, ConfigViolation, ModeRuleViolation,
    ScenarioSafety,
};
pub use requirement::{CalibrationRefusal, RequirementId, RequirementSet, Trip, TripSummary, Verdict, Violation};
pub use stopping::StoppingModel;
pub use text::{InlineText, INLINE_TEXT_CAPACITY};
pub use thread::{run_watchdog_thread, run_watchdog_thread_with, CycleInput, Silence, WatchdogEvent, WatchdogInput, WatchdogThread, WatchdogThreadError};
pub use watchdog::{AcknowledgeError, Acknowledgement, Watchdog, WatchdogError, WatchdogStatus};
