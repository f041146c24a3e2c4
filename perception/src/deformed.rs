//! Deformed thin needles under the retina (SPEC §5 step 8, thesis Ch. 6): the 41G flexible needle
//! bends in tissue, so the rigid-model localization of Ch. 5 does not hold below the ILM.
//!
//! The B-scans cut the needle across (the needle runs along the slow axis O.y, as in thesis
//! §6.3.1: "the needle bevel part cross-section is a spot, the body a half ellipse"). Three stages:
//!
//! 1. **Needle above the retina** (thesis §6.3.1, point (4)): per B-scan the topmost bright
//!    boundary is found per A-scan; the retina's surface (ILM) is its running median over a
//!    window much wider than the needle; a run of A-scans whose top lies well above the ILM is a
//!    needle cross-section, and the middle of its upper edge is the point `M_i` (Eq. 6.1's data).
//! 2. **Curve and extrapolation**: the second-order space polynomial of Eq. 6.1,
//!    x(s) = a₂s² + a₁s + a₀, z(s) = b₂s² + b₁s + b₀ (s the B-scan position), is fitted by MSAC
//!    (Eq. 6.2–6.4: inliers e_i < ε, cost Σ min(e_i, ε) with e_i the Euclidean distance of Eq. 6.3)
//!    and refined by least squares on the inliers; evaluated beyond the last point it predicts the
//!    needle under the retina.
//! 3. **ROI and detector**: Eq. 6.5 crops a w × h ROI (120 × 240 px at the thesis's 512 × 1024
//!    B-scans over 3 × 2 mm, i.e. 0.70 × 0.47 mm; scaled to the volume's voxel size) centred on the
//!    prediction in every B-scan where it is inside the image. Each ROI is classified NN (no
//!    needle), NAR (needle above retina) or NUR (needle under retina, interacting with tissue) with
//!    a bounding box.
//!
//! **Two detectors** ([`RoiDetector`]): the learned one of [`crate::detector`] (thesis §6.3.2: a
//! RetinaNet-style one-stage network with focal loss, trained on simulated crops; the default)
//! and [`classify_roi`], a classical, hand-designed rule on measured image evidence, in this
//! order: a needle cross-section above the ILM (stage 1's run) → NAR; else a shadow in the
//! retina under the predicted position (the metal attenuates the tissue below it, thesis
//! Fig. 5.3), with its onset giving the needle's top → NUR; else NN. The classical box is the
//! B-scan's cut of the CAD tube ([`NeedleModel`]: its radius across, stretched along the
//! curve's slope) placed on the detected top. Both detectors box the needle's cut by the
//! B-scan, as the simulator's labels do. Their numbers on simulated volumes are in `subretinal bench deformed` and BENCHMARKS.md;
//! they say nothing about real tissue.

use crate::detector::{crop_roi, LearnedDetector};
use crate::geometry::SplitMix64;
use crate::needle::NeedleModel;
use crate::volume::Volume;
use std::time::Instant;

/// Why the deformed-needle stage produced no result.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeformedError {
    #[error("volume dimensions {dims:?} too small for the deformed-needle stage")]
    VolumeTooSmall { dims: [usize; 3] },
    #[error("volume data has {got} voxels, dimensions need {expected}")]
    BadData { got: usize, expected: usize },
    #[error("only {found} needle cross-sections above the retina ({needed} needed for Eq. 6.1)")]
    TooFewPoints { found: usize, needed: usize },
    #[error("MSAC found no needle curve with {needed} inliers")]
    NoConsensus { needed: usize },
    #[error("invalid option `{name}` = {value}")]
    InvalidOption { name: &'static str, value: f64 },
    #[error("learned ROI detector: {0}")]
    Detector(String),
}

/// The classifier of stage 3.
#[derive(Clone, Copy)]
pub enum RoiDetector<'a> {
    /// The rule of [`classify_roi`].
    Classical,
    /// The trained network of [`crate::detector`].
    Learned(&'a LearnedDetector),
}

