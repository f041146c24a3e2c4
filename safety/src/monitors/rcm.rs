//! SR-RCM: the needle must pass within ε of the registered RCM point (thesis Eq. 2.12, 2.13).

use crate::limits::Limits;
use crate::motion::{distance_to_segment, KinematicSample};
use crate::requirement::Verdict;
use crate::stopping::StoppingModel;
use nalgebra::Vector3;

/// d_rcm from the *measured* encoders (Eq. 2.12): the distance from the registered `x_rcm` to
/// the needle segment computed by forward kinematics. Independent of the controller's own
/// e_rcm (Eq. 2.9), which it evaluates on its targets.
///
/// Two trip levels:
/// - **not holding**: d_rcm above `rcm_holding_tolerance`. Algorithm 1 keeps e_rcm ≤ ε2 per step
///   and the motors track within a few µm, so a d_rcm far above that means the RCM control is
///   not doing its job — caught while the needle is still far from the bound.
/// - **the bound with its stopping margin**: d_rcm above ε less the distance the needle near
///   the RCM can still travel before the robot stops ([`StoppingModel`]): that point moves at
///   most at the tolerated tip speed plus the tolerated rotation times the tip's lever arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RcmMonitor {
    /// ε of Eq. 2.13 (control.rcm_tolerance).
    pub tolerance: f64,
    /// κ·ε: the warning level, the same level at which the controller reduces V_max (Eq. 2.13).
    pub warning: f64,
    /// d_rcm at which the RCM control is taken as not holding.
    pub holding: f64,
    stopping: StoppingModel,
}

impl RcmMonitor {
    pub fn new(limits: &Limits, stopping: StoppingModel) -> Self {
        let tolerance = limits.control.rcm_tolerance;
        Self { tolerance, warning: limits.safety.rcm_warning_fraction * tolerance, holding: limits.safety.rcm_holding_tolerance, stopping }
    }

    /// The trip level for the bound ε with the tip `lever` metres from the RCM point.
    pub fn bound_trip_level(&self, lever: f64) -> f64 {
        self.tolerance - self.stopping.distance(self.stopping.rcm_point_speed(lever))
    }

    /// Returns d_rcm (None before registration) and the verdict.
    pub fn check(&self, sample: &KinematicSample, rcm_point: Option<&Vector3<f64>>) -> (Option<f64>, Verdict) {
        let Some(x_rcm) = rcm_point else {
            return (None, Verdict::Nominal);
        };
        let d_rcm = distance_to_segment(x_rcm, &sample.base, &sample.tip);
        let level = self.bound_trip_level((sample.tip - x_rcm).norm());
        let verdict = if !d_rcm.is_finite() || d_rcm > level {
            Verdict::violation(
                d_rcm,
                level,
                crate::inline_text!(
                    "RCM deviation d_rcm = {:.1} µm reaches ε = {:.1} µm less the {:.1} µm the needle can still move before it stops (Eq. 2.12)",
                    d_rcm * 1e6,
                    self.tolerance * 1e6,
                    (self.tolerance - level) * 1e6
                ),
            )
        } else if d_rcm > self.holding {
            Verdict::violation(
                d_rcm,
                self.holding,
                crate::inline_text!("RCM not held: d_rcm = {:.1} µm over {:.1} µm (Eq. 2.12)", d_rcm * 1e6, self.holding * 1e6),
            )
        } else if d_rcm >= self.warning {
            Verdict::Warning
        } else {
            Verdict::Nominal
        };
        (Some(d_rcm), verdict)
    }
}
