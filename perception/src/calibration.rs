//! Needle calibration above the retina and the tip under the retina (thesis Ch. 5, Eq. 5.2–5.7).
//!
//! The microcannula's bounding-box widths along the needle follow four segments — bevelled tip
//! (rising), thin part (constant), joint (rising), main body (constant) — so a piecewise linear
//! fit with three break points (Eq. 5.2, 5.3) locates the thin part, the joint and the main body.
//! The main body's axis n2 and its start point C2 (where the joint reaches the body diameter),
//! the thin part's axis n1 and the diameters come from the boxes of those segments (Eq. 5.4);
//! the bevel plane is a RANSAC plane (0.01 mm) through the tip segment's points, giving the roll
//! and the bevel angle (Eq. 5.5); the tip T (Eq. 5.6) is the SR-ICP tip of the calibrated model
//! on the thin part. Averaged over several volumes (thesis: 5).
//!
//! Under the retina the tip is invisible, but the main body stays above it: from the body's new
//! axis n2* and start point C2*, T* = C2* + R(n2, n2*)·(T − C2) (Eq. 5.7). The breakpoint-based
//! C2 is measured the same way in both volumes, so its bias cancels.

use crate::axis::needle_axis;
use crate::geometry::{ransac_plane, rotation_between, Line3};
use crate::needle::NeedleModel;
use crate::segmentation::{BoundingBox, Segmentation};
use crate::shape::roll_of;
use crate::volume::Distortion;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A needle calibrated above the retina (frame O, metres, radians).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NeedleCalibration {
    pub needle: String,
    /// Main body axis n2 (unit, base → tip) and body start point C2.
    pub body_axis: Vector3<f64>,
    pub body_start: Vector3<f64>,
    pub body_diameter: f64,
    /// Thin part axis n1 and diameter d1.
    pub thin_axis: Vector3<f64>,
    pub thin_diameter: f64,
    /// Roll and bevel angle from the bevel plane (Eq. 5.5).
    #[serde(default)]
    pub bevel_roll: Option<f64>,
    #[serde(default)]
    pub bevel_angle: Option<f64>,
    /// Tip T (Eq. 5.6) and its roll from SR-ICP.
    pub tip: Vector3<f64>,
    pub roll: f64,
    /// How many volumes were averaged, and the RMS spread of their tips (m).
    pub volumes: usize,
    pub tip_spread: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    #[error("{file}: cannot read or write: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: not a needle calibration: {message}")]
    Parse { file: PathBuf, message: String },
}

impl NeedleCalibration {
    /// Eq. 5.7: the tip for a main body now at (n2*, C2*).
    pub fn tip_from_body(&self, body_axis_now: &Vector3<f64>, body_start_now: &Vector3<f64>) -> Vector3<f64> {
        body_start_now + rotation_between(&self.body_axis, body_axis_now) * (self.tip - self.body_start)
    }

    pub fn save(&self, path: &Path) -> Result<(), CalibrationFileError> {
        let text = serde_json::to_string_pretty(self).map_err(|e| CalibrationFileError::Parse { file: path.to_path_buf(), message: e.to_string() })?;
        std::fs::write(path, text).map_err(|source| CalibrationFileError::Io { file: path.to_path_buf(), source })
    }

    pub fn load(path: &Path) -> Result<Self, CalibrationFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationFileError::Io { file: path.to_path_buf(), source })?;
        serde_json::from_str(&text).map_err(|e| CalibrationFileError::Parse { file: path.to_path_buf(), message: e.to_string() })
    }
}

/// The piecewise linear width model of Eq. 5.2 and its break positions (in the along-needle
/// coordinate t, increasing towards the base).
#[derive(Debug, Clone, PartialEq)]
pub struct WidthProfile {
    /// Break positions between tip/thin, thin/joint, joint/body (the first is None when the tip
    /// segment is not fitted, e.g. under the retina).
    pub tip_end: Option<f64>,
    pub thin_end: f64,
    pub body_start: f64,
    pub thin_width: f64,
    pub body_width: f64,
    /// Mean squared residual (m²).
    pub mse: f64,
}

#[derive(Clone, Copy, Default)]
struct Sums {
    n: f64,
    t: f64,
    w: f64,
    tt: f64,
    tw: f64,
    ww: f64,
}

