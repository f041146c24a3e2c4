//! The stages shared by [`localize`](super::localize) and
//! [`calibrate_needle`](super::calibrate_needle): the volume's checks, the quality gates and the
//! segmentation.

use super::{LocalizeOptions, StageTimings};
use crate::estimate::Rejection;
use crate::needle::NeedleModel;
use crate::quality::{assess, burst_bscans, bursts_clear_of_tip, decisive_refusal, gate, QualityReport, PROBE_STEP};
use crate::segmentation::{bscan_stats, segment, BscanStats, Segmentation, SegmentationOptions};
use crate::volume::Volume;
use rayon::prelude::*;
use std::time::Instant;

/// Milliseconds elapsed since `since`.
pub(super) fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

/// The given segmentation options, or the needle model's defaults.
fn segmentation_options(model: &NeedleModel, options: &LocalizeOptions) -> SegmentationOptions {
    options.segmentation.clone().unwrap_or_else(|| SegmentationOptions::for_needle(model.diameter, model.tip_diameter()))
}

/// A volume too small for the stages or with a non-positive voxel size is malformed.
fn check_volume(volume: &Volume) -> Result<(), Rejection> {
    let [nx, ny, nz] = volume.dims;
    if nx < 16 || ny < 4 || nz < 32 || volume.data.len() != nx * ny * nz {
        return Err(Rejection::MalformedVolume { dims: [nx, ny, nz], bytes: volume.data.len() });
    }
    if !volume.voxel_size.iter().all(|v| v.is_finite() && *v > 0.0) {
        return Err(Rejection::InvalidVoxelSize(volume.voxel_size));
    }
    Ok(())
}

/// Checks, gates and segmentation of one volume: the segmentation and the quality report, or the
/// rejection (with the report once the gates ran).
pub(super) fn front_end(
    volume: &Volume,
    model: &NeedleModel,
    options: &LocalizeOptions,
    t: &mut StageTimings,
) -> Result<(Segmentation, QualityReport), (Rejection, Option<QualityReport>)> {
    check_volume(volume).map_err(|r| (r, None))?;
    let seg_opts = segmentation_options(model, options);
    let t0 = Instant::now();
    let nz = volume.dims[2];
    let stats_of = |y: usize| bscan_stats(volume.bscan(y), nz, &seg_opts);
    // A probe of every PROBE_STEP-th B-scan first: an unusable volume is refused on it alone.
    let ny = volume.dims[1];
    let probe: Vec<BscanStats> = (0..ny).into_par_iter().step_by(PROBE_STEP).map(stats_of).collect();
    if let Some(reason) = decisive_refusal(&probe, &options.gates) {
        t.quality_ms = ms(t0);
        return Err((reason, Some(assess(&probe))));
    }
    let stats: Vec<BscanStats> = (0..ny).into_par_iter().map(|y| if y % PROBE_STEP == 0 { probe[y / PROBE_STEP] } else { stats_of(y) }).collect();
    let report = assess(&stats);
    t.quality_ms = ms(t0);
    gate(&report, &options.gates).map_err(|r| (r, Some(report)))?;
    let t1 = Instant::now();
    let seg = segment(volume, &stats, &seg_opts);
    t.segmentation_ms = ms(t1);
    let bursts = burst_bscans(&stats, &report, &options.gates);
    let needle_found = seg.boxes.len() >= options.min_needle_boxes && seg.visual_tip.is_some();
    if !bursts.is_empty() && !bursts_clear_of_tip(&bursts, seg.tip_bscan.filter(|_| needle_found), seg.tip_at_low_y) {
        return Err((Rejection::TooNoisy, Some(report)));
    }
    if seg.boxes.len() < options.min_needle_boxes || seg.visual_tip.is_none() {
        // Needle-shaped cross-sections seen anywhere in the volume, or the mirror ghosts of as
        // many, mean a needle is in view: refusing it as absent would tell the workflow the wrong
        // thing.
        let (on_needle, needed) = (seg.boxes.len(), options.min_needle_boxes);
        let reason = if seg.mirror_ghosts >= needed {
            Rejection::NeedleAboveRange { ghosts: seg.mirror_ghosts, on_needle, needed }
        } else if seg.voted_boxes > 0 {
            Rejection::NeedleNotLocalized { seen: seg.voted_boxes, on_needle, needed }
        } else {
            Rejection::NeedleAbsent
        };
        return Err((reason, Some(report)));
    }
    Ok((seg, report))
}
