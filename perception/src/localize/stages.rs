//! The stages of [`localize`](super::localize) after the front end, in the order it runs them:
//! the retinal surfaces, the axis, the pose with its tip-end fit, the tissue-contact check, the
//! tip's placement and the estimate at the placed tip.

use super::front_end::ms;
use super::tip_end::tip_end_observations;
use super::{LocalizeOptions, StageTimings, BODY_DIMENSION_TOLERANCE};
use crate::axis::{needle_axis, AxisEstimate};
use crate::calibration::{body_features, thin_part_axis, NeedleCalibration};
use crate::estimate::{EstimatorKind, PerceptionResult, Rejection};
use crate::geometry::rotation_between;
use crate::geometry::Line3;
use crate::needle::{NeedleKind, NeedleModel};
use crate::pose::{axial_constraint, estimate_pose, fit_tip_end, PoseEstimate, TipEndFit};
use crate::quality::{noise_confidence, QualityReport};
use crate::segmentation::Segmentation;
use crate::surface::{rpe_points, SurfaceGrid, SurfaceOptions};
use crate::volume::{Distortion, Volume};
use nalgebra::Vector3;
use std::time::Instant;

/// Slide (m) of the SR-ICP pose along its axis used to test whether its points fix the tip there
/// ([`axial_constraint`]), and the RMS residual increase (m) below which they do not: a visible
/// bevel face (β = 15°) slid by 40 µm moves ≈ 10 µm off its points.
const AXIAL_PROBE: f64 = 40e-6;
const MIN_AXIAL_RMS: f64 = 3e-6;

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

/// Where the tip was placed and how.
pub(super) struct PlacedTip {
    pub tip: Vector3<f64>,
    pub axis: Vector3<f64>,
    pub roll: f64,
    /// Confidence of the fit that placed the tip (0 … 1).
    pub fit_confidence: f64,
    /// Whether the tip came from the calibration (Eq. 5.7).
    pub from_calibration: bool,
}

/// The stages after the front end on one volume, with what they all read: the inputs and the
/// segmentation.
pub(super) struct Stages<'a> {
    volume: &'a Volume,
    model: &'a NeedleModel,
    options: &'a LocalizeOptions,
    seg: &'a Segmentation,
    distortion: Option<&'a Distortion>,
    /// The segmentation's visual tip (the origin when it has none).
    pub visual_tip: Vector3<f64>,
    /// Neighbours of a tangent plane on the surfaces (`SurfaceOptions::tangent_k`).
    pub k: usize,
    /// The needle cluster's points (frame O), for the pose and the model check.
    needle_points: Vec<Vector3<f64>>,
}

impl<'a> Stages<'a> {
    /// The stages on `volume`, segmented as `seg`.
    pub fn new(volume: &'a Volume, model: &'a NeedleModel, options: &'a LocalizeOptions, seg: &'a Segmentation) -> Self {
        let distortion = volume.meta.distortion.as_ref();
        let visual_tip = seg.visual_tip.unwrap_or_default();
        let needle_points = seg.needle.iter().map(|p| p.position).collect();
        Self { volume, model, options, seg, distortion, visual_tip, k: options.surface.tangent_k, needle_points }
    }

    /// The ILM from the retina's points and, in parallel, the RPE, whose search window needs only
    /// the sampled ILM; neither depends on the pose.
    pub fn surfaces(&self, quality: &QualityReport, timings: &mut StageTimings) -> (SurfaceGrid, Option<SurfaceGrid>) {
        let (volume, options) = (self.volume, self.options);
        let extent = [volume.dims[0] as f64 * volume.voxel_size[0], volume.dims[1] as f64 * volume.voxel_size[1]];
        let t_s = Instant::now();
        let retina: Vec<Vector3<f64>> = self.seg.retina.iter().map(|p| p.position).collect();
        let (ilm, (rpe, rpe_ms)) = rayon::join(
            || SurfaceGrid::reconstruct(&retina, extent, &options.surface),
            || {
                let t_r = Instant::now();
                if !options.rpe {
                    return (None, 0.0);
                }
                let coarse = SurfaceGrid::sampled(&retina, extent, &options.surface);
                let pts = rpe_points(volume, &coarse, &options.surface, quality.threshold);
                let rpe_opts = SurfaceOptions { cell: options.surface.rpe_cell, ..options.surface.clone() };
                (Some(SurfaceGrid::reconstruct(&pts, extent, &rpe_opts)), ms(t_r))
            },
        );
        timings.surface_ms = ms(t_s);
        timings.rpe_ms = rpe_ms;
        (ilm, rpe)
    }