impl Sums {
    fn add(&self, t: f64, w: f64) -> Sums {
        Sums { n: self.n + 1.0, t: self.t + t, w: self.w + w, tt: self.tt + t * t, tw: self.tw + t * w, ww: self.ww + w * w }
    }
    fn sub(&self, o: &Sums) -> Sums {
        Sums { n: self.n - o.n, t: self.t - o.t, w: self.w - o.w, tt: self.tt - o.tt, tw: self.tw - o.tw, ww: self.ww - o.ww }
    }
    /// (SSE, c) of a constant fit.
    fn constant(&self) -> (f64, f64) {
        if self.n < 1.0 {
            return (0.0, 0.0);
        }
        let c = self.w / self.n;
        ((self.ww - self.w * c).max(0.0), c)
    }
    /// (SSE, k, c) of a linear fit w = k t + c.
    fn linear(&self) -> (f64, f64, f64) {
        if self.n < 2.0 {
            let (e, c) = self.constant();
            return (e, 0.0, c);
        }
        let den = self.n * self.tt - self.t * self.t;
        if den.abs() < 1e-30 {
            let (e, c) = self.constant();
            return (e, 0.0, c);
        }
        let k = (self.n * self.tw - self.t * self.w) / den;
        let c = (self.w - k * self.t) / self.n;
        let sse = self.ww - 2.0 * k * self.tw - 2.0 * c * self.w + k * k * self.tt + 2.0 * k * c * self.t + c * c * self.n;
        (sse.max(0.0), k, c)
    }
}

/// Eq. 5.2, 5.3: exhaustive search of the break indices minimising the mean squared residual.
/// `samples` are (t, w) sorted by t. With `with_tip` the model is rising/const/rising/const,
/// otherwise const/rising/const (the tip segment is in the tissue).
pub fn fit_width_profile(samples: &[(f64, f64)], with_tip: bool) -> Option<WidthProfile> {
    let n = samples.len();
    let min_seg = 2;
    if n < 4 * min_seg {
        return None;
    }
    let mut prefix = vec![Sums::default(); n + 1];
    for (i, &(t, w)) in samples.iter().enumerate() {
        prefix[i + 1] = prefix[i].add(t, w);
    }
    let seg = |a: usize, b: usize| prefix[b].sub(&prefix[a]);
    let mut best: Option<(f64, usize, usize, usize)> = None;
    let o_range: Vec<usize> = if with_tip { (min_seg..n).collect() } else { vec![0] };
    for &o in &o_range {
        let e1 = if with_tip { seg(0, o).linear().0 } else { 0.0 };
        for p in (o + min_seg)..n {
            let e2 = seg(o, p).constant().0;
            if best.is_some_and(|b| e1 + e2 >= b.0) {
                continue;
            }
            for q in (p + min_seg)..=(n - min_seg) {
                let e = e1 + e2 + seg(p, q).linear().0 + seg(q, n).constant().0;
                if best.is_none_or(|b| e < b.0) {
                    best = Some((e, o, p, q));
                }
            }
        }
    }
    let (e, o, p, q) = best?;
    let (_, c2) = seg(o, p).constant();
    let (_, k2, c3) = seg(p, q).linear();
    let (_, c4) = seg(q, n).constant();
    // Break points from the intersections of adjacent lines.
    let cross = |k: f64, c: f64, level: f64, fallback: f64| {
        if k.abs() > 1e-12 {
            (level - c) / k
        } else {
            fallback
        }
    };
    let thin_end = cross(k2, c3, c2, samples[p].0);
    let body_start = cross(k2, c3, c4, samples[q].0);
    let tip_end = if with_tip {
        let (_, k1, c1) = seg(0, o).linear();
        Some(cross(k1, c1, c2, samples[o].0))
    } else {
        None
    };
    Some(WidthProfile { tip_end, thin_end, body_start, thin_width: c2, body_width: c4, mse: e / n as f64 })
}

/// Length of main body (after C2) used for its axis, in the along-needle coordinate (m).
pub const BODY_FIT_LENGTH: f64 = 0.5e-3;

/// The main-body features of one volume.
#[derive(Debug, Clone, PartialEq)]
pub struct BodyFeatures {
    pub profile: WidthProfile,
    pub body_axis: Line3,
    pub body_start: Vector3<f64>,
    pub body_diameter: f64,
    pub thin_axis: Option<Line3>,
    pub thin_diameter: Option<f64>,
}

fn along(b: &BoundingBox, tip_at_low_y: bool) -> f64 {
    if tip_at_low_y {
        b.y
    } else {
        -b.y
    }
}

