//! SR-RCM: the needle must pass within ε of the registered RCM point (thesis Eq. 2.12, 2.13).

use crate::limits::Limits;
use crate::motion::{distance_to_segment, KinematicSample};
use crate::requirement::Verdict;
use nalgebra::Vector3;

/// d_rcm from the *measured* encoders (Eq. 2.12): the distance from the registered `x_rcm` to
/// the needle segment computed by forward kinematics. Independent of the controller's own
/// e_rcm (Eq. 2.9), which it evaluates on its targets.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RcmMonitor {
    /// ε of Eq. 2.13 (control.rcm_tolerance).
    pub tolerance: f64,
    /// κ·ε: the warning level, the same level at which the controller reduces V_max (Eq. 2.13).
    pub warning: f64,
}

impl RcmMonitor {
    pub fn new(limits: &Limits) -> Self {
        let tolerance = limits.control.rcm_tolerance;
        Self { tolerance, warning: limits.safety.rcm_warning_fraction * tolerance }
    }

    /// Returns d_rcm (None before registration) and the verdict.
    pub fn check(&self, sample: &KinematicSample, rcm_point: Option<&Vector3<f64>>) -> (Option<f64>, Verdict) {
        let Some(x_rcm) = rcm_point else {
            return (None, Verdict::Nominal);
        };
        let d_rcm = distance_to_segment(x_rcm, &sample.base, &sample.tip);
        let verdict = if d_rcm > self.tolerance || !d_rcm.is_finite() {
            Verdict::violation(
                d_rcm,
                self.tolerance,
                format!("RCM deviation d_rcm = {:.1} µm exceeds ε = {:.1} µm (Eq. 2.12)", d_rcm * 1e6, self.tolerance * 1e6),
            )
        } else if d_rcm >= self.warning {
            Verdict::Warning
        } else {
            Verdict::Nominal
        };
        (Some(d_rcm), verdict)
    }
}
