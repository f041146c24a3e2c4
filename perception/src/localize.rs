//! The whole pipeline of SPEC §5 on one volume: quality gates, segmentation, axis, SR-ICP pose,
//! (for a microcannula in tissue) the tip from a calibration by Eq. 5.7, the retinal surface,
//! the signed depth and the RPE margin — with the time each stage took.
//!
//! Honest failure: a volume that cannot support an estimate gives a `Rejection` with confidence 0.
//! In particular a needle whose tip is in the tissue is never guessed: a straight (or flexible)
//! needle has no visible feature at a known distance from its tip, so it gives
//! `TipUndetermined`; a microcannula needs a calibration made above the retina (Eq. 5.7).

use crate::axis::{needle_axis, AxisEstimate};
use crate::calibration::{average, bevel_from_points, body_features, thin_part_axis, NeedleCalibration};
use crate::estimate::{EstimatorKind, PerceptionResult, Rejection};
use crate::geometry::rotation_between;
use crate::geometry::Line3;
use crate::needle::{NeedleKind, NeedleModel};
use crate::pose::{axial_constraint, estimate_pose, fit_tip_end, PoseEstimate, PoseOptions, SectionObservation, TipEndFit};
use crate::quality::{assess, burst_bscans, bursts_clear_of_tip, gate, noise_confidence, QualityGates, QualityReport};
use crate::segmentation::{bscan_stats, segment, topmost_columns, BscanStats, Segmentation, SegmentationOptions};
use crate::surface::{rpe_points, SurfaceGrid, SurfaceOptions};
use crate::volume::{Distortion, Volume};
use nalgebra::Vector3;
use rayon::prelude::*;
use std::sync::Arc;
use std::time::Instant;

/// Slide (m) of the SR-ICP pose along its axis used to test whether its points fix the tip there
/// ([`axial_constraint`]), and the RMS residual increase (m) below which they do not: a visible
/// bevel face (β = 15°) slid by 40 µm moves ≈ 10 µm off its points.
const AXIAL_PROBE: f64 = 40e-6;
const MIN_AXIAL_RMS: f64 = 3e-6;
/// Where a section's lateral edge lies past the centre of its outermost needle column, in
/// A-scans (`tip_end_observations`). Half a column would be right for a column counted when its
/// centre lies inside the section; the topmost-above-threshold test also counts the column just
/// outside a blurred edge, and with half a column the tip-end fit matched these too-wide
/// sections by placing the tip ahead of the truth along the axis: +4.8…+5.0 µm at full
/// resolution (3 `subretinal sim-volume` seeds at the workflow pose) and +9.3…+10.7 µm at half
/// (6 seeds); −5.2…−5.3 and −5.2…−7.6 µm with no pad. A quarter column leaves −0.4…−0.5 µm at
/// full and +1.1…+2.8 µm at half — the same fraction of a column at both, so a property of the
/// edge test, not of one resolution.
const SECTION_EDGE_PAD: f64 = 0.25;

/// How far along the axis (m) the tip may lie ahead of its first visible section, as
/// `(least, most)`: the first B-scan in which the needle is found is the tip's own or up to two
/// B-scans behind it (a thin needle's small sections at the tip end fall below the fit or off its
/// cluster), each B-scan `s_y / |n_y|` along a needle crossing the B-scans with direction `n`,
/// and the bevel's side of the tip is undecided (a tip diameter more). This is the range the
/// tip-end fit searches and how far above the tip the visual tip may be.
fn tip_lead(sy: f64, n: &Vector3<f64>, tip_diameter: f64) -> (f64, f64) {
    let per_bscan = sy / n.y.abs().max(0.05);
    (per_bscan + tip_diameter / 2.0, 2.0 * per_bscan + tip_diameter)
}

/// How far (m) the CAD tip may lie from the visual tip: a needle diameter plus two B-scan
/// spacings `sy`; a pose whose tip is farther is inconsistent with the visible needle.
fn visual_tip_reach(model: &NeedleModel, sy: f64) -> f64 {
    model.tip_diameter() + 2.0 * sy
}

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

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

fn segmentation_options(model: &NeedleModel, options: &LocalizeOptions) -> SegmentationOptions {
    options.segmentation.clone().unwrap_or_else(|| SegmentationOptions::for_needle(model.diameter, model.tip_diameter()))
}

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