/// Parameters of the stage. Lengths in metres.
#[derive(Debug, Clone, PartialEq)]
pub struct DeformedOptions {
    /// ROI width and height (Eq. 6.5): 120 × 240 px of the thesis's 512 × 1024 B-scans over
    /// 3 × 2 mm.
    pub roi_size: [f64; 2],
    /// MSAC inlier tolerance ε (Eq. 6.2).
    pub msac_epsilon: f64,
    pub msac_iterations: usize,
    pub seed: u64,
    /// A-scan top above the ILM by more than this is needle (stage 1).
    pub above_margin: f64,
    /// Grey level of the topmost bright boundary (3-voxel axial mean).
    pub bright_threshold: f64,
    /// Shadow: retina band mean below this fraction of the reference (grey-level difference
    /// below, see [`classify_roi`]).
    pub shadow_drop: f64,
}

impl Default for DeformedOptions {
    fn default() -> Self {
        Self {
            roi_size: [120.0 * 3e-3 / 512.0, 240.0 * 2e-3 / 1024.0],
            msac_epsilon: 15e-6,
            msac_iterations: 400,
            seed: 0x6465_666f_726d,
            above_margin: 25e-6,
            bright_threshold: 120.0,
            shadow_drop: 12.0,
        }
    }
}

/// The classes of thesis §6.3.2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum RoiClass {
    /// No needle.
    Nn,
    /// Needle above the retina, no interaction with tissue.
    Nar,
    /// Needle under the retina (interacting with tissue).
    Nur,
}

/// Middle of the upper edge of a needle cross-section (thesis M_i), metres in the raw volume:
/// `s` = B-scan position (O.y), `x` lateral, `z` depth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedlePoint {
    pub bscan: usize,
    pub s: f64,
    pub x: f64,
    pub z: f64,
}

/// Eq. 6.1: x(s) = a₂s² + a₁s + a₀, z(s) = b₂s² + b₁s + b₀ (metres; the needle's top edge).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedleCurve {
    pub a: [f64; 3],
    pub b: [f64; 3],
    pub inliers: usize,
    /// Range of s covered by the inliers.
    pub s_range: [f64; 2],
}

impl NeedleCurve {
    pub fn x(&self, s: f64) -> f64 {
        self.a[0] * s * s + self.a[1] * s + self.a[2]
    }
    pub fn z(&self, s: f64) -> f64 {
        self.b[0] * s * s + self.b[1] * s + self.b[2]
    }
    /// (dx/ds, dz/ds) at `s`.
    pub fn slope(&self, s: f64) -> (f64, f64) {
        (2.0 * self.a[0] * s + self.a[1], 2.0 * self.b[0] * s + self.b[1])
    }
    /// Eq. 6.3: distance of a point from the curve at its own s.
    pub fn error(&self, p: &NeedlePoint) -> f64 {
        ((p.x - self.x(p.s)).powi(2) + (p.z - self.z(p.s)).powi(2)).sqrt()
    }
}

/// An ROI in B-scan pixels (Eq. 6.5): top-left corner and size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Roi {
    pub bscan: usize,
    pub x0: usize,
    pub z0: usize,
    pub w: usize,
    pub h: usize,
}

/// Box in B-scan pixels: [x_min, z_min, x_max, z_max] (fractional).
pub type PixelBox = [f64; 4];

/// Intersection over union of two boxes.
pub fn iou(a: &PixelBox, b: &PixelBox) -> f64 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// One ROI's verdict.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    pub roi: Roi,
    pub class: RoiClass,
    /// Confidence in [0, 1] (a contrast measure, not a probability).
    pub score: f64,
    /// The needle's cross-section (None for NN).
    pub bbox: Option<PixelBox>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct DeformedResult {
    pub points: Vec<NeedlePoint>,
    pub curve: NeedleCurve,
    pub detections: Vec<Detection>,
    /// ILM depth (pixels) per B-scan and A-scan (running median of the top boundary).
    pub ilm: Vec<Vec<f64>>,
    pub elapsed_ms: f64,
    /// Of which stage 3 (cropping and classifying the ROIs).
    pub detector_ms: f64,
}

