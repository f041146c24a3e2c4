//! SR-TRACK: the measured motor positions must follow the commanded setpoints. A motor that
//! stalls, runs away or flips sign shows up here before it shows up anywhere else.

use super::Persistence;
use crate::limits::Limits;
use crate::requirement::Verdict;
use devices::kinematics::{MotorVector, MOTOR_NAMES};
use devices::MotorCommand;

#[derive(Debug, Clone, PartialEq)]
pub struct TrackMonitor {
    pub tolerance: f64,
    counts: [Persistence; 5],
    /// Standing still: once the setpoint has not changed for `settle_cycles`, any motor that
    /// moves more than `hold_tolerance` from where it settled is tracked badly at once — a
    /// runaway at the target depth cannot wait for the speed window.
    pub hold_tolerance: f64,
    pub settle_cycles: u32,
    last_setpoint: Option<MotorVector>,
    unchanged_cycles: u32,
    settled_at: Option<MotorVector>,
}

impl TrackMonitor {
    pub fn new(limits: &Limits) -> Self {
        Self {
            tolerance: limits.safety.tracking_tolerance,
            counts: [Persistence::new(limits.safety.tracking_cycles); 5],
            hold_tolerance: 3e-6,
            settle_cycles: (0.2 * limits.control.rate_hz).ceil() as u32,
            last_setpoint: None,
            unchanged_cycles: 0,
            settled_at: None,
        }
    }

    pub fn reset(&mut self) {
        self.counts.iter_mut().for_each(Persistence::reset);
        self.last_setpoint = None;
        self.unchanged_cycles = 0;
        self.settled_at = None;
    }

    fn check_standstill(&mut self, setpoint: &MotorVector, encoders: &MotorVector) -> Verdict {
        if self.last_setpoint.as_ref() == Some(setpoint) {
            self.unchanged_cycles = self.unchanged_cycles.saturating_add(1);
        } else {
            self.unchanged_cycles = 0;
            self.settled_at = None;
        }
        self.last_setpoint = Some(*setpoint);
        if self.unchanged_cycles < self.settle_cycles {
            return Verdict::Nominal;
        }
        let settled = *self.settled_at.get_or_insert(*encoders);
        for i in 0..5 {
            let moved = (encoders[i] - settled[i]).abs();
            if !(moved <= self.hold_tolerance) {
                return Verdict::violation(
                    moved,
                    self.hold_tolerance,
                    crate::inline_text!(
                        "motor {} moved {:.1} µm while commanded to stand still (tolerance {:.1} µm)",
                        MOTOR_NAMES[i],
                        moved * 1e6,
                        self.hold_tolerance * 1e6
                    ),
                );
            }
        }
        Verdict::Nominal
    }

    /// Returns the largest |setpoint − encoder| (m; 0 without a command) and the verdict.
    pub fn check(&mut self, command: Option<&MotorCommand>, encoders: &MotorVector) -> (f64, Verdict) {
        let Some(command) = command else {
            self.reset();
            return (0.0, Verdict::Nominal);
        };
        let mut worst = 0.0f64;
        let mut verdict = self.check_standstill(&command.setpoint, encoders);
        for i in 0..5 {
            let error = (command.setpoint[i] - encoders[i]).abs();
            let over = !(error <= self.tolerance);
            worst = if error.is_nan() { f64::NAN } else { worst.max(error) };
            if self.counts[i].update(over) {
                if !verdict.is_violation() {
                    verdict = Verdict::violation(
                        error,
                        self.tolerance,
                        crate::inline_text!(
                            "motor {} off its setpoint by {:.1} µm for {} cycles (tolerance {:.1} µm)",
                            MOTOR_NAMES[i],
                            error * 1e6,
                            self.counts[i].count(),
                            self.tolerance * 1e6
                        ),
                    );
                }
            } else if over {
                verdict = verdict.worst(Verdict::Warning);
            }
        }
        (worst, verdict)
    }
}