    /// The axis: the thin part of a microcannula, the whole needle otherwise.
    pub fn axis(&self, timings: &mut StageTimings) -> Option<AxisEstimate> {
        let (seg, model, distortion, options) = (self.seg, self.model, self.distortion, self.options);
        let t_a = Instant::now();
        let is_cannula = model.kind == NeedleKind::Microcannula;
        let features = if is_cannula {
            body_features(seg, model, distortion, true, options.seed).or_else(|| body_features(seg, model, distortion, false, options.seed))
        } else {
            None
        };
        let axis = if is_cannula {
            thin_part_axis(seg, model, distortion, options.seed).or_else(|| features.as_ref().and_then(|f| f.thin_axis)).map(|line| AxisEstimate {
                line,
                centres: Vec::new(),
                inliers: Vec::new(),
                rms: 0.0,
            })
        } else {
            needle_axis(&seg.boxes, model.diameter, distortion, seg.tip_at_low_y, options.axis_threshold, options.seed)
        };
        timings.axis_ms = ms(t_a);
        axis
    }

    /// The SR-ICP pose on `axis` and, for a needle above the retina whose points do not fix the
    /// tip along the axis, the tip-end fit that places it there (see `pose::fit_tip_end`).
    pub fn pose(&self, axis: Option<&AxisEstimate>, ilm: &SurfaceGrid, timings: &mut StageTimings) -> (Option<PoseEstimate>, Option<TipEndFit>) {
        let (seg, model, options) = (self.seg, self.model, self.options);
        let visual_tip = self.visual_tip;
        let t_p = Instant::now();
        let needle_pts = &self.needle_points;
        let mut pose = axis.and_then(|a| estimate_pose(needle_pts, &a.line, &visual_tip, model, &options.pose));
        let mut tip_end = None;
        let axial_rms = match (&pose, axis) {
            (Some(p), Some(a)) => axial_constraint(needle_pts, &a.line, &visual_tip, &p.pose, model, options.pose.max_residual, AXIAL_PROBE).sqrt(),
            _ => f64::INFINITY,
        };
        if let (Some(p), false) = (pose.as_mut(), seg.merged_with_retina || axial_rms >= MIN_AXIAL_RMS) {
            tip_end = self.tip_end(p, ilm);
        }
        timings.pose_ms = ms(t_p);
        (pose, tip_end)
    }

    /// The tip along the axis from the silhouette at the tip end, for a needle above the retina
    /// that crosses the B-scans: moves `p` to the fit and returns it, or leaves `p` as it is.
    fn tip_end(&self, p: &mut PoseEstimate, ilm: &SurfaceGrid) -> Option<TipEndFit> {
        let (volume, seg, model) = (self.volume, self.seg, self.model);
        // The refined axis (SR-ICP's 6-DOF polish); its point: the axis point behind the tip.
        let r_tip = model.tip_diameter() / 2.0;
        let line = Line3 { point: p.pose.tip - crate::shape::tip_direction(&p.pose.axis, p.pose.roll) * r_tip, direction: p.pose.axis };
        let (observations, half_widths) = tip_end_observations(volume, seg, &line, model, ilm, self.k, self.distortion);
        let sy = volume.voxel_size[1];
        // The tip lies at most about two B-scans ahead of its first visible section (`tip_lead`;
        // the tip's side of the bevel is undecided, hence a diameter more either way), but no
        // farther ahead than the check on the visual tip accepts (`visual_tip_reach`). Beyond it
        // lies, for a thin steep needle, the roll-flipped twin of the tip: with the bevel toward
        // the microscope and the tip 2r·|n_z/n_y| farther ahead (≈ 310 µm for the 41G at 62°) the
        // sections have the same lateral extents, so the silhouette cannot tell them apart and
        // the fit would find the twin, which the check then rejects.
        let lead = tip_lead(sy, &line.direction, model.tip_diameter());
        let range = (lead.0, lead.1.min(visual_tip_reach(model, sy)));
        let min_width = 3.5 * volume.voxel_size[0];
        // Where the full section's visible half-width is not measured, each candidate is fitted
        // and the one that matches the sections best wins.
        let fit = half_widths
            .iter()
            .filter_map(|&half_width| fit_tip_end(&observations, &line, &self.visual_tip, model, p.pose.roll, range, min_width, half_width))
            .min_by(|a, b| a.rms.total_cmp(&b.rms))?;
        p.pose = fit.pose;
        p.shift = fit.shift;
        p.roll = fit.roll;
        Some(fit)
    }

