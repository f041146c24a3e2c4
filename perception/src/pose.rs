//! 6-DOF needle pose by the shift-rotate ICP (SR-ICP) of thesis §3.3.2, Eq. 3.3–3.13, and plain
//! 6-DOF ICP as the baseline.
//!
//! With the axis L fixed by the box centres, the pose has two unknowns: the shift δ along L and
//! the roll φ about it (Eq. 3.8). Parametrisation used here (see `shape` for the roll
//! convention): the axis point at the tip's axial position is p_v + δ·n, with p_v the projection
//! of the visual tip on L (Eq. 3.5) and n the unit axis base → tip; the tip is that point plus
//! r_tip·e_t(φ) (Eq. 3.12, 3.13).
//!
//! Correspondences (Eq. 3.6) are taken against the CAD model's surface itself rather than a
//! sampled CAD cloud: the residual of an OCT point is its distance to the posed needle surface
//! (mantle ∩ bevel plane), i.e. the limit of an infinitely dense CAD cloud. That removes the
//! sampling error and the kd-tree rebuild per iteration; Eq. 3.7 is then minimised by
//! Levenberg–Marquardt or by a coarse-to-fine grid search over the box δ0 ± Δδ, φ0 ± Δφ.

use crate::geometry::{levenberg_marquardt, Line3};
use crate::needle::NeedleModel;
use crate::shape::{roll_reference, NeedlePose, PosedNeedle};
use nalgebra::{Rotation3, Vector3};

mod silhouette;
pub use silhouette::{fit_tip_end, section_extent, silhouette_cost, visible_section_extent, SectionObservation, TipEndFit, Visibility};

/// How Eq. 3.7 is solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseMethod {
    /// 2-DOF SR-ICP by Levenberg–Marquardt.
    SrIcpLm,
    /// 2-DOF SR-ICP by coarse-to-fine grid search.
    SrIcpGrid,
    /// Plain 6-DOF ICP (baseline), started from the Eq. 3.11 initial guess, independent of the
    /// 2-DOF SR-ICP solution.
    Icp6Dof,
}

/// Tuning of the pose stage (metres, radians).
#[derive(Debug, Clone, PartialEq)]
pub struct PoseOptions {
    pub method: PoseMethod,
    /// Grid search half-ranges Δδ, Δφ.
    pub shift_range: f64,
    pub roll_range: f64,
    /// Residuals are clamped here (robust to stray points).
    pub max_residual: f64,
    /// After the 2-DOF solve, release the axis too (6-DOF LM from the SR-ICP solution).
    pub refine_axis: bool,
}

impl Default for PoseOptions {
    fn default() -> Self {
        Self { method: PoseMethod::SrIcpLm, shift_range: 80e-6, roll_range: 0.6, max_residual: 25e-6, refine_axis: true }
    }
}

/// The estimated pose and its fit quality.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseEstimate {
    pub pose: NeedlePose,
    /// δ, φ of the 2-DOF solution.
    pub shift: f64,
    pub roll: f64,
    /// Initial guess of Eq. 3.11.
    pub initial_shift: f64,
    pub initial_roll: f64,
    /// RMS point-to-surface distance of the cropped points (m), and how many there were.
    pub rms: f64,
    pub points_used: usize,
}

/// Crop by the plane Γ (Eq. 3.3): keep the points between `length` behind the visual tip's
/// projection and a small margin in front of it. `length` = min(l_c, l_o) (Eq. 3.4) with l_c the
/// model's bevel length plus one diameter, l_o the visible length. For a microcannula l_c is its
/// whole thin part short of one diameter before the joint: the thin part is a straight cylinder
/// (thesis Ch. 5), and its 32G top arc over only the bevel plus a diameter (1.1 mm) leaves the
/// axis 0.1–0.5° off at half resolution — several µm at the tip.
pub fn crop_by_plane(points: &[Vector3<f64>], axis: &Line3, visual_tip: &Vector3<f64>, model: &NeedleModel) -> (Vec<Vector3<f64>>, f64) {
    let d = model.tip_diameter();
    let l_bevel = d / model.bevel_deg.to_radians().tan() + d;
    let l_c = match (model.kind, model.thin_length) {
        (crate::needle::NeedleKind::Microcannula, Some(thin)) => (thin - d).max(l_bevel),
        _ => l_bevel,
    };
    let p_v = axis.project(visual_tip);
    let s_of = |p: &Vector3<f64>| (p_v - p).dot(&axis.direction); // distance behind p_v
    let l_o = points.iter().map(s_of).fold(0.0, f64::max);
    let l = l_c.min(l_o);
    let kept = points
        .iter()
        .filter(|p| {
            let s = s_of(p);
            s >= -60e-6 && s <= l
        })
        .copied()
        .collect();
    (kept, l)
}

