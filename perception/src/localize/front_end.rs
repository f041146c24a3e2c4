//! The stages shared by [`localize`](super::localize) and
//! [`calibrate_needle`](super::calibrate_needle): the volume's checks, the quality gates and the
//! segmentation.

use super::{LocalizeOptions, StageTimings};
use crate::axis::needle_axis;
use crate::estimate::Rejection;
use crate::needle::{NeedleKind, NeedleModel};
use crate::quality::{assess, burst_bscans, bursts_clear_of_tip, decisive_refusal, gate, QualityReport, PROBE_STEP};
use crate::segmentation::{bscan_stats, segment_bscans, BscanStats, Ghosts, RetinaSplit, Segmentation, SegmentationOptions};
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

/// Whether the segmentation found the needle: enough boxes on it, and its visual tip.
fn needle_found(seg: &Segmentation, options: &LocalizeOptions) -> bool {
    seg.boxes.len() >= options.min_needle_boxes && seg.visual_tip.is_some()
}

/// The segmentation of a volume that passed the quality gates ([`segment_with_ghosts`]), and a
/// straight needle whose cluster joined the retina's split from it where it stays clear of the
/// ILM (`Segmentation::split_from_retina`).
pub fn segment_needle(volume: &Volume, stats: &[BscanStats], seg_opts: &SegmentationOptions, model: &NeedleModel, options: &LocalizeOptions) -> Segmentation {
    let mut seg = segment_with_ghosts(volume, stats, seg_opts, model, options);
    if seg.merged_with_retina && model.kind == NeedleKind::Straight {
        if let Some(axis) = boxes_axis(&seg, volume, model, options) {
            let split = RetinaSplit {
                radius: tube_radius(model, options),
                margin: options.tissue_contact_margin,
                tolerance: seg_opts.clustering_tolerance(volume.voxel_size[1]),
            };
            seg.split_from_retina(&axis.line, &split, volume.dims[1]);
        }
    }
    seg
}

/// The axis of the segmentation's needle boxes (Eq. 3.2), as the later stages fit it.
fn boxes_axis(seg: &Segmentation, volume: &Volume, model: &NeedleModel, options: &LocalizeOptions) -> Option<crate::axis::AxisEstimate> {
    needle_axis(&seg.boxes, model.diameter, volume.meta.distortion.as_ref(), seg.tip_at_low_y, options.axis_threshold, options.seed)
}

/// Radius of the needle's tube about a fitted axis: the needle's radius and the axis' tolerance.
fn tube_radius(model: &NeedleModel, options: &LocalizeOptions) -> f64 {
    0.5 * model.diameter + options.axis_threshold
}

/// The segmentation of a volume that passed the quality gates, with the mirror ghosts dropped —
/// or, for a needle not found without them or barely (fewer than twice the boxes a needle
/// needs, and more ghosts than boxes: the shaft mostly above the range), mirrored back where
/// they extend the needle seen directly (if any). Then the needle's cluster is grown along the
/// ghosts' axis to the part the range shows directly (`Segmentation::extend_along_axis`), which
/// may be its bevel face alone.
fn segment_with_ghosts(volume: &Volume, stats: &[BscanStats], seg_opts: &SegmentationOptions, model: &NeedleModel, options: &LocalizeOptions) -> Segmentation {
    let bscans = segment_bscans(volume, stats, seg_opts);
    let seg = bscans.assemble(volume, seg_opts, Ghosts::Dropped);
    let enough_ghosts = seg.mirror_ghosts >= options.min_needle_boxes;
    let thin_direct_view = seg.boxes.len() < 2 * options.min_needle_boxes && seg.mirror_ghosts > seg.boxes.len();
    if !enough_ghosts || (needle_found(&seg, options) && !thin_direct_view) {
        return seg;
    }
    let mut mirrored = bscans.assemble(volume, seg_opts, Ghosts::MirroredBack);
    // The ghosts must extend the needle seen directly (as many of them on it as make a needle,
    // and most of its direct boxes kept), not make a needle of their own or lie apart from it:
    // upturned arcs of the retina also pass as ghosts, and mirrored back they cluster apart.
    let ghosts_kept = mirrored.boxes.iter().filter(|b| b.is_mirrored()).count();
    let direct_kept = mirrored.boxes.len() - ghosts_kept;
    let extends = ghosts_kept >= options.min_needle_boxes && 2 * direct_kept >= seg.boxes.len();
    if !needle_found(&mirrored, options) || (needle_found(&seg, options) && !extends) {
        return seg;
    }
    if let Some(axis) = boxes_axis(&mirrored, volume, model, options) {
        let tolerance = seg_opts.clustering_tolerance(volume.voxel_size[1]);
        mirrored.extend_along_axis(&axis.line, tube_radius(model, options), tolerance, volume.dims[1]);
    }
    mirrored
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
    let seg = segment_needle(volume, &stats, &seg_opts, model, options);
    t.segmentation_ms = ms(t1);
    let bursts = burst_bscans(&stats, &report, &options.gates);
    let needle_found = needle_found(&seg, options);
    if !bursts.is_empty() && !bursts_clear_of_tip(&bursts, seg.tip_bscan.filter(|_| needle_found), seg.tip_at_low_y) {
        return Err((Rejection::TooNoisy, Some(report)));
    }
    if !needle_found {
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