/// Per-B-scan analysis of stage 1.
struct Bscan {
    /// ILM estimate per A-scan (pixels).
    ilm: Vec<f64>,
    /// Needle runs above the ILM: (first A-scan, last A-scan, min top in pixels).
    runs: Vec<(usize, usize, f64)>,
}

fn analyse_bscan(volume: &Volume, iy: usize, opts: &DeformedOptions, needle_px: f64) -> Bscan {
    let [nx, _, nz] = volume.dims;
    let sz = volume.voxel_size[2];
    let mut top = vec![f64::NAN; nx];
    for (ix, t) in top.iter_mut().enumerate() {
        let start = volume.index(ix, iy, 0);
        let col = &volume.data[start..start + nz];
        let mut sum: u32 = col[..3].iter().map(|&v| v as u32).sum();
        for k in 1..nz - 2 {
            sum = sum + col[k + 2] as u32 - col[k - 1] as u32;
            if sum as f64 / 3.0 >= opts.bright_threshold {
                *t = k as f64;
                break;
            }
        }
    }
    // ILM: running median over a window of ~6 needle widths (ignores the needle's bump).
    let half = ((3.0 * needle_px).ceil() as usize).max(4);
    let ilm: Vec<f64> = (0..nx)
        .map(|ix| {
            let mut w: Vec<f64> = top[ix.saturating_sub(half)..(ix + half + 1).min(nx)].iter().copied().filter(|v| v.is_finite()).collect();
            if w.is_empty() {
                return f64::NAN;
            }
            crate::stats::upper_median_in_place(&mut w).unwrap_or(f64::NAN)
        })
        .collect();
    let margin_px = opts.above_margin / sz;
    let mut runs = Vec::new();
    let mut ix = 0;
    while ix < nx {
        let above = |i: usize| top[i].is_finite() && ilm[i].is_finite() && top[i] < ilm[i] - margin_px;
        if !above(ix) {
            ix += 1;
            continue;
        }
        let first = ix;
        while ix < nx && above(ix) {
            ix += 1;
        }
        let last = ix - 1;
        let width = (last - first + 1) as f64;
        if width >= 2.0 && width <= 3.0 * needle_px {
            let z = top[first..=last].iter().copied().fold(f64::INFINITY, f64::min);
            // Metal casts a shadow (thesis §6.3.1): below the top band the central A-scans are
            // dark; a bump of tissue is not. A top touching the image's first rows is a mirror
            // ghost or a cut-off shaft, not a usable top edge.
            let centre = (first + last) / 2;
            let span = (width / 4.0) as usize;
            // (From 60 to 140 µm under the top: past the top line's decay.)
            let (k0, k1) = (((z + 60e-6 / sz) as usize).min(nz), ((z + 140e-6 / sz) as usize).min(nz));
            let shadow = (centre - span..=centre + span)
                .map(|ix| {
                    let start = volume.index(ix, iy, 0);
                    volume.data[start + k0..start + k1].iter().map(|&v| v as f64).sum::<f64>() / (k1 - k0).max(1) as f64
                })
                .sum::<f64>()
                / (2 * span + 1) as f64;
            // A mirror ghost of a needle above the range (thesis Fig. 3.1b) is a line whose tail
            // points up: its grey keeps rising below the first bright voxel. A real top edge
            // peaks within 4 voxels of it (a ghost is > 25 grey levels brighter further down).
            let col = {
                let start = volume.index(centre, iy, 0);
                &volume.data[start..start + nz]
            };
            // (The centre A-scan's own top: near the tip the bevel leaves the walls higher.)
            let zt = if top[centre].is_finite() { top[centre] as usize } else { z as usize };
            let early = col[zt..(zt + 4).min(nz)].iter().copied().max().unwrap_or(0);
            let later = col[(zt + 4).min(nz)..(zt + 30).min(nz)].iter().copied().max().unwrap_or(0);
            if k1 > k0 && shadow < 0.6 * opts.bright_threshold && z >= 8.0 && later as u32 <= early as u32 + 25 {
                runs.push((first, last, z));
            }
        }
    }
    Bscan { ilm, runs }
}

