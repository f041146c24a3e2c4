//! SR-MODE: which motions each granted mode permits (SPEC §4, §8). The same rule is applied by
//! the safety gate to every command before it reaches the robot, and by the watchdog to the
//! commands that did reach it.

use crate::context::SafetyContext;
use crate::limits::Limits;
use crate::requirement::Verdict;
use devices::kinematics::{MotorVector, MOTOR_NAMES, SLIDER};
use devices::{MotionMode, MotorCommand};

/// Why a setpoint change breaks the rule of its mode.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ModeRuleViolation {
    #[error("free motion is only allowed outside the eye")]
    FreeInEye,
    #[error("motor {} moved {change:.3e} m in {} mode, which freezes it", MOTOR_NAMES[*motor], mode.name())]
    FrozenMotorMoved { mode: MotionMode, motor: usize, change: f64 },
    #[error("slider advanced {change:.3e} m in retract mode, which only withdraws")]
    RetractAdvanced { change: f64 },
    #[error("command tagged {} while {} is granted", commanded.name(), granted.name())]
    WrongMode { commanded: MotionMode, granted: MotionMode },
    #[error("setpoint of motor {} is not finite", MOTOR_NAMES[*motor])]
    NonFinite { motor: usize },
}

/// The per-cycle rule of each mode for the change `next − previous`:
/// free — any change, only outside the eye; RCM — any change (SR-RCM checks the geometry);
/// insertion — only the slider; retract — only the slider and only outward (s decreasing);
/// hold — nothing. `tolerance` absorbs floating-point round-off on frozen motors.
pub fn check_mode_change(mode: MotionMode, in_eye: bool, previous: &MotorVector, next: &MotorVector, tolerance: f64) -> Result<(), ModeRuleViolation> {
    if let Some(motor) = (0..5).find(|&i| !next[i].is_finite()) {
        return Err(ModeRuleViolation::NonFinite { motor });
    }
    let frozen_until = match mode {
        MotionMode::Free => {
            return if in_eye { Err(ModeRuleViolation::FreeInEye) } else { Ok(()) };
        }
        MotionMode::Rcm => return Ok(()),
        MotionMode::Insertion | MotionMode::Retract => SLIDER,
        MotionMode::Hold => 5,
    };
    for motor in 0..frozen_until {
        let change = next[motor] - previous[motor];
        if !(change.abs() <= tolerance) {
            return Err(ModeRuleViolation::FrozenMotorMoved { mode, motor, change });
        }
    }
    if mode == MotionMode::Retract {
        let change = next[SLIDER] - previous[SLIDER];
        if !(change <= tolerance) {
            return Err(ModeRuleViolation::RetractAdvanced { change });
        }
    }
    Ok(())
}

/// The watchdog side of SR-MODE: the commands that reached the robot carry the granted mode
/// (a hold command that freezes the setpoint is always acceptable — it is what the gate sends),
/// and their changes obey the mode's rule; free motion is never granted inside the eye.
#[derive(Debug, Clone, PartialEq)]
pub struct ModeMonitor {
    pub tolerance: f64,
    previous: Option<(u64, MotorVector)>,
    /// The mode granted at the previous tick: the command the watchdog sees was produced one
    /// cycle earlier, so right after a grant changes it may still carry the old mode.
    previous_granted: Option<MotionMode>,
}

impl ModeMonitor {
    pub fn new(limits: &Limits) -> Self {
        Self { tolerance: limits.safety.mode_tolerance, previous: None, previous_granted: None }
    }

    pub fn reset(&mut self) {
        self.previous = None;
        self.previous_granted = None;
    }

    pub fn check(&mut self, command: Option<&MotorCommand>, context: &SafetyContext) -> Verdict {
        let previous_granted = self.previous_granted.replace(context.granted_mode);
        if context.granted_mode == MotionMode::Free && context.in_eye {
            return Verdict::violation(1.0, 0.0, crate::inline_text!("free motion granted inside the eye in phase {}", context.phase));
        }
        let Some(command) = command else {
            return Verdict::Nominal;
        };
        let previous = self.previous;
        self.previous = Some((command.seq, command.setpoint));
        let Some((previous_seq, previous_setpoint)) = previous else {
            return Verdict::Nominal;
        };
        if previous_seq == command.seq && previous_setpoint == command.setpoint {
            return Verdict::Nominal;
        }
        let tag_allowed = command.mode == context.granted_mode || command.mode == MotionMode::Hold || Some(command.mode) == previous_granted;
        if !tag_allowed {
            let v = ModeRuleViolation::WrongMode { commanded: command.mode, granted: context.granted_mode };
            return Verdict::violation(0.0, 0.0, crate::inline_text!("{v} (phase {})", context.phase));
        }
        match check_mode_change(command.mode, context.in_eye, &previous_setpoint, &command.setpoint, self.tolerance) {
            Ok(()) => Verdict::Nominal,
            Err(v) => {
                let measured = match v {
                    ModeRuleViolation::FrozenMotorMoved { change, .. } | ModeRuleViolation::RetractAdvanced { change } => change,
                    _ => f64::NAN,
                };
                Verdict::violation(measured, self.tolerance, crate::inline_text!("command {}: {v} (phase {})", command.seq, context.phase))
            }
        }
    }
}