/// One box per B-scan — the widest voted group, the needle's — ordered from the tip back.
fn widest_box_per_bscan(seg: &Segmentation) -> Vec<&BoundingBox> {
    let mut per_scan: Vec<&BoundingBox> = Vec::new();
    for b in &seg.boxes {
        match per_scan.iter_mut().find(|x| x.bscan == b.bscan) {
            Some(slot) if slot.width() < b.width() => *slot = b,
            Some(_) => {}
            None => per_scan.push(b),
        }
    }
    per_scan.sort_by(|a, b| along(a, seg.tip_at_low_y).total_cmp(&along(b, seg.tip_at_low_y)));
    per_scan
}

/// Width profile, body axis and start point C2 (and the thin part, where visible) from the
/// segmentation of a microcannula.
pub fn body_features(seg: &Segmentation, model: &NeedleModel, distortion: Option<&Distortion>, with_tip: bool, seed: u64) -> Option<BodyFeatures> {
    let per_scan = widest_box_per_bscan(seg);
    let samples: Vec<(f64, f64)> = per_scan.iter().map(|b| (along(b, seg.tip_at_low_y), b.width())).collect();
    let profile = fit_width_profile(&samples, with_tip)?;
    let body_diameter_nominal = model.diameter;
    let thin_nominal = model.tip_diameter();
    // Main body boxes: past the body start by a margin of one B-scan.
    let margin = 1.5 * (samples.last()?.0 - samples.first()?.0) / samples.len().max(2) as f64;
    let body: Vec<BoundingBox> = per_scan
        .iter()
        .filter(|b| {
            let t = along(b, seg.tip_at_low_y) - profile.body_start - margin;
            (0.0..BODY_FIT_LENGTH).contains(&t)
        })
        .map(|b| (*b).clone())
        .collect();
    let thin: Vec<BoundingBox> = per_scan
        .iter()
        .filter(|b| {
            let t = along(b, seg.tip_at_low_y);
            t < profile.thin_end - margin && profile.tip_end.is_none_or(|te| t > te + margin)
        })
        .map(|b| (*b).clone())
        .collect();
    let box_axis = needle_axis(&body, body_diameter_nominal, distortion, seg.tip_at_low_y, 0.05e-3, seed)?.line;
    // Refine n2 on the body's surface points (thousands, against a few dozen box centres): the
    // tip is 2–3 mm from C2, so every 0.1° of n2 is 4–5 µm at the tip under Eq. 5.7. Above and
    // under the retina the same length of body next to C2 is used, so that the fit's bias from
    // seeing only the top of a short stretch of cylinder is the same in both and cancels. Only
    // voted points (those of accepted needle arcs): in the tissue the needle shares the retina's
    // cluster and keeps only those, above the retina its cluster also holds unvoted contour
    // points (the body's steep flanks), and fitting different point sets above and under the
    // retina left n2 0.1° off between them — 5 µm at the tip by Eq. 5.7's 1.9 mm lever arm.
    let body_points: Vec<Vector3<f64>> = seg
        .needle
        .iter()
        .filter(|p| {
            p.vote && {
                let t = if seg.tip_at_low_y { p.position.y } else { -p.position.y };
                (0.0..BODY_FIT_LENGTH).contains(&(t - profile.body_start - margin))
            }
        })
        .map(|p| p.position)
        .collect();
    let body_axis = fit_cylinder_axis(&body_points, &box_axis, body_diameter_nominal / 2.0).unwrap_or(box_axis);
    let diameter = |boxes: &[BoundingBox]| -> Option<f64> {
        let mut m: Vec<f64> = boxes.iter().map(|b| 2.0 * b.ellipse.semi_minor).collect();
        m.sort_by(f64::total_cmp);
        m.get(m.len() / 2).copied()
    };
    let body_diameter = diameter(&body)?;
    let thin_axis = needle_axis(&thin, thin_nominal, distortion, seg.tip_at_low_y, 0.05e-3, seed).map(|a| a.line);
    // C2: the point of l2 at the body-start break (t → y).
    let y_break = if seg.tip_at_low_y { profile.body_start } else { -profile.body_start };
    let dir = body_axis.direction;
    if dir.y.abs() < 1e-3 {
        return None;
    }
    let body_start = body_axis.point + dir * ((y_break - body_axis.point.y) / dir.y);
    Some(BodyFeatures { profile, body_axis, body_start, body_diameter, thin_axis, thin_diameter: diameter(&thin) })
}