/// Exact quadratic through three (s, v) samples, as [c₂, c₁, c₀].
fn quadratic_through(p: [(f64, f64); 3]) -> Option<[f64; 3]> {
    let m = nalgebra::Matrix3::new(p[0].0 * p[0].0, p[0].0, 1.0, p[1].0 * p[1].0, p[1].0, 1.0, p[2].0 * p[2].0, p[2].0, 1.0);
    let c = m.lu().solve(&nalgebra::Vector3::new(p[0].1, p[1].1, p[2].1))?;
    Some([c[0], c[1], c[2]])
}

/// Least-squares quadratic v(s) on the samples (centred for conditioning).
fn quadratic_ls(samples: &[(f64, f64)]) -> Option<[f64; 3]> {
    if samples.len() < 3 {
        return None;
    }
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut atb = nalgebra::Vector3::<f64>::zeros();
    let k = 1e3; // mm for conditioning
    for &(s, v) in samples {
        let r = nalgebra::Vector3::new((s * k).powi(2), s * k, 1.0);
        ata += r * r.transpose();
        atb += r * v;
    }
    let c = ata.lu().solve(&atb)?;
    Some([c[0] * k * k, c[1] * k, c[2]])
}

/// MSAC fit of Eq. 6.1 (Eq. 6.2–6.4) to the points, refined by least squares on the inliers.
pub fn fit_needle_curve(points: &[NeedlePoint], opts: &DeformedOptions) -> Result<NeedleCurve, DeformedError> {
    const NEEDED: usize = 5;
    if points.len() < NEEDED {
        return Err(DeformedError::TooFewPoints { found: points.len(), needed: NEEDED });
    }
    let eps = opts.msac_epsilon;
    let mut rng = SplitMix64::new(opts.seed);
    let curve_of = |a: [f64; 3], b: [f64; 3]| NeedleCurve { a, b, inliers: 0, s_range: [0.0, 0.0] };
    let cost = |c: &NeedleCurve| points.iter().map(|p| c.error(p).min(eps)).sum::<f64>();
    let mut best: Option<(f64, NeedleCurve)> = None;
    for _ in 0..opts.msac_iterations {
        let (i, j, k) = (rng.index(points.len()), rng.index(points.len()), rng.index(points.len()));
        let trio = [points[i], points[j], points[k]];
        if (trio[0].s - trio[1].s).abs() < 1e-9 || (trio[0].s - trio[2].s).abs() < 1e-9 || (trio[1].s - trio[2].s).abs() < 1e-9 {
            continue;
        }
        let (Some(a), Some(b)) = (quadratic_through(trio.map(|p| (p.s, p.x))), quadratic_through(trio.map(|p| (p.s, p.z)))) else { continue };
        let c = curve_of(a, b);
        let value = cost(&c);
        let better = match &best {
            Some((v, _)) => value < *v,
            None => true,
        };
        if better {
            best = Some((value, c));
        }
    }
    let (_, mut curve) = best.ok_or(DeformedError::NoConsensus { needed: NEEDED })?;
    for _ in 0..2 {
        let inliers: Vec<&NeedlePoint> = points.iter().filter(|p| curve.error(p) < eps).collect();
        if inliers.len() < NEEDED {
            return Err(DeformedError::NoConsensus { needed: NEEDED });
        }
        let xs: Vec<(f64, f64)> = inliers.iter().map(|p| (p.s, p.x)).collect();
        let zs: Vec<(f64, f64)> = inliers.iter().map(|p| (p.s, p.z)).collect();
        let (Some(a), Some(b)) = (quadratic_ls(&xs), quadratic_ls(&zs)) else { return Err(DeformedError::NoConsensus { needed: NEEDED }) };
        let lo = inliers.iter().map(|p| p.s).fold(f64::INFINITY, f64::min);
        let hi = inliers.iter().map(|p| p.s).fold(f64::NEG_INFINITY, f64::max);
        curve = NeedleCurve { a, b, inliers: inliers.len(), s_range: [lo, hi] };
    }
    Ok(curve)
}

