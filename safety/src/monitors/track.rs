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
}

impl TrackMonitor {
    pub fn new(limits: &Limits) -> Self {
        Self { tolerance: limits.safety.tracking_tolerance, counts: [Persistence::new(limits.safety.tracking_cycles); 5] }
    }

    pub fn reset(&mut self) {
        self.counts.iter_mut().for_each(Persistence::reset);
    }

    /// Returns the largest |setpoint − encoder| (m; 0 without a command) and the verdict.
    pub fn check(&mut self, command: Option<&MotorCommand>, encoders: &MotorVector) -> (f64, Verdict) {
        let Some(command) = command else {
            self.reset();
            return (0.0, Verdict::Nominal);
        };
        let mut worst = 0.0f64;
        let mut verdict = Verdict::Nominal;
        for i in 0..5 {
            let error = (command.setpoint[i] - encoders[i]).abs();
            let over = !(error <= self.tolerance);
            worst = if error.is_nan() { f64::NAN } else { worst.max(error) };
            if self.counts[i].update(over) {
                if !verdict.is_violation() {
                    verdict = Verdict::violation(
                        error,
                        self.tolerance,
                        format!(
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
