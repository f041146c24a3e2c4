//! SR-CONSIST: the OCT-measured tip, mapped into R through the hand-eye transform `T_RO`, must
//! agree with the kinematic tip at the volume's acquisition time. A disagreement means eye
//! motion, a broken calibration or encoder drift — each invalidates the depth predictions.

use crate::context::{HandEye, SafetyContext};
use crate::limits::Limits;
use crate::motion::KinematicHistory;
use crate::requirement::Verdict;
use nalgebra::{Point3, Vector3};
use perception::{Rejection, RetinaMotion};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConsistMonitor {
    pub tolerance: f64,
    /// How far past the newest kinematic sample an acquisition time may lie (s).
    pub max_extrapolation: f64,
    /// The retina's height (ILM z in frame O under the tip) when the calibration was accepted:
    /// the OCT and the robot are fixed in the room, so a retina that moves in O is eye motion.
    ilm_reference: Option<(Vector3<f64>, f64)>,
    /// Trocar displacement (m) at which eye rotation trips.
    pub trocar_tolerance: f64,
    /// Standard deviations beyond the tolerance at which a coarse registration still trips.
    pub trocar_sigmas: f64,
    /// Assumed radius of curvature of the retina (m): the lever from the eye's centre.
    pub retina_radius: f64,
    /// The retina's motion reported by the first volume after the RCM was registered: the eye's
    /// pose the RCM point belongs to. (reference volume, lateral translation, twist)
    rotation_reference: Option<(u64, Vector3<f64>, f64)>,
    /// Consecutive volumes refused as not showing the CAD model at which SR-CONSIST trips.
    pub model_mismatch_volumes: u32,
    /// Volumes so refused since the last usable result.
    model_mismatches: u32,
}

impl ConsistMonitor {
    pub fn new(limits: &Limits) -> Self {
        Self {
            tolerance: limits.safety.consistency_tolerance,
            max_extrapolation: limits.safety.state_deadline,
            ilm_reference: None,
            trocar_tolerance: limits.safety.trocar_motion_tolerance,
            trocar_sigmas: limits.safety.trocar_motion_sigmas,
            retina_radius: limits.safety.retina_radius,
            rotation_reference: None,
            model_mismatch_volumes: limits.safety.model_mismatch_volumes,
            model_mismatches: 0,
        }
    }

    /// Model check: perception refuses a volume whose visible needle is not its CAD model
    /// (`Rejection::NeedleModelMismatch`). A model of another needle places the tip wrongly in
    /// every volume, so `model_mismatch_volumes` such refusals with no usable result between
    /// them trip; a usable result clears the count, other refusals leave it.
    pub fn check_model(&mut self, rejected: Option<&Rejection>) -> Verdict {
        match rejected {
            None => self.model_mismatches = 0,
            Some(Rejection::NeedleModelMismatch { .. }) => self.model_mismatches += 1,
            Some(_) => {}
        }
        let Some(Rejection::NeedleModelMismatch { seen, model, .. }) = rejected.filter(|_| self.model_mismatches >= self.model_mismatch_volumes) else {
            return Verdict::Nominal;
        };
        Verdict::violation(
            (seen - model).abs(),
            0.0,
            crate::inline_text!(
                "the needle in view is not perception's model: radius {:.1} µm against {:.1} µm in {} volumes running",
                seen * 1e6,
                model * 1e6,
                self.model_mismatches
            ),
        )
    }

    /// Eye-rotation check: the trocar, fixed in the eye, must stay within `trocar_tolerance` of
    /// the registered RCM point. A rotation θ of the globe about its centre c slides the retina
    /// under the OCT by s = θ × (p − c) at the registered retinal point p; from the lateral part
    /// of s (mapped into R through T_RO) and the twist about the viewing axis,
    /// θ = û × s / r + φ·û (û from c through p, r the retina's radius), and the trocar moves by
    /// θ × (x_rcm − c). The motion counts from the first volume after the RCM registration.
    /// A registration too uncertain to resolve half the tolerance is not acted on, unless the
    /// displacement exceeds the tolerance by `trocar_sigmas` of its resolutions.
    /// Returns the trocar's estimated displacement (m) and the verdict.
    pub fn check_eye_rotation(&mut self, motion: &RetinaMotion, context: &SafetyContext) -> (Option<f64>, Verdict) {
        let Some(x_rcm) = context.rcm_point else {
            self.rotation_reference = None;
            return (None, Verdict::Nominal);
        };
        let lateral = Vector3::new(motion.translation.x, motion.translation.y, 0.0);
        let reference = *self.rotation_reference.get_or_insert((motion.reference_seq, lateral, motion.twist));
        if reference.0 != motion.reference_seq {
            // The estimator registered against a new reference: start again from this volume.
            self.rotation_reference = Some((motion.reference_seq, lateral, motion.twist));
            return (None, Verdict::Nominal);
        }
        let (Some(hand_eye), Some(outward)) = (context.hand_eye, context.retina_normal) else {
            return (None, Verdict::Nominal);
        };
        let u = -outward.normalize();
        let r = self.retina_radius;
        let shift_r = hand_eye.t_ro.rotation * (lateral - reference.1);
        let twist = motion.twist - reference.2;
        let view_r = hand_eye.t_ro.rotation * Vector3::z();
        let theta = u.cross(&shift_r) / r + u * (twist * view_r.dot(&u));
        let point_r = hand_eye.t_ro.transform_point(&Point3::from(motion.centre)).coords;
        let centre = point_r - u * r;
        let lever = (x_rcm - centre).norm();
        let displacement = theta.cross(&(x_rcm - centre)).norm();
        let resolution = motion.uncertainty * lever / r;
        let significant = displacement - self.trocar_sigmas * resolution > self.trocar_tolerance;
        if !(resolution <= 0.5 * self.trocar_tolerance) && !significant {
            return (None, Verdict::Nominal);
        }
        let verdict = if !(displacement <= self.trocar_tolerance) {
            Verdict::violation(
                displacement,
                self.trocar_tolerance,
                crate::inline_text!(
                    "the eye rotated {:.2}° (the retina moved {:.1} µm in the OCT): the trocar is {:.0} µm from the RCM point (tolerance {:.0} µm)",
                    theta.norm().to_degrees(),
                    shift_r.norm() * 1e6,
                    displacement * 1e6,
                    self.trocar_tolerance * 1e6
                ),
            )
        } else {
            Verdict::Nominal
        };
        (Some(displacement), verdict)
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
                crate::inline_text!(
                    "the retina moved {:.1} µm in the OCT frame since calibration (tolerance {:.1} µm): eye motion",
                    shift * 1e6,
                    self.tolerance * 1e6
                ),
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
                crate::inline_text!(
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
                crate::inline_text!(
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