pub(crate) fn pose_from(axis: &Line3, p_v: &Vector3<f64>, model: &NeedleModel, shift: f64, roll: f64) -> PosedNeedle {
    let n = axis.direction;
    let origin = p_v + n * shift;
    let e_t = crate::shape::tip_direction(&n, roll);
    PosedNeedle::new(model, NeedlePose { tip: origin + e_t * (model.tip_diameter() / 2.0), axis: n, roll })
}

fn cost_of(points: &[Vector3<f64>], needle: &PosedNeedle, clamp: f64) -> f64 {
    points.iter().map(|p| needle.signed_distance(p).clamp(-clamp, clamp).powi(2)).sum()
}

/// Eq. 3.11: (δ0, φ0) bringing the projected CAD tip onto the projected visual tip, by LM.
pub fn initial_guess(axis: &Line3, visual_tip: &Vector3<f64>, model: &NeedleModel) -> (f64, f64) {
    let p_v = axis.project(visual_tip);
    let (p, _) = levenberg_marquardt(vec![0.0, 0.0], &[1e-7, 1e-5], 50, |q, r| {
        let t = pose_from(axis, &p_v, model, q[0], q[1]).pose.tip;
        r.clear();
        r.push((t.x - visual_tip.x) * 1e3);
        r.push((t.y - visual_tip.y) * 1e3);
        // Weak prior keeps the under-determined cases near the visual tip.
        r.push(q[0] * 1e3 * 0.05);
        r.push(q[1] * 0.01);
    });
    (p[0], p[1])
}

/// SR-ICP (or the 6-DOF baseline) on the needle points.
pub fn estimate_pose(points: &[Vector3<f64>], axis: &Line3, visual_tip: &Vector3<f64>, model: &NeedleModel, opts: &PoseOptions) -> Option<PoseEstimate> {
    let (cropped, _) = crop_by_plane(points, axis, visual_tip, model);
    if cropped.len() < 10 {
        return None;
    }
    let p_v = axis.project(visual_tip);
    let (d0, r0) = initial_guess(axis, visual_tip, model);
    let clamp = opts.max_residual;
    let scale = 1e6; // residuals in µm for conditioning
    let (mut shift, mut roll) = (d0, r0);
    match opts.method {
        // Plain 6-DOF ICP (the baseline): no 2-DOF SR-ICP solve, the 6-DOF LM below starts from
        // the Eq. 3.11 initial guess itself.
        PoseMethod::Icp6Dof => {}
        PoseMethod::SrIcpLm => {
            // Start LM from the best of a few rolls: the roll cost has local minima far from φ0.
            let mut best = (f64::INFINITY, d0, r0);
            for k in -3..=3 {
                let r = r0 + k as f64 * 0.25;
                let c = cost_of(&cropped, &pose_from(axis, &p_v, model, d0, r), clamp);
                if c < best.0 {
                    best = (c, d0, r);
                }
            }
            let (p, _) = levenberg_marquardt(vec![best.1, best.2], &[0.2e-6, 1e-4], 60, |q, r| {
                let needle = pose_from(axis, &p_v, model, q[0], q[1]);
                r.clear();
                r.extend(cropped.iter().map(|o| needle.signed_distance(o).clamp(-clamp, clamp) * scale));
            });
            shift = p[0];
            roll = p[1];
        }
        PoseMethod::SrIcpGrid => {
            let (mut ds, mut rs) = (opts.shift_range, opts.roll_range);
            for _ in 0..5 {
                let mut best = (f64::INFINITY, shift, roll);
                for i in -4..=4 {
                    for j in -4..=4 {
                        let (d, r) = (shift + ds * i as f64 / 4.0, roll + rs * j as f64 / 4.0);
                        let c = cost_of(&cropped, &pose_from(axis, &p_v, model, d, r), clamp);
                        if c < best.0 {
                            best = (c, d, r);
                        }
                    }
                }
                shift = best.1;
                roll = best.2;
                ds /= 4.0;
                rs /= 4.0;
            }
        }
    }
    let mut needle = pose_from(axis, &p_v, model, shift, roll);
    if opts.method == PoseMethod::Icp6Dof || opts.refine_axis {
        needle = refine_6dof(&cropped, &needle, model, clamp);
    }
    let rms = (cost_of(&cropped, &needle, clamp) / cropped.len() as f64).sqrt();
    Some(PoseEstimate { pose: needle.pose, shift, roll, initial_shift: d0, initial_roll: r0, rms, points_used: cropped.len() })
}

