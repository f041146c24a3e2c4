//! What the supervisor tells the watchdog about the current phase. This is the only input that is
//! not a raw device stream; it carries proofs the workflow has established (registered RCM point,
//! hand-eye calibration) and the permitted motion mode — never controller internals.

use devices::MotionMode;
use nalgebra::{Isometry3, Vector3};

/// A hand-eye calibration as the watchdog needs it (SPEC §6): the transform and its residual.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandEye {
    /// `T_RO`: maps points of the OCT volume frame O into the robot frame R.
    pub t_ro: Isometry3<f64>,
    /// Mean per-point residual e_i (Eq. 4.5) of the calibration (m).
    pub residual_mean: f64,
    /// Largest per-point residual (m).
    pub residual_max: f64,
}

/// The supervisor-provided context of one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyContext {
    /// The motion mode the supervisor permits in this phase (SR-MODE).
    pub granted_mode: MotionMode,
    /// Phase name, for trip messages only.
    pub phase: &'static str,
    /// Whether the needle is (or may be) inside the eye: selects the inside tip-speed limit and
    /// forbids free motion.
    pub in_eye: bool,
    /// The RCM point `x_rcm` registered at the trocar, in frame R. `None` before registration
    /// (SR-RCM is inactive then).
    pub rcm_point: Option<Vector3<f64>>,
    /// The target depth below the ILM (m) of the insertion.
    pub target_depth: Option<f64>,
    /// The accepted hand-eye calibration (SR-CONSIST, SR-CAL, height above the ILM).
    pub hand_eye: Option<HandEye>,
    /// The approval gate of the insertion has been passed; SR-CAL must hold from now on.
    pub insertion_armed: bool,
    /// Perception results are expected regularly (SR-TIMING checks their arrival).
    pub perception_required: bool,
    /// Outward unit normal of the retina (toward the vitreous) at the target, in frame R. When
    /// known, the slider advance is projected on it for the predicted depth; otherwise the
    /// advance counts 1:1 (conservative).
    pub retina_normal: Option<Vector3<f64>>,
}

impl SafetyContext {
    /// A context for a phase with no registration, calibration or target yet.
    pub fn new(granted_mode: MotionMode, phase: &'static str) -> Self {
        Self {
            granted_mode,
            phase,
            in_eye: false,
            rcm_point: None,
            target_depth: None,
            hand_eye: None,
            insertion_armed: false,
            perception_required: false,
            retina_normal: None,
        }
    }
}