/// Stages shared by [`localize`] and [`calibrate_needle`]: checks, gates, segmentation.
fn front_end(
    volume: &Volume,
    model: &NeedleModel,
    options: &LocalizeOptions,
    t: &mut StageTimings,
) -> Result<(Segmentation, QualityReport), (Rejection, Option<QualityReport>)> {
    check_volume(volume).map_err(|r| (r, None))?;
    let seg_opts = segmentation_options(model, options);
    let t0 = Instant::now();
    let nz = volume.dims[2];
    let stats: Vec<BscanStats> = (0..volume.dims[1]).into_par_iter().map(|y| bscan_stats(volume.bscan(y), nz, &seg_opts)).collect();
    let report = assess(&stats);
    t.quality_ms = ms(t0);
    gate(&report, &options.gates).map_err(|r| (r, Some(report)))?;
    let t1 = Instant::now();
    let seg = segment(volume, &stats, &seg_opts);
    t.segmentation_ms = ms(t1);
    let bursts = burst_bscans(&stats, &options.gates);
    let needle_found = seg.boxes.len() >= options.min_needle_boxes && seg.visual_tip.is_some();
    if !bursts.is_empty() && !bursts_clear_of_tip(&bursts, seg.tip_bscan.filter(|_| needle_found), seg.tip_at_low_y) {
        return Err((Rejection::TooNoisy, Some(report)));
    }
    if seg.boxes.len() < options.min_needle_boxes || seg.visual_tip.is_none() {
        return Err((Rejection::NeedleAbsent, Some(report)));
    }
    Ok((seg, report))
}