/// Eq. 6.5: the ROI of B-scan `iy` around the predicted needle, or None when the prediction is in
/// the upper h/2 of the image (the needle far above the retina) or outside the B-scan laterally.
pub fn roi_for(volume: &Volume, curve: &NeedleCurve, iy: usize, opts: &DeformedOptions) -> Option<Roi> {
    let [nx, _, nz] = volume.dims;
    let [sx, sy, sz] = volume.voxel_size;
    let (w, h) = (((opts.roi_size[0] / sx).round() as usize).clamp(4, nx), ((opts.roi_size[1] / sz).round() as usize).clamp(4, nz));
    let s = iy as f64 * sy;
    let (xp, zp) = (curve.x(s) / sx, curve.z(s) / sz);
    if !(xp.is_finite() && zp.is_finite()) || zp < h as f64 / 2.0 || xp < 0.0 || xp >= nx as f64 {
        return None;
    }
    let x0 = (xp - w as f64 / 2.0).round().clamp(0.0, (nx - w) as f64) as usize;
    let z0 = if zp > (nz - h) as f64 + h as f64 / 2.0 { nz - h } else { (zp - h as f64 / 2.0).round().clamp(0.0, (nz - h) as f64) as usize };
    Some(Roi { bscan: iy, x0, z0, w, h })
}