    /// Whether the tip-end fit that placed the tip along the axis matches the sections it was
    /// fitted to (`LocalizeOptions::max_tip_end_misfit_columns`); no fit passes.
    pub fn tip_end_fits(&self, tip_end: Option<&TipEndFit>) -> Result<(), Rejection> {
        let limit = self.options.max_tip_end_misfit_columns * self.volume.voxel_size[0];
        match tip_end {
            Some(fit) if fit.rms > limit => Err(Rejection::TipEndMisfit { rms: fit.rms, limit }),
            _ => Ok(()),
        }
    }

    /// Whether the posed CAD model is the needle in view ([`crate::model_fit`]): the radius the
    /// needle points show must not exceed the model's tip-part radius. A flexible needle is not
    /// a rigid cylinder and is not checked; a volume whose points do not resolve it passes.
    pub fn model_fit(&self, pose: Option<&PoseEstimate>) -> Result<(), Rejection> {
        let Some(p) = pose.filter(|_| self.model.kind != NeedleKind::Flexible) else {
            return Ok(());
        };
        let posed = crate::shape::PosedNeedle::new(self.model, p.pose);
        match crate::model_fit::check_radius(&self.needle_points, &posed, self.volume.voxel_size[2]) {
            Some(c) if !c.fits() => Err(Rejection::NeedleModelMismatch { seen: c.seen, model: c.model, tolerance: c.tolerance }),
            _ => Ok(()),
        }
    }

    /// Whether the tip is in the tissue; `PoseInconsistentWithNeedle` when the pose's tip is in
    /// the tissue under a visual tip too far above the ILM for that.
    pub fn tissue_contact(
        &self,
        visual_depth: Option<f64>,
        pose: Option<&PoseEstimate>,
        axis: Option<&AxisEstimate>,
        ilm: &SurfaceGrid,
    ) -> Result<bool, Rejection> {
        let (volume, seg, model) = (self.volume, self.seg, self.model);
        let margin = self.options.tissue_contact_margin;
        let pose_depth = pose.and_then(|p| ilm.depth_of(&p.pose.tip, self.k));
        // The visual tip (top surface of the needle's first visible B-scan) lies at most the tip's
        // possible lead over it (`tip_lead`, its z part along the fitted axis) plus a tip radius
        // above the true tip, so a pose in the tissue under a visual tip farther above the ILM is a
        // failed fit, not a needle in the tissue. (Half a tip diameter alone is too little for a
        // thin steep needle near the ILM — the 41G at 62°, whose first visible section there is a
        // B-scan behind the tip's, ≈ 90 µm higher; then the needle is at the ILM and the tip is
        // declined as undetermined, for the encoder fusion.)
        let lead_z = pose.map_or(0.0, |p| tip_lead(volume.voxel_size[1], &p.pose.axis, model.tip_diameter()).1 * p.pose.axis.z.abs());
        // A steep needle's first B-scan also cuts a cross-section up to 2r·√(1 − n_x²)/|n_y| tall
        // (Eq. 3.2's half-height, twice), whose top can be that much above a tip on the underside
        // (bevel away from the microscope), plus the rise over the B-scan spacing — a 32G thin part
        // at 62° has its visual tip ≈ 140 µm above a tip just in the tissue.
        let steep_rise = axis.map_or(0.0, |a| {
            let n = a.line.direction;
            2.0 * crate::axis::cross_section_half_height(0.5 * model.tip_diameter(), &n) + volume.voxel_size[1] * (n.z / n.y.abs().max(0.05)).abs()
        });
        let visual_far_above = visual_depth.is_some_and(|d| d < -((lead_z + 0.5 * model.tip_diameter()).max(steep_rise) + margin));
        let pose_in_tissue = pose_depth.is_some_and(|d| d > -margin);
        if pose_in_tissue && visual_far_above && !seg.merged_with_retina {
            return Err(Rejection::PoseInconsistentWithNeedle);
        }
        let is_cannula = model.kind == NeedleKind::Microcannula;
        Ok(seg.merged_with_retina || visual_depth.is_some_and(|d| d > -margin) || pose_in_tissue || (is_cannula && axis.is_none()))
    }

