//! The whole pipeline of SPEC §5 on one volume: quality gates, segmentation, axis, SR-ICP pose,
//! (for a microcannula in tissue) the tip from a calibration by Eq. 5.7, the retinal surface,
//! the signed depth and the RPE margin — with the time each stage took.
//!
//! Honest failure: a volume that cannot support an estimate gives a `Rejection` with confidence 0.
//! In particular a needle whose tip is in the tissue is never guessed: a straight (or flexible)
//! needle has no visible feature at a known distance from its tip, so it gives
//! `TipUndetermined`; a microcannula needs a calibration made above the retina (Eq. 5.7).

mod calibrate;
mod front_end;
mod stages;
mod tip_end;

#[cfg(test)]
mod cannula_tests;
#[cfg(test)]
mod distortion_tests;
#[cfg(test)]
mod noise_tests;
#[cfg(test)]
mod tests;

pub use calibrate::{calibrate_needle, BODY_DIMENSION_TOLERANCE};
pub use front_end::segment_needle;
pub use tip_end::tip_end_observations;

use crate::axis::AxisEstimate;
use crate::calibration::NeedleCalibration;
use crate::estimate::{EstimatorKind, PerceptionResult, Rejection};
use crate::needle::NeedleModel;
use crate::pose::{PoseEstimate, PoseOptions, TipEndFit};
use crate::quality::{QualityGates, QualityReport};
use crate::segmentation::SegmentationOptions;
use crate::surface::{SurfaceGrid, SurfaceOptions};
use crate::volume::Volume;
use front_end::{front_end, ms};
use nalgebra::Vector3;
use stages::Stages;
use std::sync::Arc;
use std::time::Instant;

/// Options of [`localize`]. Lengths in metres.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalizeOptions {
    /// None: derived from the needle model.
    pub segmentation: Option<SegmentationOptions>,
    /// RANSAC line threshold (thesis: 0.05 mm).
    pub axis_threshold: f64,
    pub pose: PoseOptions,
    pub surface: SurfaceOptions,
    pub gates: QualityGates,
    /// Fewest accepted needle boxes for a needle to be present.
    pub min_needle_boxes: usize,
    /// The tip is taken as in the tissue when it is less than this above the ILM.
    pub tissue_contact_margin: f64,
    /// Largest rms misfit of the tip-end silhouette fit, in A-scan spacings: the section extents
    /// are measured in whole A-scans, so the CAD silhouette of the true tip end matches them to
    /// within about one; beyond this the fit has mostly found something else, and the volume is
    /// refused (`TipEndMisfit`) rather than a tip reported that may be tens of µm off (the
    /// trade on the randomized volumes is in BENCHMARKS.md).
    pub max_tip_end_misfit_columns: f64,
    /// Whether to reconstruct the RPE.
    pub rpe: bool,
    pub volume_seq: u64,
    /// Seed of every RANSAC.
    pub seed: u64,
}

impl Default for LocalizeOptions {
    fn default() -> Self {
        Self {
            segmentation: None,
            axis_threshold: 0.05e-3,
            pose: PoseOptions::default(),
            surface: SurfaceOptions::default(),
            gates: QualityGates::default(),
            min_needle_boxes: 4,
            tissue_contact_margin: 15e-6,
            max_tip_end_misfit_columns: 1.5,
            rpe: true,
            volume_seq: 0,
            seed: 0x5EED,
        }
    }
}

/// Wall time per stage (ms).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimings {
    pub quality_ms: f64,
    pub segmentation_ms: f64,
    pub axis_ms: f64,
    pub pose_ms: f64,
    /// ILM reconstruction and, concurrently, the RPE (wall time of both).
    pub surface_ms: f64,
    /// The RPE branch alone (runs inside `surface_ms`).
    pub rpe_ms: f64,
    pub total_ms: f64,
}

impl StageTimings {
    /// The per-stage median over repeated runs (each stage on its own, so the stages need not
    /// add up to the total); zeros for none.
    pub fn median_of(runs: &[StageTimings]) -> StageTimings {
        let median = |f: fn(&StageTimings) -> f64| crate::stats::median(&runs.iter().map(f).collect::<Vec<_>>()).unwrap_or(0.0);
        StageTimings {
            quality_ms: median(|t| t.quality_ms),
            segmentation_ms: median(|t| t.segmentation_ms),
            axis_ms: median(|t| t.axis_ms),
            pose_ms: median(|t| t.pose_ms),
            surface_ms: median(|t| t.surface_ms),
            rpe_ms: median(|t| t.rpe_ms),
            total_ms: median(|t| t.total_ms),
        }
    }
}

