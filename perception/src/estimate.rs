//! What perception hands to the workflow and the watchdog: estimates with a confidence, or a
//! rejection with its reason — never a confident guess.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Why a volume could not support an estimate. Lengths in metres. Texts are shared (`Arc<str>`):
/// the control cycle clones results to record them, and a clone must not allocate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", content = "detail")]
pub enum Rejection {
    Blank,
    Saturated,
    TooNoisy,
    NeedleAbsent,
    /// Needle cross-sections are in view (`seen`), but too few of them form one needle
    /// (`on_needle`) to localize it from (`needed`).
    NeedleNotLocalized {
        seen: usize,
        on_needle: usize,
        needed: usize,
    },
    /// The needle is in view with its shaft above the imaging range: `ghosts` of its sections
    /// show only as their mirror ghost (thesis Fig. 3.1b), `on_needle` in range, fewer than the
    /// `needed` to localize it from (only the bevel face may be in range).
    NeedleAboveRange {
        ghosts: usize,
        on_needle: usize,
        needed: usize,
    },
    /// The tip cannot be determined from this volume alone and no calibration is available.
    TipUndetermined,
    /// The OCT device delivered no volume for the scan (the reason as the device gave it).
    NoAcquisition(Arc<str>),
    /// No estimator could be set up (the reason), so every volume is refused.
    EstimatorUnavailable(Arc<str>),
    /// The voxel data does not fill the stated dimensions.
    MalformedVolume {
        dims: [usize; 3],
        bytes: usize,
    },
    /// A voxel size that is not finite and positive.
    InvalidVoxelSize([f64; 3]),
    /// The fitted needle pose disagrees with the segmented needle.
    PoseInconsistentWithNeedle,
    /// The fitted needle pose disagrees with the visual tip.
    PoseInconsistentWithVisualTip,
    /// The CAD needle's silhouette at the tip end, at its best fit, misses the observed section
    /// extents by `rms`, more than `limit` (`LocalizeOptions::max_tip_end_misfit_columns` A-scan
    /// spacings): what ends there is most likely not the tip.
    TipEndMisfit {
        rms: f64,
        limit: f64,
    },
    PoseNotConverged,
    /// No ILM under the tip to measure the depth from.
    NoRetinaUnderTip,
    /// The microcannula's main body is not in view: its fitted diameter is not the model's.
    BodyDiameterMismatch {
        fitted: f64,
        model: f64,
    },
    /// The microcannula's main body is not in view: the tip-to-body length is not the model's.
    BodyStartMismatch {
        measured: f64,
        model: f64,
    },
    /// The needle model has no body/thin-part feature to calibrate (Ch. 5 needs a microcannula).
    NoCalibrationFeature {
        needle: Arc<str>,
    },
    /// The calibration found no width profile or body axis.
    BodyAxisNotFound,
    /// The calibration found no thin part.
    ThinPartNotFound,
    /// The calibration's SR-ICP did not converge.
    CalibrationFitNotConverged,
    /// The encoder-predicted tip lies off the imaged needle axis by `off_axis` (`allowed`).
    PredictionOffAxis {
        off_axis: f64,
        allowed: f64,
    },
    PredictionOutsideField,
    /// No retinal surface in the volume.
    NoRetinalSurface,
    /// No retinal surface under the encoder-predicted tip.
    NoRetinaUnderPrediction,
    /// The imaged tip lies `distance` from the encoder track of `volumes` volumes (`gate`).
    OffEncoderTrack {
        distance: f64,
        volumes: usize,
        gate: f64,
    },
    /// The visible needle's radius (`seen`, from its own points) exceeds the CAD model's
    /// (`model`) by more than the data resolve (`tolerance`): the model is of a thinner needle.
    NeedleModelMismatch {
        seen: f64,
        model: f64,
        tolerance: f64,
    },
    /// A flexible needle in the tissue whose bend the detections do not measure (the reason):
    /// its straight prediction may be off by the bend.
    BendUnmeasured(Arc<str>),
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Rejection::Blank => write!(f, "blank volume"),
            Rejection::Saturated => write!(f, "saturated volume"),
            Rejection::TooNoisy => write!(f, "noise too high for a reliable estimate"),
            Rejection::NeedleAbsent => write!(f, "no needle in the field"),
            Rejection::NeedleNotLocalized { seen, on_needle, needed } => {
                write!(f, "needle in view but not localizable: {seen} needle cross-sections seen, {on_needle} on one needle, {needed} needed")
            }
            Rejection::NeedleAboveRange { ghosts, on_needle, needed } => {
                write!(f, "needle in view with its shaft above the imaging range: {ghosts} sections seen only as their mirror ghost, {on_needle} in range, {needed} needed")
            }
            Rejection::TipUndetermined => write!(f, "tip not determinable without a needle calibration"),
            Rejection::NoAcquisition(s) => write!(f, "no acquisition: {s}"),
            Rejection::EstimatorUnavailable(s) => write!(f, "{s}"),
            Rejection::MalformedVolume { dims: [nx, ny, nz], bytes } => write!(f, "volume of {nx}×{ny}×{nz} with {bytes} bytes cannot be processed"),
            Rejection::InvalidVoxelSize(size) => write!(f, "invalid voxel size {size:?}"),
            Rejection::PoseInconsistentWithNeedle => write!(f, "needle pose inconsistent with the visible needle"),
            Rejection::PoseInconsistentWithVisualTip => write!(f, "needle pose inconsistent with the visual tip"),
            Rejection::TipEndMisfit { rms, limit } => {
                write!(f, "the needle model's tip end misses the visible sections by {:.1} um rms (limit {:.1} um)", rms * 1e6, limit * 1e6)
            }
            Rejection::PoseNotConverged => write!(f, "needle pose did not converge"),
            Rejection::NoRetinaUnderTip => write!(f, "no retinal surface under the tip"),
            Rejection::BodyDiameterMismatch { fitted, model } => {
                write!(f, "main body not in view: fitted diameter {:.0} µm, the needle's {:.0} µm", fitted * 1e6, model * 1e6)
            }
            Rejection::BodyStartMismatch { measured, model } => {
                write!(f, "main body not in view: tip to body start {:.0} µm, the needle's {:.0} µm", measured * 1e6, model * 1e6)
            }
            Rejection::NoCalibrationFeature { needle } => {
                write!(f, "needle `{needle}` has no body/thin-part feature to calibrate (Ch. 5 needs a microcannula)")
            }
            Rejection::BodyAxisNotFound => write!(f, "width profile / body axis not found"),
            Rejection::ThinPartNotFound => write!(f, "thin part not found"),
            Rejection::CalibrationFitNotConverged => write!(f, "SR-ICP did not converge"),
            Rejection::PredictionOffAxis { off_axis, allowed } => {
                write!(f, "encoder-predicted tip {:.0} um off the imaged needle axis (allowed {:.0} um)", off_axis * 1e6, allowed * 1e6)
            }
            Rejection::PredictionOutsideField => write!(f, "encoder-predicted tip outside the OCT field"),
            Rejection::NoRetinalSurface => write!(f, "no retinal surface in the volume"),
            Rejection::NoRetinaUnderPrediction => write!(f, "no retinal surface under the predicted tip"),
            Rejection::OffEncoderTrack { distance, volumes, gate } => {
                write!(f, "image tip {:.0} um from the encoder track of {volumes} volumes (gate {:.0} um)", distance * 1e6, gate * 1e6)
            }
            Rejection::NeedleModelMismatch { seen, model, tolerance } => {
                write!(f, "visible needle radius {:.1} um is not the model's {:.1} um (tolerance {:.1} um)", seen * 1e6, model * 1e6, tolerance * 1e6)
            }
            Rejection::BendUnmeasured(s) => write!(f, "flexible needle's bend under the retina not measured: {s}"),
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