/// The classical detector on one ROI (see the module doc). `predicted` is the
/// curve's top-edge prediction (pixels) in this B-scan; `radius_px` the needle radius in
/// (lateral, axial) pixels.
fn classify_roi(volume: &Volume, roi: &Roi, analysis: &Bscan, predicted: (f64, f64), radius_px: (f64, f64), opts: &DeformedOptions) -> Detection {
    let [_, _, nz] = volume.dims;
    let (rx, rz) = radius_px;
    // The cross-section under the detected top: the CAD circle, except near the tip where the
    // bevel has cut the tube's top away and the top edge has moved down towards the sharp point
    // while the bottom stays on the tube bottom predicted by the curve (a "spot", thesis §6.3.1).
    let tube_bottom = predicted.1 + 2.0 * rz;
    let box_at = |xc: f64, z_top: f64| [xc - rx, z_top, xc + rx, (z_top + 2.0 * rz).min(tube_bottom.max(z_top + 0.5 * rz))];
    let (x_lo, x_hi) = (roi.x0 as f64, (roi.x0 + roi.w) as f64);
    let (z_lo, z_hi) = (roi.z0 as f64, (roi.z0 + roi.h) as f64);
    // (1) A needle cross-section above the ILM inside the ROI, the one nearest the prediction.
    let nar = analysis
        .runs
        .iter()
        .filter(|(a, b, z)| {
            let xc = 0.5 * (*a + *b) as f64;
            xc >= x_lo && xc < x_hi && *z >= z_lo && *z < z_hi
        })
        .min_by(|p, q| {
            let d = |r: &(usize, usize, f64)| (0.5 * (r.0 + r.1) as f64 - predicted.0).abs();
            d(p).total_cmp(&d(q))
        });
    if let Some(&(a, b, z)) = nar {
        // The cross-section is the CAD circle under the detected top; reaching below the
        // segmented ILM means it interacts with the tissue (NUR), else NAR.
        let xc = 0.5 * (a + b) as f64;
        let ilm = analysis.ilm[(a + b) / 2];
        let bbox = box_at(xc, z);
        let clearance = ilm - bbox[3];
        let (class, score) =
            if clearance >= 0.0 { (RoiClass::Nar, (0.6 + clearance / (4.0 * rz)).min(1.0)) } else { (RoiClass::Nur, (0.6 - clearance / (4.0 * rz)).min(1.0)) };
        return Detection { roi: *roi, class, score, bbox: Some(bbox) };
    }
    // (2) A shadow in the retina below the ILM near the predicted position. Per A-scan: mean grey
    // over a band starting where the needle's top is predicted (or the ILM, whichever is deeper)
    // to 2·r below it, against the same band in the ROI's A-scans farther than 3r laterally.
    let band_mean = |ix: usize, from: f64, len: f64| -> Option<f64> {
        let k0 = from.max(0.0) as usize;
        let k1 = ((from + len) as usize).min(nz);
        if k1 <= k0 + 2 {
            return None;
        }
        let start = volume.index(ix, roi.bscan, 0);
        Some(volume.data[start + k0..start + k1].iter().map(|&v| v as f64).sum::<f64>() / (k1 - k0) as f64)
    };
    // Only where the curve puts the needle at the retina (its bottom within 2r of the ILM or
    // deeper): a needle far above shadows the retina too, but does not interact with it.
    let ilm_at_prediction = analysis.ilm[(predicted.0.round().max(0.0) as usize).min(analysis.ilm.len() - 1)];
    if !(ilm_at_prediction.is_finite() && predicted.1 + 4.0 * rz >= ilm_at_prediction) {
        return Detection { roi: *roi, class: RoiClass::Nn, score: 0.5, bbox: None };
    }
    let columns: Vec<usize> = (roi.x0..roi.x0 + roi.w).filter(|&ix| analysis.ilm[ix].is_finite()).collect();
    let depth_under = |ix: usize| (analysis.ilm[ix] + 3.0).max(predicted.1 - rz);
    let reference: Vec<f64> =
        columns.iter().filter(|&&ix| (ix as f64 - predicted.0).abs() > 3.0 * rx).filter_map(|&ix| band_mean(ix, depth_under(ix), 3.0 * rz)).collect();
    if reference.len() >= 4 {
        let ref_level = crate::stats::upper_median_in_place(&mut reference.clone()).unwrap_or(f64::NAN);
        // Shadowed A-scans within ±2r of the prediction: smoothed over 3 A-scans.
        let near: Vec<usize> = columns.iter().copied().filter(|&ix| (ix as f64 - predicted.0).abs() <= 2.0 * rx).collect();
        let drops: Vec<(usize, f64)> = near.iter().filter_map(|&ix| band_mean(ix, depth_under(ix), 3.0 * rz).map(|m| (ix, ref_level - m))).collect();
        let smooth: Vec<(usize, f64)> = (0..drops.len())
            .map(|i| {
                let w = &drops[i.saturating_sub(1)..(i + 2).min(drops.len())];
                (drops[i].0, w.iter().map(|d| d.1).sum::<f64>() / w.len() as f64)
            })
            .collect();
        let shadowed: Vec<&(usize, f64)> = smooth.iter().filter(|d| d.1 > opts.shadow_drop).collect();
        if shadowed.len() as f64 >= rx.max(2.0) {
            let xc = shadowed.iter().map(|d| d.0 as f64).sum::<f64>() / shadowed.len() as f64;
            let contrast = shadowed.iter().map(|d| d.1).sum::<f64>() / shadowed.len() as f64;
            // Onset of the shadow along the centre A-scans: the needle's top in tissue.
            let ixc = xc.round() as usize;
            let ilm_c = analysis.ilm[ixc.min(analysis.ilm.len() - 1)];
            let top = shadow_onset(volume, roi.bscan, ixc, ilm_c, ref_level, opts.shadow_drop, nz).unwrap_or(predicted.1.max(ilm_c));
            let score = (contrast / (4.0 * opts.shadow_drop)).clamp(0.05, 0.95);
            return Detection { roi: *roi, class: RoiClass::Nur, score, bbox: Some(box_at(xc, top)) };
        }
    }
    Detection { roi: *roi, class: RoiClass::Nn, score: 0.5, bbox: None }
}