/// Localize the needle tip and its depth under the ILM in one volume (SPEC §5 steps 1–7).
/// `calibration` is a needle calibration made above the retina (needed for a microcannula whose
/// tip is in the tissue). `produced_at` is set to the acquisition end; the caller stamps its own
/// clock over it.
pub fn localize(volume: &Volume, model: &NeedleModel, calibration: Option<&NeedleCalibration>, options: &LocalizeOptions) -> Localization {
    let start = Instant::now();
    let mut timings = StageTimings::default();
    let acquired_at = volume.meta.acquired_at + volume.meta.acquisition_time;
    let reject = |reason: Rejection, timings: StageTimings, quality: Option<QualityReport>| Localization {
        result: PerceptionResult::rejected(options.volume_seq, acquired_at, acquired_at, reason, EstimatorKind::Image),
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
    };
    let (seg, quality) = match front_end(volume, model, options, &mut timings) {
        Ok(v) => v,
        Err((reason, quality)) => {
            timings.total_ms = ms(start);
            return reject(reason, timings, quality);
        }
    };
    let distortion = volume.meta.distortion.as_ref();
    let visual_tip = seg.visual_tip.unwrap_or_default();
    let extent = [volume.dims[0] as f64 * volume.voxel_size[0], volume.dims[1] as f64 * volume.voxel_size[1]];

    // Retinal surface (independent of the pose).
    // Retinal surface (independent of the pose), and in parallel the RPE, whose search window
    // needs only the sampled ILM.
    let t_s = Instant::now();
    let retina: Vec<Vector3<f64>> = seg.retina.iter().map(|p| p.position).collect();
    let (ilm, (rpe, rpe_ms)) = rayon::join(
        || SurfaceGrid::reconstruct(&retina, extent, &options.surface),
        || {
            let t_r = Instant::now();
            if !options.rpe {
                return (None, 0.0);
            }
            let coarse = SurfaceGrid::sampled(&retina, extent, &options.surface);
            let pts = rpe_points(volume, &coarse, &options.surface, quality.background + 60.0);
            let rpe_opts = SurfaceOptions { cell: options.surface.rpe_cell, ..options.surface.clone() };
            (Some(SurfaceGrid::reconstruct(&pts, extent, &rpe_opts)), ms(t_r))
        },
    );
    timings.surface_ms = ms(t_s);
    timings.rpe_ms = rpe_ms;
    let k = options.surface.tangent_k;
    let visual_depth = ilm.depth_of(&visual_tip, k);

    // Axis: the thin part of a microcannula, the whole needle otherwise.
    let t_a = Instant::now();
    let is_cannula = model.kind == NeedleKind::Microcannula;
    let features = if is_cannula {
        body_features(&seg, model, distortion, true, options.seed).or_else(|| body_features(&seg, model, distortion, false, options.seed))
    } else {
        None
    };
    let axis = if is_cannula {
        thin_part_axis(&seg, model, distortion, options.seed).or_else(|| features.as_ref().and_then(|f| f.thin_axis)).map(|line| AxisEstimate {
            line,
            centres: Vec::new(),
            inliers: Vec::new(),
            rms: 0.0,
        })
    } else {
        needle_axis(&seg.boxes, model.diameter, distortion, seg.tip_at_low_y, options.axis_threshold, options.seed)
    };
    timings.axis_ms = ms(t_a);

    let t_p = Instant::now();
    let needle_pts: Vec<Vector3<f64>> = seg.needle.iter().map(|p| p.position).collect();
    let mut pose = axis.as_ref().and_then(|a| estimate_pose(&needle_pts, &a.line, &visual_tip, model, &options.pose));
    // The tip along the axis from the silhouette at the tip end (see `pose::fit_tip_end`), for a
    // needle above the retina that crosses the B-scans.
    let mut tip_end = None;
    let axial_rms = match (&pose, &axis) {
        (Some(p), Some(a)) => axial_constraint(&needle_pts, &a.line, &visual_tip, &p.pose, model, options.pose.max_residual, AXIAL_PROBE).sqrt(),
        _ => f64::INFINITY,
    };
    if let (Some(p), false) = (pose.as_mut(), seg.merged_with_retina || axial_rms >= MIN_AXIAL_RMS) {
        // The refined axis (SR-ICP's 6-DOF polish); its point: the axis point behind the tip.
        let r_tip = model.tip_diameter() / 2.0;
        let line = Line3 { point: p.pose.tip - crate::shape::tip_direction(&p.pose.axis, p.pose.roll) * r_tip, direction: p.pose.axis };
        let (observations, half_width) = tip_end_observations(volume, &seg, &line, model, &ilm, k, distortion);
        let sy = volume.voxel_size[1];
        // The tip lies at most about two B-scans ahead of its first visible section; the tip's
        // side of the bevel is undecided, hence a diameter more either way.
        // … but no farther ahead than the check on the visual tip below accepts
        // (`visual_tip_reach`). Beyond it lies, for a thin steep needle, the roll-flipped twin of
        // the tip: with the bevel toward the microscope and the tip 2r·|n_z/n_y| farther ahead
        // (≈ 310 µm for the 41G at 62°) the sections have the same lateral extents, so the
        // silhouette cannot tell them apart, and the fit found the twin and the check rejected
        // every volume of the 41G's stand-off on some seeds.
        let lead = tip_lead(sy, &line.direction, model.tip_diameter());
        let range = (lead.0, lead.1.min(visual_tip_reach(model, sy)));
        let min_width = 3.5 * volume.voxel_size[0];
        if let Some(fit) = fit_tip_end(&observations, &line, &visual_tip, model, p.pose.roll, range, min_width, half_width) {
            p.pose = fit.pose;
            p.shift = fit.shift;
            p.roll = fit.roll;
            tip_end = Some(fit);
        }
    }
    timings.pose_ms = ms(t_p);

    let margin = options.tissue_contact_margin;
    let pose_depth = pose.as_ref().and_then(|p| ilm.depth_of(&p.pose.tip, k));
    // The visual tip (top surface of the needle's first visible B-scan) lies at most the tip's
    // possible lead over it (`tip_lead`, its z part along the fitted axis) plus a tip radius
    // above the true tip, so a pose in the tissue under a visual tip farther above the ILM is a
    // failed fit, not a needle in the tissue. (Half a tip diameter alone is too little for a thin
    // steep needle near the ILM — the 41G at 62°, whose first visible section there is a B-scan
    // behind the tip's, ≈ 90 µm higher; then the needle is at the ILM and the tip is declined as
    // undetermined, for the encoder fusion.)
    let lead_z = pose.as_ref().map_or(0.0, |p| tip_lead(volume.voxel_size[1], &p.pose.axis, model.tip_diameter()).1 * p.pose.axis.z.abs());
    // A steep needle's first B-scan also cuts a cross-section up to 2r·√(1 − n_x²)/|n_y| tall
    // (Eq. 3.2's half-height, twice), whose top can be that much above a tip on the underside
    // (bevel away from the microscope), plus the rise over the B-scan spacing — a 32G thin part
    // at 62° has its visual tip ≈ 140 µm above a tip just in the tissue.
    let steep_rise = axis.as_ref().map_or(0.0, |a| {
        let n = a.line.direction;
        2.0 * crate::axis::cross_section_half_height(0.5 * model.tip_diameter(), &n) + volume.voxel_size[1] * (n.z / n.y.abs().max(0.05)).abs()
    });
    let visual_far_above = visual_depth.is_some_and(|d| d < -((lead_z + 0.5 * model.tip_diameter()).max(steep_rise) + margin));
    let pose_in_tissue = pose_depth.is_some_and(|d| d > -margin);
    if pose_in_tissue && visual_far_above && !seg.merged_with_retina {
        timings.total_ms = ms(start);
        let mut l = reject(Rejection::PoseInconsistentWithNeedle, timings, Some(quality));
        l.visual_tip = seg.visual_tip;
        l.pose = pose;
        l.tip_end = tip_end;
        (l.ilm, l.rpe) = (Some(Arc::new(ilm)), rpe.map(Arc::new));
        return l;
    }
    let in_tissue = seg.merged_with_retina || visual_depth.is_some_and(|d| d > -margin) || pose_in_tissue || (is_cannula && axis.is_none());

    let mut from_calibration = false;
    let tip_and_axis: Result<(Vector3<f64>, Vector3<f64>, f64, f64), Rejection> = if !in_tissue {
        match &pose {
            Some(p) if (p.pose.tip - visual_tip).norm() > visual_tip_reach(model, volume.voxel_size[1]) => Err(Rejection::PoseInconsistentWithVisualTip),
            Some(p) => Ok((p.pose.tip, p.pose.axis, p.pose.roll, (-(p.rms / 8e-6).powi(2)).exp())),
            None => Err(Rejection::PoseNotConverged),
        }
    } else {
        match (model.kind, calibration, body_features(&seg, model, distortion, false, options.seed)) {
            (NeedleKind::Microcannula, Some(cal), Some(f)) => {
                let tip = cal.tip_from_body(&f.body_axis.direction, &f.body_start);
                // Eq. 5.7 only from the calibrated body: the body seen now must have the
                // calibrated diameter, and the tip it predicts must lie on the thin part's
                // visible axis (its radius plus the RANSAC threshold off it at most) — else the
                // "body" is something else (e.g. out of the field) and the tip is declined.
                let same_body = (f.body_diameter - cal.body_diameter).abs() <= BODY_DIMENSION_TOLERANCE * cal.body_diameter;
                let on_thin_axis = axis.as_ref().is_none_or(|a| a.line.distance(&tip) <= 0.5 * model.tip_diameter() + options.axis_threshold);
                if same_body && on_thin_axis {
                    from_calibration = true;
                    let fit = (-(f.profile.mse.sqrt() / 20e-6).powi(2)).exp();
                    Ok((tip, rotation_between(&cal.body_axis, &f.body_axis.direction) * cal.thin_axis, cal.roll, 0.8 * fit))
                } else {
                    Err(Rejection::TipUndetermined)
                }
            }
            _ => Err(Rejection::TipUndetermined),
        }
    };
    let (tip, axis_dir, roll, fit_conf) = match tip_and_axis {
        Ok(v) => v,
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
    let Some(ilm_z) = ilm.z_at(tip.x, tip.y, k) else {
        timings.total_ms = ms(start);
        return reject(Rejection::NoRetinaUnderTip, timings, Some(quality));
    };
    let depth = Some(tip.z - ilm_z);
    let ilm_z = Some(ilm_z);

    let rpe_margin = rpe.as_ref().and_then(|g| g.z_at(tip.x, tip.y, k)).map(|z| z - tip.z);

    let box_conf = (seg.boxes.len() as f64 / 20.0).min(1.0);
    let surface_conf = if depth.is_some() { ilm.coverage().clamp(0.0, 1.0).sqrt() } else { 0.0 };
    let confidence = (fit_conf * box_conf * surface_conf * noise_confidence(&quality, &options.gates)).clamp(0.0, 1.0);
    timings.total_ms = ms(start);
    Localization {
        result: PerceptionResult {
            volume_seq: options.volume_seq,
            acquired_at,
            produced_at: acquired_at,
            tip: Some(tip),
            axis: Some(axis_dir),
            roll: Some(roll),
            depth,
            rpe_margin,
            ilm_z_at_tip: ilm_z,
            confidence,
            rejected: None,
            source: EstimatorKind::Image,
            retina_motion: None,
        },
        timings,
        quality: Some(quality),
        visual_tip: seg.visual_tip,
        axis,
        pose,
        tip_end,
        in_tissue,
        from_calibration,
        needle_points: seg.needle.len(),
        retina_points: seg.retina.len(),
        ilm: Some(Arc::new(ilm)),
        rpe: rpe.map(Arc::new),
    }
}

/// B-scans cut at the tip end of the needle: from 3 ahead of the visual tip's B-scan to 8 behind
/// it, the lateral extent of the needle's top surface seen in each (the topmost contour's
/// columns that lie on the fitted cylinder of `line`, on its microscope side and above the ILM),
/// in true frame O. Also the half-width that the needle's full cross-section shows (its
/// flanks are too oblique to be seen), measured farther back (150–400 µm behind the visual tip
/// along y), or the tip radius if nothing is seen there.
pub fn tip_end_observations(
    volume: &Volume,
    seg: &Segmentation,
    line: &Line3,
    model: &NeedleModel,
    ilm: &SurfaceGrid,
    k: usize,
    distortion: Option<&Distortion>,
) -> (Vec<SectionObservation>, f64) {
    let [nx, ny, nz] = volume.dims;
    let [sx, sy, sz] = volume.voxel_size;
    let r = model.tip_diameter() / 2.0;
    let Some(tb) = seg.tip_bscan else { return (Vec::new(), r) };
    let n = line.direction;
    if n.y.abs() < 0.05 {
        return (Vec::new(), r);
    }
    let correct = |p: Vector3<f64>| distortion.map_or(p, |d| crate::distortion::correct(d, &p));
    let tol = 10e-6 + 2.0 * sz;
    let ahead: isize = if seg.tip_at_low_y { -1 } else { 1 };
    let mut top = Vec::with_capacity(nx);
    let mut observe = |j: usize| -> Option<SectionObservation> {
        let y_raw = j as f64 * sy;
        let t = (line.point.y - y_raw) / n.y;
        let centre = line.point - n * t;
        let c_true = correct(centre);
        let ilm_z = ilm.z_at(c_true.x, c_true.y, k)?;
        let threshold = seg.stats.get(j)?.threshold;
        let x0 = ((centre.x - r - 4.0 * sx) / sx).floor().max(0.0) as usize;
        let x1 = (((centre.x + r + 4.0 * sx) / sx).ceil().max(0.0) as usize).min(nx - 1);
        topmost_columns(volume.bscan(j), nx, nz, threshold, x0, x1, &mut top);
        let on_needle = |x: usize| -> Option<Vector3<f64>> {
            let z = top[x]? as f64 * sz;
            let p = correct(Vector3::new(x as f64 * sx, y_raw, z));
            let foot = line.project(&p);
            (line.distance(&p) <= r + tol && p.z - foot.z <= tol && p.z < ilm_z - 20e-6).then_some(p)
        };
        // The run of needle columns nearest the section's centre.
        let mut best: Option<(usize, usize, f64)> = None;
        let mut x = x0;
        while x <= x1 {
            if on_needle(x).is_none() {
                x += 1;
                continue;
            }
            let start = x;
            while x < x1 && on_needle(x + 1).is_some() {
                x += 1;
            }
            let mid = 0.5 * (start + x) as f64 * sx;
            let d = (mid - centre.x).abs();
            if best.is_none_or(|b| d < b.2) {
                best = Some((start, x, d));
            }
            x += 1;
        }
        let extent = best.and_then(|(a, b, _)| {
            let (pa, pb) = (on_needle(a)?, on_needle(b)?);
            Some((pa.x - SECTION_EDGE_PAD * sx, pb.x + SECTION_EDGE_PAD * sx))
        });
        Some(SectionObservation { y: c_true.y, extent })
    };
    let at = |offset: isize| -> Option<usize> {
        let j = tb as isize + offset;
        (j >= 0 && (j as usize) < ny).then_some(j as usize)
    };
    let observations: Vec<SectionObservation> = (-8..=3).filter_map(|o| at(o * ahead)).filter_map(&mut observe).collect();
    let first_far = (150e-6 / sy).ceil() as isize;
    let last_far = ((400e-6 / sy).floor() as isize).max(first_far);
    let mut widths: Vec<f64> =
        (first_far..=last_far).filter_map(|o| at(-o * ahead)).filter_map(&mut observe).filter_map(|o| o.extent.map(|(a, b)| 0.5 * (b - a))).collect();
    widths.sort_by(f64::total_cmp);
    let half_width = widths.get(widths.len() / 2).copied().unwrap_or(r).min(r);
    (observations, half_width)
}

/// Largest relative deviation of a calibrated main-body diameter d2 or thin-part length l from
/// the needle model's nominal value (manufacturing spread and deformation are a few per cent;
/// thesis Table 5.1 measures both within 5 µm of the caliper).
pub const BODY_DIMENSION_TOLERANCE: f64 = 0.15;

/// Whether a main body of diameter `d2` whose start C2 lies `l` behind the tip is the needle's
/// (see [`BODY_DIMENSION_TOLERANCE`]).
fn check_body_dimensions(model: &NeedleModel, d2: f64, l: f64) -> Result<(), Rejection> {
    let tol = BODY_DIMENSION_TOLERANCE;
    if !((d2 - model.diameter).abs() <= tol * model.diameter) {
        return Err(Rejection::BodyDiameterMismatch { fitted: d2, model: model.diameter });
    }
    if let Some(thin) = model.thin_length {
        let nominal = thin + model.taper_length.unwrap_or(0.0);
        if !((l - nominal).abs() <= tol * nominal) {
            return Err(Rejection::BodyStartMismatch { measured: l, model: nominal });
        }
    }
    Ok(())
}

/// Calibrate a microcannula above the retina from several volumes of it (thesis: 5), averaging
/// the per-volume results (Ch. 5, Eq. 5.2–5.6).
pub fn calibrate_needle(volumes: &[Volume], model: &NeedleModel, options: &LocalizeOptions) -> Result<NeedleCalibration, Rejection> {
    if model.kind != NeedleKind::Microcannula {
        return Err(Rejection::NoCalibrationFeature { needle: model.name.clone() });
    }
    let mut parts = Vec::new();
    let mut last_err = Rejection::NeedleAbsent;
    for volume in volumes {
        let mut t = StageTimings::default();
        let seg = match front_end(volume, model, options, &mut t) {
            Ok((s, _)) => s,
            Err((r, _)) => {
                last_err = r;
                continue;
            }
        };
        let distortion = volume.meta.distortion.as_ref();
        let Some(f) = body_features(&seg, model, distortion, true, options.seed) else {
            last_err = Rejection::BodyAxisNotFound;
            continue;
        };
        let (Some(thin), Some(visual_tip)) = (f.thin_axis, seg.visual_tip) else {
            last_err = Rejection::ThinPartNotFound;
            continue;
        };
        let pts: Vec<Vector3<f64>> = seg.needle.iter().map(|p| p.position).collect();
        let Some(pose) = estimate_pose(&pts, &thin, &visual_tip, model, &options.pose) else {
            last_err = Rejection::CalibrationFitNotConverged;
            continue;
        };
        // Bevel plane from the tip segment's points (those ahead of the thin part's start).
        let tip_end = f.profile.tip_end.unwrap_or(f.profile.thin_end);
        let bevel_pts: Vec<Vector3<f64>> = seg
            .needle
            .iter()
            .filter(|p| {
                let t = if seg.tip_at_low_y { p.position.y } else { -p.position.y };
                t < tip_end
            })
            .map(|p| p.position)
            .collect();
        // The main body must really be in view: a width profile fitted to a needle whose body is
        // out of the field (or above the imaging range) still returns four segments, but its
        // "body" is the thin part or the joint. d2 and l = |T − C2| far from the needle's
        // nominal dimensions (Table 5.1: within 5 µm of them on real needles) mark that case.
        if let Err(reason) = check_body_dimensions(model, f.body_diameter, (pose.pose.tip - f.body_start).norm()) {
            last_err = reason;
            continue;
        }
        let bevel = bevel_from_points(&bevel_pts, &pose.pose.axis, options.seed);
        parts.push(NeedleCalibration {
            needle: model.name.clone(),
            body_axis: f.body_axis.direction,
            body_start: f.body_start,
            body_diameter: f.body_diameter,
            thin_axis: pose.pose.axis,
            thin_diameter: f.thin_diameter.unwrap_or(model.tip_diameter()),
            bevel_roll: bevel.map(|b| b.0),
            bevel_angle: bevel.map(|b| b.1),
            tip: pose.pose.tip,
            roll: pose.pose.roll,
            volumes: 1,
            tip_spread: 0.0,
        });
    }
    average(&parts).ok_or(last_err)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shape::NeedlePose;
    use crate::synthetic::{Background, Scene};

    fn model() -> NeedleModel {
        NeedleModel::builtin("30g").unwrap()
    }

    #[test]
    fn end_to_end_tip_and_depth_above_retina() {
        let mut errs = Vec::new();
        for seed in [1u64, 2, 3] {
            let scene = Scene::needle_above_retina([512, 96, 512], seed);
            let (volume, truth) = scene.render();
            let truth = truth.unwrap();
            let l = localize(&volume, &model(), None, &LocalizeOptions::default());
            let r = &l.result;
            assert!(r.rejected.is_none(), "{:?}", r.rejected);
            let tip_err = (r.tip.unwrap() - truth.tip).norm();
            let depth_err = (r.depth.unwrap() - truth.depth).abs();
            let rpe_err = (r.rpe_margin.unwrap() - truth.rpe_margin).abs();
            let angle = r.axis.unwrap().dot(&truth.axis).clamp(-1.0, 1.0).acos().to_degrees();
            println!(
                "seed {seed}: tip {:.1} µm, depth {:.1} µm, rpe {:.1} µm, axis {:.3}°, conf {:.2}, {:?}",
                tip_err * 1e6,
                depth_err * 1e6,
                rpe_err * 1e6,
                angle,
                r.confidence,
                l.timings
            );
            assert!(tip_err < 10e-6 && depth_err < 10e-6 && rpe_err < 10e-6 && angle < 0.5);
            assert!(r.confidence > 0.3);
            errs.push(tip_err);
        }
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        assert!(mean < 5e-6, "mean tip error {} µm", mean * 1e6);
    }

    #[test]
    fn deterministic() {
        let scene = Scene::needle_above_retina([512, 48, 512], 4);
        let (volume, _) = scene.render();
        let a = localize(&volume, &model(), None, &LocalizeOptions::default()).result;
        let b = localize(&volume, &model(), None, &LocalizeOptions::default()).result;
        assert_eq!(a, b);
    }

    #[test]
    fn rejections() {
        let base = Scene::needle_above_retina([512, 32, 512], 9);
        let opts = LocalizeOptions::default();
        let blank = Scene { background: Background::Empty, needle: None, ..base.clone() }.render().0;
        assert_eq!(localize(&blank, &model(), None, &opts).result.rejected, Some(Rejection::Blank));
        let mut saturated = base.render().0;
        saturated.data.iter_mut().for_each(|v| *v = 255);
        assert_eq!(localize(&saturated, &model(), None, &opts).result.rejected, Some(Rejection::Saturated));
        let noisy = Scene { noise_sigma: 40.0, ..base.clone() }.render().0;
        assert_eq!(localize(&noisy, &model(), None, &opts).result.rejected, Some(Rejection::TooNoisy));
        let absent = Scene { needle: None, ..base.clone() }.render().0;
        let l = localize(&absent, &model(), None, &opts);
        assert_eq!(l.result.rejected, Some(Rejection::NeedleAbsent));
        assert_eq!(l.result.confidence, 0.0);
        assert!(l.result.tip.is_none() && l.result.depth.is_none());
        let mut truncated = base.render().0;
        truncated.data.truncate(100);
        assert!(matches!(localize(&truncated, &model(), None, &opts).result.rejected, Some(Rejection::MalformedVolume { .. })));
    }

    #[test]
    fn straight_needle_in_tissue_is_undetermined() {
        let mut scene = Scene::needle_above_retina([512, 96, 512], 12);
        let (m, pose) = scene.needle.clone().unwrap();
        let ilm = scene.ilm_z(pose.tip.x, pose.tip.y).unwrap();
        scene.needle = Some((m, NeedlePose { tip: Vector3::new(pose.tip.x, pose.tip.y, ilm + 100e-6), ..pose }));
        let (volume, _) = scene.render();
        let l = localize(&volume, &model(), None, &LocalizeOptions::default());
        assert_eq!(l.result.rejected, Some(Rejection::TipUndetermined), "{:?}", l.result);
        assert!(l.result.tip.is_none() && l.result.depth.is_none() && l.result.confidence == 0.0);
    }
}

#[cfg(test)]
mod cannula_tests {
    use super::*;
    use crate::shape::NeedlePose;
    use crate::synthetic::{Background, Scene};

    /// A microcannula with a shortened thin part (1.5 mm) so that the tip, the joint and the main
    /// body fit in a 4 × 4 × 2 mm field both above and under the retina.
    fn cannula() -> NeedleModel {
        NeedleModel { thin_length: Some(1.5e-3), taper_length: Some(0.4e-3), ..NeedleModel::builtin("microcannula").unwrap() }
    }

    fn scene(tip: Vector3<f64>, axis: Vector3<f64>, seed: u64) -> Scene {
        Scene {
            dims: [512, 128, 512],
            scan_range: [4e-3, 4e-3, 2e-3],
            background: Background::Retina { ilm_depth: 1.5e-3, thickness: 250e-6, bump_amplitude: 10e-6, eye_radius: 11e-3 },
            needle: Some((cannula(), NeedlePose { tip, axis, roll: 0.05 })),
            ..Scene::needle_above_retina([512, 128, 512], seed)
        }
    }

    #[test]
    fn microcannula_calibration_then_tip_under_the_retina() {
        let axis = Vector3::new(0.03, -0.978, 0.208).normalize();
        let probe = scene(Vector3::zeros(), axis, 30);
        let (x0, y0) = (2.0e-3, 1.5e-3);
        let above = Vector3::new(x0, y0, probe.ilm_z(x0, y0).unwrap() - 100e-6);
        let volumes: Vec<Volume> = (0..3).map(|s| scene(above, axis, 30 + s).render().0).collect();
        let model = cannula();
        let opts = LocalizeOptions::default();
        let cal = calibrate_needle(&volumes, &model, &opts).unwrap();
        let tip_err = (cal.tip - above).norm();
        println!(
            "calibration: tip error {:.1} µm, body Ø {:.1} µm, thin Ø {:.1} µm, bevel {:?}°, spread {:.1} µm",
            tip_err * 1e6,
            cal.body_diameter * 1e6,
            cal.thin_diameter * 1e6,
            cal.bevel_angle.map(f64::to_degrees),
            cal.tip_spread * 1e6
        );
        println!("calibration n2 error {:.3}°, n1 error {:.3}°", cal.body_axis.angle(&axis).to_degrees(), cal.thin_axis.angle(&axis).to_degrees());
        assert!(tip_err < 10e-6, "calibrated tip error {} µm", tip_err * 1e6);
        assert!((cal.body_diameter - 0.908e-3).abs() < 40e-6 && (cal.thin_diameter - 0.235e-3).abs() < 30e-6);
        // Above the retina localize finds the same tip without the calibration.
        let l = localize(&volumes[0], &model, None, &opts);
        assert!(l.result.rejected.is_none(), "{:?}", l.result.rejected);
        assert!((l.result.tip.unwrap() - above).norm() < 10e-6);

        // Advance along the axis until the tip is 150 µm under the ILM.
        let probe_in = scene(Vector3::zeros(), axis, 77);
        let mut advance = 0.0;
        for _ in 0..20 {
            let t = above + axis * advance;
            let depth = t.z - probe_in.ilm_z(t.x, t.y).unwrap();
            advance += (150e-6 - depth) / axis.z;
        }
        let inside = above + axis * advance;
        let (volume, truth) = scene(inside, axis, 77).render();
        let truth = truth.unwrap();
        assert!((truth.depth - 150e-6).abs() < 1e-7);
        // Without a calibration: declined.
        let l = localize(&volume, &model, None, &opts);
        assert_eq!(l.result.rejected, Some(Rejection::TipUndetermined));
        // With it: Eq. 5.7.
        let l = localize(&volume, &model, Some(&cal), &opts);
        let r = &l.result;
        assert!(r.rejected.is_none(), "{:?}", r.rejected);
        assert!(l.from_calibration && l.in_tissue);
        let tip_err = (r.tip.unwrap() - truth.tip).norm();
        println!("reported axis error {:.3}°", r.axis.unwrap().angle(&axis).to_degrees());
        let depth_err = (r.depth.unwrap() - truth.depth).abs();
        let rpe_err = (r.rpe_margin.unwrap() - truth.rpe_margin).abs();
        println!(
            "under the retina: tip error {:.1} µm, depth error {:.1} µm (depth {:.1} µm), RPE margin error {:.1} µm, confidence {:.2}",
            tip_err * 1e6,
            depth_err * 1e6,
            truth.depth * 1e6,
            rpe_err * 1e6,
            r.confidence
        );
        // Measured here: tip ≈ 3 µm, depth ≈ 3 µm. The lever arm of Eq. 5.7 (T − C2 ≈ 1.9 mm)
        // makes the main body's direction the critical quantity; fitting it on the same stretch
        // of body in both volumes makes its bias cancel.
        assert!(depth_err < 10e-6, "depth error {} µm", depth_err * 1e6);
        assert!(tip_err < 10e-6, "tip error {} µm", tip_err * 1e6);
        assert!(r.axis.unwrap().angle(&axis) < 0.5f64.to_radians());
    }
}

#[cfg(test)]
mod distortion_tests {
    use super::*;
    use crate::synthetic::Scene;
    use crate::volume::Distortion;

    /// A volume rendered through the galvanometer distortion (Eq. 4.1) and carrying it in its
    /// metadata is localized in true coordinates; ignoring the distortion costs tens of µm.
    #[test]
    fn distorted_volume_is_corrected() {
        let scene = Scene { distortion: Some(Distortion::THESIS), ..Scene::needle_above_retina([512, 96, 512], 17) };
        let (volume, truth) = scene.render();
        let truth = truth.unwrap();
        let model = NeedleModel::builtin("30g").unwrap();
        let l = localize(&volume, &model, None, &LocalizeOptions::default());
        let r = &l.result;
        assert!(r.rejected.is_none(), "{:?}", r.rejected);
        let tip_err = (r.tip.unwrap() - truth.tip).norm();
        let depth_err = (r.depth.unwrap() - truth.depth).abs();
        let mut raw = volume.clone();
        raw.meta.distortion = None;
        let uncorrected = localize(&raw, &model, None, &LocalizeOptions::default()).result;
        let raw_err = uncorrected.tip.map(|t| (t - truth.tip).norm()).unwrap_or(f64::INFINITY);
        println!("distorted: tip error {:.1} µm (uncorrected {:.1} µm), depth error {:.1} µm", tip_err * 1e6, raw_err * 1e6, depth_err * 1e6);
        assert!(tip_err < 10e-6 && depth_err < 10e-6);
        assert!(raw_err > tip_err);
    }
}

#[cfg(test)]
mod noise_tests {
    use super::*;

    #[test]
    fn stage_median_is_taken_per_stage() {
        let run = |q: f64, t: f64| StageTimings { quality_ms: q, total_ms: t, ..StageTimings::default() };
        let m = StageTimings::median_of(&[run(3.0, 10.0), run(1.0, 30.0), run(2.0, 20.0)]);
        assert_eq!((m.quality_ms, m.total_ms), (2.0, 20.0));
        assert_eq!(StageTimings::median_of(&[]), StageTimings::default());
    }
    use crate::synthetic::Scene;

    /// Accuracy holds under stronger additive noise (below the TooNoisy gate).
    #[test]
    fn accuracy_under_noise() {
        let model = NeedleModel::builtin("30g").unwrap();
        for sigma in [12.0, 16.0] {
            let scene = Scene { noise_sigma: sigma, ..Scene::needle_above_retina([512, 96, 512], 23) };
            let (volume, truth) = scene.render();
            let truth = truth.unwrap();
            let r = localize(&volume, &model, None, &LocalizeOptions::default()).result;
            assert!(r.rejected.is_none(), "σ {sigma}: {:?}", r.rejected);
            let tip_err = (r.tip.unwrap() - truth.tip).norm();
            let depth_err = (r.depth.unwrap() - truth.depth).abs();
            println!("noise σ {sigma}: tip error {:.1} µm, depth error {:.1} µm", tip_err * 1e6, depth_err * 1e6);
            assert!(tip_err < 10e-6 && depth_err < 10e-6);
        }
    }
}
