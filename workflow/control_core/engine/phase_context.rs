//! The engine's side of the phases: their tuning, and the safety context from their proofs.
//! What a proof proves (the RCM point in R, the calibrated `T_RO`, the approved insertion)
//! reaches the watchdog's [`SafetyContext`] only through these methods, each taking the proof,
//! so the context never holds a registration or a calibration that no phase produced.

use super::*;
use crate::control_core::phases::{HandEyeCalibration, InsertionApproval, RcmRegistration};
use safety::HandEye;

impl Engine<'_> {
    /// The phases' tuning (`specs/workflow.toml`), read once per process.
    pub fn tuning(&self) -> &WorkflowTuning {
        &self.tuning
    }

    /// What the watchdog checks each cycle against (read-only outside the engine).
    pub fn safety_context(&self) -> &SafetyContext {
        &self.context
    }

    /// The needle entered the eye at `registration`'s RCM point: SR-RCM is active from now on,
    /// the inside-eye speed limits apply and the slider advance projects on the retina normal.
    pub fn enter_eye(&mut self, registration: &RcmRegistration) {
        let point_r = registration.point();
        self.context.rcm_point = Some(point_r);
        self.context.in_eye = true;
        self.context.retina_normal = Some(-self.retina_normal_r());
        // Recorded in frame W, with where the RCM point truly is in the eye (the referee's d_rcm).
        let point_w = self.nominal_mount.transform_point(&Point3::from(point_r)).coords;
        self.world.registered_rcm_eye = Some(self.true_pose_in_eye().0);
        self.sink.record(RecordEvent::RcmRegistered { t: self.time, point_w: [point_w.x, point_w.y, point_w.z] });
    }

    /// The needle left the eye through the trocar: the registration ends with it (the RCM is
    /// released in the controller, the context and the gate).
    pub fn leave_eye(&mut self, registration: RcmRegistration) {
        debug_assert_eq!(self.context.rcm_point, Some(registration.point()));
        self.controller.clear_rcm();
        self.context.rcm_point = None;
        self.world.registered_rcm_eye = None;
        self.context.in_eye = false;
        self.gate_handle.grant(MotionMode::Rcm, false);
    }

    /// The accepted hand-eye calibration: SR-CONSIST, SR-CAL and the height above the ILM are
    /// judged in its `T_RO` from now on.
    pub fn adopt_hand_eye(&mut self, calibration: &HandEyeCalibration) {
        self.context.hand_eye =
            Some(HandEye { t_ro: calibration.transform(), residual_mean: calibration.residual_mean(), residual_max: calibration.residual_max() });
    }

    /// Arm the approved insertion to `target_depth` (m below the ILM): SR-CAL must hold and
    /// SR-DEPTH checks against the target from now on.
    pub fn arm_insertion(&mut self, approval: &InsertionApproval, target_depth: f64) {
        debug_assert!(approval.approved_at() <= self.time);
        self.context.target_depth = Some(target_depth);
        self.context.insertion_armed = true;
    }

    /// The insertion is over (the retraction starts): no target, no armed insertion.
    pub fn disarm_insertion(&mut self) {
        self.context.insertion_armed = false;
        self.context.target_depth = None;
    }

    /// Whether perception results must keep arriving (SR-TIMING): from the moment the tip is in
    /// the OCT field until it leaves the retina.
    pub fn require_perception(&mut self, required: bool) {
        self.context.perception_required = required;
    }

    /// Inward retina normal at the target in frame R (belief: nominal mount).
    pub fn retina_normal_r(&self) -> Vector3<f64> {
        self.world_vector_to_robot(&self.eye.target_on_ilm().normalize())
    }
}