/// First depth below the ILM at which a 5-voxel running mean of the A-scan `ix` (averaged with its
/// two neighbours) falls `drop` grey levels under `reference` and stays there for 5 voxels.
fn shadow_onset(volume: &Volume, iy: usize, ix: usize, ilm: f64, reference: f64, drop: f64, nz: usize) -> Option<f64> {
    let [nx, _, _] = volume.dims;
    let cols: Vec<&[u8]> = (ix.saturating_sub(1)..(ix + 2).min(nx))
        .map(|c| {
            let start = volume.index(c, iy, 0);
            &volume.data[start..start + nz]
        })
        .collect();
    let value = |k: usize| cols.iter().map(|c| c[k] as f64).sum::<f64>() / cols.len() as f64;
    let k0 = (ilm.max(0.0) as usize + 2).min(nz);
    let mean5 = |k: usize| (k..(k + 5).min(nz)).map(value).sum::<f64>() / 5.0;
    (k0..nz.saturating_sub(10)).find(|&k| (0..5).all(|j| mean5(k + j) < reference - drop)).map(|k| k as f64)
}

/// Run the three stages on one raw volume (see the module doc).
pub fn detect_deformed(volume: &Volume, needle: &NeedleModel, opts: &DeformedOptions, detector: RoiDetector) -> Result<DeformedResult, DeformedError> {
    let t0 = Instant::now();
    let [nx, ny, nz] = volume.dims;
    if nx < 16 || ny < 5 || nz < 32 {
        return Err(DeformedError::VolumeTooSmall { dims: volume.dims });
    }
    if volume.data.len() != nx * ny * nz {
        return Err(DeformedError::BadData { got: volume.data.len(), expected: nx * ny * nz });
    }
    for (name, v) in
        [("roi_size.w", opts.roi_size[0]), ("roi_size.h", opts.roi_size[1]), ("msac_epsilon", opts.msac_epsilon), ("above_margin", opts.above_margin)]
    {
        if !(v.is_finite() && v > 0.0) {
            return Err(DeformedError::InvalidOption { name, value: v });
        }
    }
    let [sx, sy, sz] = volume.voxel_size;
    let radius = needle.radius_at(0.0);
    let needle_px = 2.0 * radius / sx;
    let analyses: Vec<Bscan> = (0..ny).map(|iy| analyse_bscan(volume, iy, opts, needle_px)).collect();
    let points: Vec<NeedlePoint> = analyses
        .iter()
        .enumerate()
        .flat_map(|(iy, a)| a.runs.iter().map(move |&(f, l, z)| NeedlePoint { bscan: iy, s: iy as f64 * sy, x: 0.5 * (f + l) as f64 * sx, z: z * sz }))
        .collect();
    let curve = fit_needle_curve(&points, opts)?;
    // Candidates run from the needle's shallow observed end through the deep end and beyond
    // (the extrapolation under the retina); before the shallow end the needle is higher still,
    // out of the image or far above the retina ("ignored", thesis §6.3.1).
    let [s_lo, s_hi] = curve.s_range;
    let tip_at_hi = curve.z(s_hi) >= curve.z(s_lo);
    let rois: Vec<Roi> = (0..ny)
        .filter(|&iy| {
            let s = iy as f64 * sy;
            !((tip_at_hi && s < s_lo - 0.5 * sy) || (!tip_at_hi && s > s_hi + 0.5 * sy))
        })
        .filter_map(|iy| roi_for(volume, &curve, iy, opts))
        .collect();
    let t_detect = Instant::now();
    let detections = match detector {
        RoiDetector::Classical => rois
            .iter()
            .map(|roi| {
                let s = roi.bscan as f64 * sy;
                // The B-scan cuts the tube in an ellipse: r across, r·|a|/|a.y| along the needle's
                // slope (the curve's), so a steep needle's cut is tall.
                let slope = curve.slope(s);
                let stretch = (1.0 + slope.0 * slope.0 + slope.1 * slope.1).sqrt();
                classify_roi(volume, roi, &analyses[roi.bscan], (curve.x(s) / sx, curve.z(s) / sz), (radius / sx, radius * stretch / sz), opts)
            })
            .collect(),
        RoiDetector::Learned(net) => {
            let failed = |e: crate::detector::DetectorError| DeformedError::Detector(e.to_string());
            let crops = rois.iter().map(|roi| crop_roi(volume, roi)).collect::<Result<Vec<_>, _>>().map_err(failed)?;
            let verdicts = net.detect(&crops).map_err(failed)?;
            rois.iter().zip(verdicts).map(|(roi, v)| Detection { roi: *roi, class: v.class, score: v.score as f64, bbox: v.pixel_box(roi) }).collect()
        }
    };
    let detector_ms = t_detect.elapsed().as_secs_f64() * 1e3;
    Ok(DeformedResult {
        points,
        curve,
        detections,
        ilm: analyses.into_iter().map(|a| a.ilm).collect(),
        elapsed_ms: t0.elapsed().as_secs_f64() * 1e3,
        detector_ms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::VolumeMeta;

    #[test]
    fn msac_recovers_eq_6_1_despite_outliers() {
        let (a, b) = ([400.0, 0.02, 1.5e-3], [-300.0, 0.4, 0.1e-3]);
        let truth = NeedleCurve { a, b, inliers: 0, s_range: [0.0, 0.0] };
        let mut rng = SplitMix64::new(7);
        let mut points: Vec<NeedlePoint> = (0..30)
            .map(|i| {
                let s = i as f64 * 46.9e-6;
                NeedlePoint { bscan: i, s, x: truth.x(s) + 2e-6 * rng.normal(), z: truth.z(s) + 2e-6 * rng.normal() }
            })
            .collect();
        // A stationary bright feature that is not the needle, in every B-scan.
        points.extend((0..30).map(|i| NeedlePoint { bscan: i, s: i as f64 * 46.9e-6, x: 0.15e-3, z: 0.3e-3 + 1e-6 * rng.normal() }));
        let fit = fit_needle_curve(&points[..45], &DeformedOptions::default()).unwrap();
        for s in [0.0, 0.7e-3, 1.4e-3, 2.0e-3] {
            let e = ((fit.x(s) - truth.x(s)).powi(2) + (fit.z(s) - truth.z(s)).powi(2)).sqrt();
            assert!(e < 10e-6, "s {s}: {e}");
        }
        assert_eq!(fit.inliers, 30);
    }

    #[test]
    fn iou_and_typed_errors() {
        assert!((iou(&[0.0, 0.0, 2.0, 2.0], &[1.0, 0.0, 3.0, 2.0]) - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(iou(&[0.0, 0.0, 1.0, 1.0], &[2.0, 2.0, 3.0, 3.0]), 0.0);
        let model = NeedleModel::builtin("41g").unwrap();
        let meta = VolumeMeta { distortion: None, scan_range: [3e-3, 3e-3, 2e-3], acquired_at: 0.0, acquisition_time: 0.0, ground_truth: None };
        let tiny = Volume { dims: [8, 4, 16], voxel_size: [1e-5; 3], data: vec![0; 8 * 4 * 16], meta: meta.clone() };
        assert!(matches!(detect_deformed(&tiny, &model, &DeformedOptions::default(), RoiDetector::Classical), Err(DeformedError::VolumeTooSmall { .. })));
        let blank = Volume { dims: [64, 8, 64], voxel_size: [3e-3 / 64.0, 3e-3 / 8.0, 2e-3 / 64.0], data: vec![0; 64 * 8 * 64], meta };
        assert!(matches!(detect_deformed(&blank, &model, &DeformedOptions::default(), RoiDetector::Classical), Err(DeformedError::TooFewPoints { .. })));
    }
}
