//! The proofs the phases hand on. Each is made only by its phase (the fields are private to
//! [`crate::control_core::phases`]), none is `Clone`, and each phase consumes its predecessor's proof by value,
//! carrying inside its own what the later phases still need: the chain
//! [`TrocarAlignment`] → [`RcmRegistration`] → [`AboveTarget`] → [`HandEyeCalibration`] →
//! [`InsertionApproval`] → [`TargetReached`] → [`InjectionComplete`] → [`Retracted`].

use nalgebra::{Isometry3, Vector3};

/// Proof: the tip is at the trocar entrance with the needle along the trocar axis.
#[derive(Debug, PartialEq)]
pub struct TrocarAlignment {
    pub(super) tip_r: Vector3<f64>,
}

/// Proof: the RCM point is registered (frame R), λ = 1.
#[derive(Debug, PartialEq)]
pub struct RcmRegistration {
    pub(super) point_r: Vector3<f64>,
}

impl RcmRegistration {
    /// The registered RCM point `x_rcm` in frame R.
    pub fn point(&self) -> Vector3<f64> {
        self.point_r
    }
}

/// Proof: the tip is above the target, inside the OCT field, at least the stand-off above the
/// ILM by an OCT estimate, under the RCM of `registration`.
#[derive(Debug, PartialEq)]
pub struct AboveTarget {
    pub(super) registration: RcmRegistration,
    pub(super) height: f64,
}

impl AboveTarget {
    /// The confirmed height of the tip above the ILM (m).
    pub fn height(&self) -> f64 {
        self.height
    }
}

/// Proof: a hand-eye calibration `T_RO` whose residual is within the SR-CAL limits, taken under
/// the RCM of `registration`.
#[derive(Debug, PartialEq)]
pub struct HandEyeCalibration {
    pub(super) registration: RcmRegistration,
    pub(super) t_ro: Isometry3<f64>,
    pub(super) residual_mean: f64,
    pub(super) residual_max: f64,
}

impl HandEyeCalibration {
    /// `T_RO`: OCT frame to robot frame.
    pub fn transform(&self) -> Isometry3<f64> {
        self.t_ro
    }
    /// Mean residual of the fit (m).
    pub fn residual_mean(&self) -> f64 {
        self.residual_mean
    }
    /// Largest residual of the fit (m).
    pub fn residual_max(&self) -> f64 {
        self.residual_max
    }
    /// The registration the calibration was taken under.
    pub fn registration(&self) -> &RcmRegistration {
        &self.registration
    }
}

/// Proof: the insertion was approved (operator or simulation auto-approval) with the watchdog
/// armed, for `calibration` (and the registration in it).
#[derive(Debug, PartialEq)]
pub struct InsertionApproval {
    pub(super) calibration: HandEyeCalibration,
    pub(super) approved_at: f64,
}

impl InsertionApproval {
    /// Simulated time of the approval (s).
    pub fn approved_at(&self) -> f64 {
        self.approved_at
    }
    /// The calibration the insertion was approved with.
    pub fn calibration(&self) -> &HandEyeCalibration {
        &self.calibration
    }
}

/// Proof: the tip reached the target depth within tolerance (by the last estimate). Carries the
/// registration and the slider position at the entry, for the retraction.
#[derive(Debug, PartialEq)]
pub struct TargetReached {
    pub(super) registration: RcmRegistration,
    pub(super) depth: f64,
    pub(super) slider_at_entry: f64,
}

impl TargetReached {
    /// The estimated depth below the ILM the insertion ended on (m).
    pub fn depth(&self) -> f64 {
        self.depth
    }
}

/// Proof: the injection dwell is complete; carries what the retraction needs.
#[derive(Debug, PartialEq)]
pub struct InjectionComplete {
    pub(super) registration: RcmRegistration,
    pub(super) slider_at_entry: f64,
}

/// Proof: the needle is out of the eye.
#[derive(Debug, PartialEq)]
pub struct Retracted(pub(super) ());