/// Length from the tip end (along the needle) whose median box width is taken as the thin
/// part's width by [`thin_part_axis`]: shorter than any thin part (1.5–3 mm).
const THIN_REFERENCE_LENGTH: f64 = 0.8e-3;

/// The thin part's axis n1 of a microcannula above the retina, without the main body: the boxes
/// from the tip end up to where the joint starts (two successive boxes wider than the thin
/// part's width by 8 % + 8 µm, the width taken as the median over the first 0.8 mm), fitted as a
/// straight needle of diameter d1 (Eq. 3.2, RANSAC 0.05 mm). The boxes within one bevel length
/// (d1 / tan β) of the first are left out when six or more remain: the bevel cuts the top arc,
/// so their top middles are not above the axis. The piecewise fit of Eq. 5.2/5.3
/// needs all four segments; above the retina the tip is visible and the thin part is a straight
/// 32G needle, so its axis (and SR-ICP on it) does not depend on the main body being in the
/// field — which it is not when a 3 mm thin part crosses a 4 mm field, or the body rises out of
/// the imaging range at a steep tilt.
pub fn thin_part_axis(seg: &Segmentation, model: &NeedleModel, distortion: Option<&Distortion>, seed: u64) -> Option<Line3> {
    let per_scan = widest_box_per_bscan(seg);
    let t0 = along(per_scan.first()?, seg.tip_at_low_y);
    let mut reference: Vec<f64> = per_scan.iter().filter(|b| along(b, seg.tip_at_low_y) - t0 < THIN_REFERENCE_LENGTH).map(|b| b.width()).collect();
    reference.sort_by(f64::total_cmp);
    let w_ref = *reference.get(reference.len() / 2)?;
    let limit = 1.08 * w_ref + 8e-6;
    let joint = per_scan.windows(2).position(|w| w[0].width() > limit && w[1].width() > limit).unwrap_or(per_scan.len());
    let bevel = model.tip_diameter() / model.bevel_deg.to_radians().tan().max(0.05);
    let thin: Vec<BoundingBox> = per_scan[..joint].iter().filter(|b| b.width() <= limit).map(|b| (*b).clone()).collect();
    let clean: Vec<BoundingBox> = thin.iter().filter(|b| along(b, seg.tip_at_low_y) - t0 >= bevel).cloned().collect();
    let use_boxes = if clean.len() >= 6 { &clean } else { &thin };
    needle_axis(use_boxes, model.tip_diameter(), distortion, seg.tip_at_low_y, 0.05e-3, seed).map(|a| a.line)
}

/// Least-squares cylinder axis of known `radius` through surface points (LM on two direction
/// angles and two lateral offsets, residual = distance to the axis − radius, clamped at 30 µm).
pub fn fit_cylinder_axis(points: &[Vector3<f64>], initial: &Line3, radius: f64) -> Option<Line3> {
    if points.len() < 20 {
        return None;
    }
    let n0 = initial.direction;
    let u = crate::shape::roll_reference(&n0);
    let v = n0.cross(&u);
    let build = |q: &[f64]| -> Line3 {
        let rot = nalgebra::Rotation3::from_scaled_axis(u * q[0] + v * q[1]);
        Line3 { point: initial.point + u * q[2] + v * q[3], direction: (rot * n0).normalize() }
    };
    let (q, _) = crate::geometry::levenberg_marquardt(vec![0.0; 4], &[1e-5, 1e-5, 0.2e-6, 0.2e-6], 40, |q, r| {
        let line = build(q);
        r.clear();
        r.extend(points.iter().map(|p| (line.distance(p) - radius).clamp(-30e-6, 30e-6) * 1e6));
    });
    let line = build(&q);
    (line.direction.angle(&n0) < 0.1).then_some(line)
}

/// The bevel plane (RANSAC, 0.01 mm) of the tip segment's points: roll and bevel angle
/// (Eq. 5.5). β is the angle between the plane and the thin axis; the roll is that of the tip's
/// radial direction, opposite to the plane normal's radial part (the bevel faces away from the
/// tip side).
pub fn bevel_from_points(points: &[Vector3<f64>], thin_axis: &Vector3<f64>, seed: u64) -> Option<(f64, f64)> {
    let (plane, mask) = ransac_plane(points, 0.01e-3, 300, seed)?;
    if mask.iter().filter(|m| **m).count() < 10 {
        return None;
    }
    let n = plane.normal;
    let beta = n.dot(thin_axis).abs().clamp(0.0, 1.0).asin();
    let n_up = if n.z < 0.0 { n } else { -n };
    let radial = n_up - thin_axis * n_up.dot(thin_axis);
    if radial.norm() < 1e-9 {
        return None;
    }
    Some((roll_of(thin_axis, &(-radial.normalize())), beta))
}

