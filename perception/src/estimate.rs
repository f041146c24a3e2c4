//! What perception hands to the workflow and the watchdog: estimates with a confidence, or a
//! rejection with its reason — never a confident guess.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Why a volume could not support an estimate.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", content = "detail")]
pub enum Rejection {
    Blank,
    Saturated,
    TooNoisy,
    NeedleAbsent,
    /// The tip cannot be determined from this volume alone and no calibration is available.
    TipUndetermined,
    /// The OCT device delivered no volume for the scan (the reason as the device gave it).
    NoAcquisition(String),
    Other(String),
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Rejection::Blank => write!(f, "blank volume"),
            Rejection::Saturated => write!(f, "saturated volume"),
            Rejection::TooNoisy => write!(f, "noise too high for a reliable estimate"),
            Rejection::NeedleAbsent => write!(f, "no needle in the field"),
            Rejection::TipUndetermined => write!(f, "tip not determinable without a needle calibration"),
            Rejection::NoAcquisition(s) => write!(f, "no acquisition: {s}"),
            Rejection::Other(s) => write!(f, "{s}"),
        }
    }
}

/// One perception result for one volume, in frame O (metres). This is the message the watchdog
/// consumes (SR-DEPTH, SR-BLIND, SR-CONSIST, SR-TIMING).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PerceptionResult {
    /// Sequence number of the volume.
    pub volume_seq: u64,
    /// When the volume's acquisition finished (s, run clock).
    pub acquired_at: f64,
    /// When this result was produced (s, run clock).
    pub produced_at: f64,
    pub tip: Option<Vector3<f64>>,
    pub axis: Option<Vector3<f64>>,
    pub roll: Option<f64>,
    /// Signed tip depth below the ILM (m, positive under the ILM).
    pub depth: Option<f64>,
    /// Tip's distance above the RPE (m).
    pub rpe_margin: Option<f64>,
    pub ilm_z_at_tip: Option<f64>,
    /// 0 (no support) … 1.
    pub confidence: f64,
    pub rejected: Option<Rejection>,
    /// Which estimator produced it ("image" or "surrogate").
    pub source: EstimatorKind,
    /// How the retina has moved in frame O since the estimator's reference volume, when the
    /// volume shows enough of it to register (SR-CONSIST's eye-rotation check).
    #[serde(default)]
    pub retina_motion: Option<RetinaMotion>,
}

/// The rigid motion of the retina seen by the OCT since a reference volume. The OCT and the
/// robot are fixed in the room, so a retina that moves in frame O is eye motion: a rotation of
/// the globe about its centre slides the retina under the field and carries the trocar with it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RetinaMotion {
    /// Sequence number of the reference volume.
    pub reference_seq: u64,
    /// Translation of the retina at `centre`, frame O (m): x, y lateral, z axial.
    pub translation: Vector3<f64>,
    /// Rotation of the retina about the axis through `centre` along O's z (rad, right-handed).
    pub twist: f64,
    /// The retinal point (frame O, on the ILM of the reference) the motion is measured at.
    pub centre: Vector3<f64>,
    /// One standard deviation of the lateral translation's measurement (m).
    pub uncertainty: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EstimatorKind {
    Image,
    Surrogate,
}

impl PerceptionResult {
    pub fn rejected(volume_seq: u64, acquired_at: f64, produced_at: f64, reason: Rejection, source: EstimatorKind) -> Self {
        Self {
            volume_seq,
            acquired_at,
            produced_at,
            tip: None,
            axis: None,
            roll: None,
            depth: None,
            rpe_margin: None,
            ilm_z_at_tip: None,
            confidence: 0.0,
            rejected: Some(reason),
            source,
            retina_motion: None,
        }
    }

    /// Whether it carries a usable depth.
    pub fn has_depth(&self) -> bool {
        self.rejected.is_none() && self.depth.is_some()
    }
}