    /// The tip, axis and roll: from the pose above the retina (when its tip is near the visual
    /// tip); in the tissue only for a microcannula with a calibration, by Eq. 5.7 — a tip in the
    /// tissue is otherwise `TipUndetermined`, never guessed.
    pub fn place_tip(
        &self,
        calibration: Option<&NeedleCalibration>,
        pose: Option<&PoseEstimate>,
        axis: Option<&AxisEstimate>,
        in_tissue: bool,
    ) -> Result<PlacedTip, Rejection> {
        let (seg, model, options) = (self.seg, self.model, self.options);
        if !in_tissue {
            return match pose {
                Some(p) if (p.pose.tip - self.visual_tip).norm() > visual_tip_reach(model, self.volume.voxel_size[1]) => {
                    Err(Rejection::PoseInconsistentWithVisualTip)
                }
                Some(p) => Ok(PlacedTip {
                    tip: p.pose.tip,
                    axis: p.pose.axis,
                    roll: p.pose.roll,
                    fit_confidence: (-(p.rms / 8e-6).powi(2)).exp(),
                    from_calibration: false,
                }),
                None => Err(Rejection::PoseNotConverged),
            };
        }
        match (model.kind, calibration, body_features(seg, model, self.distortion, false, options.seed)) {
            (NeedleKind::Microcannula, Some(cal), Some(f)) => {
                let tip = cal.tip_from_body(&f.body_axis.direction, &f.body_start);
                // Eq. 5.7 only from the calibrated body: the body seen now must have the
                // calibrated diameter, and the tip it predicts must lie on the thin part's
                // visible axis (its radius plus the RANSAC threshold off it at most) — else the
                // "body" is something else (e.g. out of the field) and the tip is declined.
                let same_body = (f.body_diameter - cal.body_diameter).abs() <= BODY_DIMENSION_TOLERANCE * cal.body_diameter;
                let on_thin_axis = axis.is_none_or(|a| a.line.distance(&tip) <= 0.5 * model.tip_diameter() + options.axis_threshold);
                if same_body && on_thin_axis {
                    let fit = (-(f.profile.mse.sqrt() / 20e-6).powi(2)).exp();
                    Ok(PlacedTip {
                        tip,
                        axis: rotation_between(&cal.body_axis, &f.body_axis.direction) * cal.thin_axis,
                        roll: cal.roll,
                        fit_confidence: 0.8 * fit,
                        from_calibration: true,
                    })
                } else {
                    Err(Rejection::TipUndetermined)
                }
            }
            _ => Err(Rejection::TipUndetermined),
        }
    }

    /// The estimate at a placed tip: its signed depth under the ILM, its margin above the RPE and
    /// the confidence; None when no ILM lies under the tip.
    pub fn result(
        &self,
        placed: &PlacedTip,
        ilm: &SurfaceGrid,
        rpe: Option<&SurfaceGrid>,
        quality: &QualityReport,
        acquired_at: f64,
    ) -> Option<PerceptionResult> {
        let (tip, k) = (placed.tip, self.k);
        let ilm_z = ilm.z_at(tip.x, tip.y, k)?;
        let depth = Some(tip.z - ilm_z);
        let ilm_z = Some(ilm_z);

        let rpe_margin = rpe.and_then(|g| g.z_at(tip.x, tip.y, k)).map(|z| z - tip.z);

        // Sections seen directly: a mirror ghost mirrored back fixes the axis, not the tip.
        let direct_boxes = self.seg.boxes.iter().filter(|b| !b.is_mirrored()).count();
        let box_conf = (direct_boxes as f64 / 20.0).min(1.0);
        let surface_conf = if depth.is_some() { ilm.coverage().clamp(0.0, 1.0).sqrt() } else { 0.0 };
        let confidence = (placed.fit_confidence * box_conf * surface_conf * noise_confidence(quality, &self.options.gates)).clamp(0.0, 1.0);
        Some(PerceptionResult {
            volume_seq: self.options.volume_seq,
            acquired_at,
            produced_at: acquired_at,
            tip: Some(tip),
            axis: Some(placed.axis),
            roll: Some(placed.roll),
            depth,
            rpe_margin,
            ilm_z_at_tip: ilm_z,
            confidence,
            rejected: None,
            source: EstimatorKind::Image,
            retina_motion: None,
        })
    }
}