/// Average per-volume calibrations (a static needle): mean of the vectors, axes renormalised.
pub fn average(parts: &[NeedleCalibration]) -> Option<NeedleCalibration> {
    let first = parts.first()?;
    let n = parts.len() as f64;
    let mean3 = |f: &dyn Fn(&NeedleCalibration) -> Vector3<f64>| parts.iter().fold(Vector3::zeros(), |a, p| a + f(p)) / n;
    let mean1 = |f: &dyn Fn(&NeedleCalibration) -> f64| parts.iter().map(f).sum::<f64>() / n;
    let tip = mean3(&|p| p.tip);
    let spread = (parts.iter().map(|p| (p.tip - tip).norm_squared()).sum::<f64>() / n).sqrt();
    let opt_mean = |f: &dyn Fn(&NeedleCalibration) -> Option<f64>| {
        let v: Vec<f64> = parts.iter().filter_map(f).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    Some(NeedleCalibration {
        needle: first.needle.clone(),
        body_axis: mean3(&|p| p.body_axis).normalize(),
        body_start: mean3(&|p| p.body_start),
        body_diameter: mean1(&|p| p.body_diameter),
        thin_axis: mean3(&|p| p.thin_axis).normalize(),
        thin_diameter: mean1(&|p| p.thin_diameter),
        bevel_roll: opt_mean(&|p| p.bevel_roll),
        bevel_angle: opt_mean(&|p| p.bevel_angle),
        tip,
        roll: mean1(&|p| p.roll),
        volumes: parts.len(),
        tip_spread: spread,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn width_profile_finds_three_breaks() {
        let mut s = Vec::new();
        for i in 0..80 {
            let t = i as f64 * 30e-6;
            let w = if t < 0.6e-3 {
                0.235e-3 * t / 0.6e-3
            } else if t < 1.5e-3 {
                0.235e-3
            } else if t < 1.9e-3 {
                0.235e-3 + (0.908e-3 - 0.235e-3) * (t - 1.5e-3) / 0.4e-3
            } else {
                0.908e-3
            };
            s.push((t, w));
        }
        let p = fit_width_profile(&s, true).unwrap();
        assert!((p.tip_end.unwrap() - 0.6e-3).abs() < 5e-6, "{p:?}");
        assert!((p.thin_end - 1.5e-3).abs() < 5e-6 && (p.body_start - 1.9e-3).abs() < 5e-6, "{p:?}");
        let tail: Vec<_> = s.iter().copied().filter(|x| x.0 > 0.9e-3).collect();
        let q = fit_width_profile(&tail, false).unwrap();
        assert!((q.body_start - 1.9e-3).abs() < 5e-6, "{q:?}");
    }

    #[test]
    fn eq_5_7_moves_the_tip_with_the_body() {
        let cal = NeedleCalibration {
            needle: "m".into(),
            body_axis: Vector3::new(0.0, -1.0, 0.2).normalize(),
            body_start: Vector3::new(1e-3, 3e-3, 0.5e-3),
            body_diameter: 0.9e-3,
            thin_axis: Vector3::new(0.0, -1.0, 0.2).normalize(),
            thin_diameter: 0.235e-3,
            bevel_roll: None,
            bevel_angle: None,
            tip: Vector3::new(1e-3, 0.0, 1.1e-3),
            roll: 0.0,
            volumes: 1,
            tip_spread: 0.0,
        };
        // Advance by 100 µm along the axis: the tip follows.
        let adv = cal.body_axis * 100e-6;
        let t = cal.tip_from_body(&cal.body_axis, &(cal.body_start + adv));
        assert!((t - (cal.tip + adv)).norm() < 1e-12);
        let dir = std::env::temp_dir().join("perception_cal_test.json");
        cal.save(&dir).unwrap();
        assert_eq!(NeedleCalibration::load(&dir).unwrap(), cal);
        std::fs::write(&dir, "{").unwrap();
        let err = NeedleCalibration::load(&dir).unwrap_err().to_string();
        assert!(err.contains("perception_cal_test.json") && err.contains("not a needle calibration"), "{err}");
    }
}
