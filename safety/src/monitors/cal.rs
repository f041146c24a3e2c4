//! SR-CAL: no insertion on a hand-eye calibration whose residual (Eq. 4.5, mean and max) is over
//! its limit — every depth prediction and consistency check goes through `T_RO`.

use crate::context::{HandEye, SafetyContext};
use crate::limits::Limits;
use crate::requirement::{CalibrationRefusal, Verdict};
use devices::MotionMode;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalMonitor {
    pub max_mean: f64,
    pub max_max: f64,
}

impl CalMonitor {
    pub fn new(limits: &Limits) -> Self {
        Self { max_mean: limits.safety.calibration_max_mean, max_max: limits.safety.calibration_max_max }
    }

    /// Active once insertion is armed or granted.
    pub fn check(&self, context: &SafetyContext) -> Verdict {
        if !(context.insertion_armed || context.granted_mode == MotionMode::Insertion) {
            return Verdict::Nominal;
        }
        match context.hand_eye.as_ref() {
            None => Verdict::violation(f64::NAN, self.max_mean, crate::inline_text!("insertion in phase {} without a hand-eye calibration", context.phase)),
            Some(hand_eye) => self.check_residual(hand_eye),
        }
    }

    pub fn check_residual(&self, hand_eye: &HandEye) -> Verdict {
        if !(hand_eye.residual_mean <= self.max_mean) {
            Verdict::violation(
                hand_eye.residual_mean,
                self.max_mean,
                crate::inline_text!("hand-eye residual mean {:.1} µm over {:.1} µm", hand_eye.residual_mean * 1e6, self.max_mean * 1e6),
            )
        } else if !(hand_eye.residual_max <= self.max_max) {
            Verdict::violation(
                hand_eye.residual_max,
                self.max_max,
                crate::inline_text!("hand-eye residual max {:.1} µm over {:.1} µm", hand_eye.residual_max * 1e6, self.max_max * 1e6),
            )
        } else {
            Verdict::Nominal
        }
    }
}

/// SR-CAL's eye-motion check of a hand-eye calibration: the ILM height under the tip at the
/// first capture and again back at the same tip position (m) must agree within
/// `calibration_max_eye_motion` (the retina's own shape cancels out; a moving eye means a moving
/// patient). Without both heights the check cannot be made: refused, never assumed still.
/// `Ok` with the drift, or the violation (its `measured` the drift).
pub fn check_calibration_eye_motion(limits: &Limits, first_ilm: Option<f64>, returned_ilm: Option<f64>) -> Result<f64, CalibrationRefusal> {
    let limit = limits.safety.calibration_max_eye_motion;
    let drift = match (first_ilm, returned_ilm) {
        (Some(first), Some(back)) => (back - first).abs(),
        _ => f64::INFINITY,
    };
    if drift <= limit {
        return Ok(drift);
    }
    let message = format!(
        "the retina under the needle moved {:.1} um during the hand-eye calibration (limit {:.1} um): the eye moved, calibration refused",
        drift * 1e6,
        limit * 1e6
    );
    Err(CalibrationRefusal { measured: drift, limit, message })
}

/// For the supervisor before it arms the insertion: `Err` with the violation message when the
/// residual is over the limits.
pub fn check_calibration(limits: &Limits, residual_mean: f64, residual_max: f64) -> Result<(), CalibrationRefusal> {
    let hand_eye = HandEye { t_ro: nalgebra::Isometry3::identity(), residual_mean, residual_max };
    match CalMonitor::new(limits).check_residual(&hand_eye) {
        Verdict::Violation(v) => Err(CalibrationRefusal { measured: v.measured, limit: v.limit, message: v.message.to_string() }),
        _ => Ok(()),
    }
}