/// The result and what led to it.
#[derive(Debug, Clone)]
pub struct Localization {
    pub result: PerceptionResult,
    pub timings: StageTimings,
    pub quality: Option<QualityReport>,
    pub visual_tip: Option<Vector3<f64>>,
    pub axis: Option<AxisEstimate>,
    pub pose: Option<PoseEstimate>,
    /// The tip-end silhouette fit that placed the tip along the axis, when it ran.
    pub tip_end: Option<TipEndFit>,
    /// Whether the tip was judged to be in the tissue.
    pub in_tissue: bool,
    /// Whether the tip came from the calibration (Eq. 5.7).
    pub from_calibration: bool,
    pub needle_points: usize,
    pub retina_points: usize,
    /// The reconstructed ILM and RPE surfaces (frame O), once the volume passed the quality
    /// gates and the segmentation: callers that place a tip the volume cannot (SPEC §5.6 fusion)
    /// measure its depth on these rather than segmenting the volume again.
    pub ilm: Option<Arc<SurfaceGrid>>,
    pub rpe: Option<Arc<SurfaceGrid>>,
}

/// A [`Localization`] that reports only the rejection (confidence 0) and the timings and quality
/// measured before it; the callers fill in what the stages found up to there.
fn rejection(volume_seq: u64, acquired_at: f64, reason: Rejection, timings: StageTimings, quality: Option<QualityReport>) -> Localization {
    Localization {
        result: PerceptionResult::rejected(volume_seq, acquired_at, acquired_at, reason, EstimatorKind::Image),
        timings,
        quality,
        visual_tip: None,
        axis: None,
        pose: None,
        tip_end: None,
        in_tissue: false,
        from_calibration: false,
        needle_points: 0,
        retina_points: 0,
        ilm: None,
        rpe: None,
    }
}

/// Localize the needle tip and its depth under the ILM in one volume (SPEC §5 steps 1–7).
/// `calibration` is a needle calibration made above the retina (needed for a microcannula whose
/// tip is in the tissue). `produced_at` is set to the acquisition end; the caller stamps its own
/// clock over it.
///
/// The stages, in order: the front end (checks, quality gates, segmentation), the retinal
/// surfaces, the axis, the pose and its tip-end fit, whether the model is the needle in view
/// (`model_fit`), the tissue-contact check, the tip's placement
/// (from the pose, or by Eq. 5.7 from a calibration) and its depth and confidence.
pub fn localize(volume: &Volume, model: &NeedleModel, calibration: Option<&NeedleCalibration>, options: &LocalizeOptions) -> Localization {
    let start = Instant::now();
    let mut timings = StageTimings::default();
    let acquired_at = volume.meta.acquired_at + volume.meta.acquisition_time;
    let reject =
        |reason: Rejection, timings: StageTimings, quality: Option<QualityReport>| rejection(options.volume_seq, acquired_at, reason, timings, quality);
    let (seg, quality) = match front_end(volume, model, options, &mut timings) {
        Ok(v) => v,
        Err((reason, quality)) => {
            timings.total_ms = ms(start);
            return reject(reason, timings, quality);
        }
    };
    let stages = Stages::new(volume, model, options, &seg);
    let (ilm, rpe) = stages.surfaces(&quality, &mut timings);
    let visual_depth = ilm.depth_of(&stages.visual_tip, stages.k);
    let axis = stages.axis(&mut timings);
    let (pose, tip_end) = stages.pose(axis.as_ref(), &ilm, &mut timings);

    let in_tissue = match stages
        .tip_end_fits(tip_end.as_ref())
        .and_then(|()| stages.model_fit(pose.as_ref()))
        .and_then(|()| stages.tissue_contact(visual_depth, pose.as_ref(), axis.as_ref(), &ilm))
    {
        Ok(in_tissue) => in_tissue,
        Err(reason) => {
            timings.total_ms = ms(start);
            let mut l = reject(reason, timings, Some(quality));
            l.visual_tip = seg.visual_tip;
            l.pose = pose;
            l.tip_end = tip_end;
            (l.ilm, l.rpe) = (Some(Arc::new(ilm)), rpe.map(Arc::new));
            return l;
        }
    };
    let placed = match stages.place_tip(calibration, pose.as_ref(), axis.as_ref(), in_tissue) {
        Ok(placed) => placed,
        Err(reason) => {
            timings.total_ms = ms(start);
            let mut l = reject(reason, timings, Some(quality));
            l.result.axis = axis.as_ref().map(|a| a.line.direction);
            l.visual_tip = seg.visual_tip;
            l.axis = axis;
            l.pose = pose;
            l.tip_end = tip_end;
            l.in_tissue = in_tissue;
            l.needle_points = seg.needle.len();
            l.retina_points = seg.retina.len();
            (l.ilm, l.rpe) = (Some(Arc::new(ilm)), rpe.map(Arc::new));
            return l;
        }
    };
    let Some(result) = stages.result(&placed, &ilm, rpe.as_ref(), &quality, acquired_at) else {
        timings.total_ms = ms(start);
        return reject(Rejection::NoRetinaUnderTip, timings, Some(quality));
    };
    timings.total_ms = ms(start);
    Localization {
        result,
        timings,
        quality: Some(quality),
        visual_tip: seg.visual_tip,
        axis,
        pose,
        tip_end,
        in_tissue,
        from_calibration: placed.from_calibration,
        needle_points: seg.needle.len(),
        retina_points: seg.retina.len(),
        ilm: Some(Arc::new(ilm)),
        rpe: rpe.map(Arc::new),
    }
}
