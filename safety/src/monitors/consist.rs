//! SR-CONSIST: the OCT-measured tip, mapped into R through the hand-eye transform `T_RO`, must
//! agree with the kinematic tip at the volume's acquisition time. A disagreement means eye
//! motion, a broken calibration or encoder drift — each invalidates the depth predictions.

use crate::context::HandEye;
use crate::limits::Limits;
use crate::motion::KinematicHistory;
use crate::requirement::Verdict;
use nalgebra::{Point3, Vector3};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConsistMonitor {
    pub tolerance: f64,
    /// How far past the newest kinematic sample an acquisition time may lie (s).
    pub max_extrapolation: f64,
}

impl ConsistMonitor {
    pub fn new(limits: &Limits) -> Self {
        Self { tolerance: limits.safety.consistency_tolerance, max_extrapolation: limits.safety.state_deadline }
    }

    /// Returns the discrepancy (m; None when it cannot be evaluated) and the verdict.
    pub fn check(&self, oct_tip: &Vector3<f64>, acquired_at: f64, hand_eye: Option<&HandEye>, history: &KinematicHistory) -> (Option<f64>, Verdict) {
        let Some(hand_eye) = hand_eye else {
            return (None, Verdict::Nominal);
        };
        let Some(kinematic) = history.at(acquired_at, self.max_extrapolation) else {
            return (None, Verdict::Nominal);
        };
        let oct_in_r = hand_eye.t_ro.transform_point(&Point3::from(*oct_tip)).coords;
        let error = (oct_in_r - kinematic.tip).norm();
        let verdict = if !(error <= self.tolerance) {
            Verdict::violation(
                error,
                self.tolerance,
                format!(
                    "OCT tip (through T_RO) is {:.1} µm from the kinematic tip at t = {:.3} s (tolerance {:.1} µm)",
                    error * 1e6,
                    acquired_at,
                    self.tolerance * 1e6
                ),
            )
        } else if error > 0.8 * self.tolerance {
            Verdict::Warning
        } else {
            Verdict::Nominal
        };
        (Some(error), verdict)
    }
}