/// 6-DOF LM: small rotation of the axis (two angles), lateral offset (two), shift and roll.
fn refine_6dof(points: &[Vector3<f64>], start: &PosedNeedle, model: &NeedleModel, clamp: f64) -> PosedNeedle {
    let n0 = start.pose.axis;
    let u = roll_reference(&n0);
    let v = n0.cross(&u);
    let origin0 = start.axis_origin;
    let build = |q: &[f64]| -> PosedNeedle {
        let rot = Rotation3::from_scaled_axis(u * q[0] + v * q[1]);
        let n = rot * n0;
        let origin = origin0 + u * q[2] + v * q[3] + n0 * q[4];
        let roll = start.pose.roll + q[5];
        let e_t = crate::shape::tip_direction(&n, roll);
        PosedNeedle::new(model, NeedlePose { tip: origin + e_t * (model.tip_diameter() / 2.0), axis: n, roll })
    };
    let (p, _) = levenberg_marquardt(vec![0.0; 6], &[1e-5, 1e-5, 0.2e-6, 0.2e-6, 0.2e-6, 1e-4], 40, |q, r| {
        let needle = build(q);
        r.clear();
        r.extend(points.iter().map(|o| needle.signed_distance(o).clamp(-clamp, clamp) * 1e6));
    });
    build(&p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::axis::needle_axis;
    use crate::segmentation::{bscan_stats, segment, SegmentationOptions};
    use crate::synthetic::Scene;

    fn run(method: PoseMethod, refine: bool, seed: u64) -> (f64, f64) {
        let scene = Scene::needle_above_retina([512, 96, 512], seed);
        let (volume, truth) = scene.render();
        let truth = truth.unwrap();
        let model = scene.needle.as_ref().unwrap().0.clone();
        let opts = SegmentationOptions::for_needle(model.diameter, model.tip_diameter());
        let stats: Vec<_> = (0..96).map(|y| bscan_stats(volume.bscan(y), 512, &opts)).collect();
        let seg = segment(&volume, &stats, &opts);
        let axis = needle_axis(&seg.boxes, model.diameter, None, seg.tip_at_low_y, 0.05e-3, 1).unwrap();
        let pts: Vec<_> = seg.needle.iter().map(|p| p.position).collect();
        let est =
            estimate_pose(&pts, &axis.line, &seg.visual_tip.unwrap(), &model, &PoseOptions { method, refine_axis: refine, ..Default::default() }).unwrap();
        let err = (est.pose.tip - truth.tip).norm();
        let roll_err = (est.pose.roll - truth.roll).abs();
        println!(
            "{method:?} refine {refine}: tip error {:.1} µm, roll error {:.2}°, rms {:.1} µm, {} points",
            err * 1e6,
            roll_err.to_degrees(),
            est.rms * 1e6,
            est.points_used
        );
        (err, roll_err)
    }

    #[test]
    fn sr_icp_lm_tip_error_under_10_um() {
        let (err, roll) = run(PoseMethod::SrIcpLm, true, 5);
        assert!(err < 10e-6, "{} µm", err * 1e6);
        assert!(roll < 3f64.to_radians());
    }

    #[test]
    fn sr_icp_grid_and_lm_without_axis_refinement() {
        let (e1, _) = run(PoseMethod::SrIcpGrid, false, 6);
        let (e2, _) = run(PoseMethod::SrIcpLm, false, 6);
        assert!(e1 < 25e-6 && e2 < 25e-6, "{} {}", e1 * 1e6, e2 * 1e6);
    }

    #[test]
    fn icp_6dof_baseline_runs() {
        let (e, _) = run(PoseMethod::Icp6Dof, false, 7);
        assert!(e < 50e-6, "{} µm", e * 1e6);
    }
}

/// How firmly the SR-ICP points fix the tip along the axis: the smaller of the mean squared
/// residual increases (Eq. 3.7, clamped as in the fit) when the posed needle is slid by ±`h`
/// along its axis. Near zero when the points near the tip lie on the round mantle only (the
/// bevel face out of view): then sliding the CAD model forward costs nothing and the SR-ICP
/// shift is undetermined, whatever value the solver returned.
pub fn axial_constraint(points: &[Vector3<f64>], axis: &Line3, visual_tip: &Vector3<f64>, pose: &NeedlePose, model: &NeedleModel, clamp: f64, h: f64) -> f64 {
    let (cropped, _) = crop_by_plane(points, axis, visual_tip, model);
    if cropped.is_empty() {
        return 0.0;
    }
    let at = |d: f64| cost_of(&cropped, &PosedNeedle::new(model, NeedlePose { tip: pose.tip + pose.axis * d, ..*pose }), clamp);
    let c0 = at(0.0);
    (at(h).min(at(-h)) - c0).max(0.0) / cropped.len() as f64
}
