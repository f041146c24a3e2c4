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
    /// The retina's height (ILM z in frame O under the tip) when the calibration was accepted:
    /// the OCT and the robot are fixed in the room, so a retina that moves in O is eye motion.
    ilm_reference: Option<(Vector3<f64>, f64)>,
}

impl ConsistMonitor {
    pub fn new(limits: &Limits) -> Self {
        Self { tolerance: limits.safety.consistency_tolerance, max_extrapolation: limits.safety.state_deadline, ilm_reference: None }
    }

    /// Eye-motion check: the ILM height under the tip must stay within the tolerance of its
    /// height at the first estimate after the hand-eye calibration, predicted along the retina's
    /// tangent plane as the tip moves laterally (`retina_normal_r`: outward normal in frame R).
    /// Cleared without a calibration.
    pub fn check_retina(
        &mut self,
        ilm_z: f64,
        tip_o: &Vector3<f64>,
        hand_eye: Option<&HandEye>,
        retina_normal_r: Option<&Vector3<f64>>,
    ) -> (Option<f64>, Verdict) {
        let Some(hand_eye) = hand_eye.filter(|_| ilm_z.is_finite()) else {
            self.ilm_reference = None;
            return (None, Verdict::Nominal);
        };
        let (reference_tip, reference_z) = *self.ilm_reference.get_or_insert((*tip_o, ilm_z));
        let mut predicted = reference_z;
        if let Some(n_r) = retina_normal_r {
            let n = hand_eye.t_ro.inverse_transform_vector(n_r);
            if n.z.abs() > 0.3 {
                let d = tip_o - reference_tip;
                predicted -= (n.x * d.x + n.y * d.y) / n.z;
            }
        }
        let shift = (ilm_z - predicted).abs();
        let verdict = if !(shift <= self.tolerance) {
            Verdict::violation(
                shift,
                self.tolerance,
                format!("the retina moved {:.1} µm in the OCT frame since calibration (tolerance {:.1} µm): eye motion", shift * 1e6, self.tolerance * 1e6),
            )
        } else {
            Verdict::Nominal
        };
        (Some(shift), verdict)
    }

    /// A result's own agreement: its depth must equal its tip's z minus its ILM height (frame O's
    /// z runs along depth, Eq. 5.9). A depth that disagrees is wrong somewhere — a biased depth
    /// with the tip and retina as measured escapes the kinematic check below, since the tip is
    /// right (found by the image-pipeline campaign: 80 µm bias, 226 µm deep for a 200 µm target).
    pub fn check_depth_agreement(&self, depth: f64, tip_o: &Vector3<f64>, ilm_z: f64, tolerance: f64) -> Verdict {
        let disagreement = (depth - (tip_o.z - ilm_z)).abs();
        if !(disagreement <= tolerance) {
            Verdict::violation(
                disagreement,
                tolerance,
                format!(
                    "perception depth {:.1} µm disagrees with its own tip and ILM ({:.1} µm) by {:.1} µm (tolerance {:.1} µm)",
                    depth * 1e6,
                    (tip_o.z - ilm_z) * 1e6,
                    disagreement * 1e6,
                    tolerance * 1e6
                ),
            )
        } else {
            Verdict::Nominal
        }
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
