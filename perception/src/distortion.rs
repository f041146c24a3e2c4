//! Galvanometer distortion (thesis §4.3.1, Eq. 4.1) and its calibration from a flat glass slide.
//!
//! Model (frame O, metres). The two scan mirrors pivot about virtual centres above the volume
//! (towards the microscope, i.e. at negative z): M_x at (x_c, −z_xc) in the XZ plane and M_y at
//! (y_c, −z_yc) in the YZ plane. A raw voxel's lateral position encodes a scan angle, its depth a
//! path length from the pivot:
//!   θ = (x − x_c)/z_xc,  R_x = z_xc + z,   x' = R_x sin θ + x_c,  z* = R_x cos θ − z_xc,
//!   φ = (y − y_c)/z_yc,  R_y = z_yc + z*,  y' = R_y sin φ + y_c,  z' = R_y cos φ − z_yc,
//! which is Eq. 4.1 with R and the polar angles expressed in the raw coordinates. A flat surface
//! therefore appears in every B-scan as a shallow concave-up arc whose apex is at x_c, which is
//! what the calibration measures: the thesis's per-B-scan circles (averaged) initialise a joint
//! least-squares fit of Eq. 4.1 to every A-scan's sub-voxel surface depth ([`fit_pivots`]). One
//! scan cannot separate the slide's own form from the pivots; four scans in the reversal
//! orientations can ([`calibrate_distortion_reversal`]; numbers in BENCHMARKS.md).
//!
//! For a fixed raw A-scan (x, y) the map is affine in the raw depth z, so whole A-scans can be
//! corrected (and, by the test fixture, distorted) as straight rays.

use crate::geometry::fit_shallow_arc;
use crate::volume::{Distortion, Volume};
use nalgebra::Vector3;

/// Raw (distorted) position → true position, Eq. 4.1.
pub fn correct(d: &Distortion, raw: &Vector3<f64>) -> Vector3<f64> {
    let theta = (raw.x - d.x_c) / d.z_xc;
    let r_x = d.z_xc + raw.z;
    let x = r_x * theta.sin() + d.x_c;
    let z_star = r_x * theta.cos() - d.z_xc;
    let phi = (raw.y - d.y_c) / d.z_yc;
    let r_y = d.z_yc + z_star;
    Vector3::new(x, r_y * phi.sin() + d.y_c, r_y * phi.cos() - d.z_yc)
}

/// True position → raw (distorted) position: the exact inverse of [`correct`].
pub fn distort(d: &Distortion, true_p: &Vector3<f64>) -> Vector3<f64> {
    let r_y = ((true_p.y - d.y_c).powi(2) + (true_p.z + d.z_yc).powi(2)).sqrt();
    let phi = (true_p.y - d.y_c).atan2(true_p.z + d.z_yc);
    let y = d.y_c + d.z_yc * phi;
    let z_star = r_y - d.z_yc;
    let r_x = ((true_p.x - d.x_c).powi(2) + (z_star + d.z_xc).powi(2)).sqrt();
    let theta = (true_p.x - d.x_c).atan2(z_star + d.z_xc);
    Vector3::new(d.x_c + d.z_xc * theta, y, r_x - d.z_xc)
}

/// The true-space ray of raw A-scan (x, y): true(raw z = k·dz) = origin + k·step.
pub fn distort_column(d: &Distortion, x: f64, y: f64, dz: f64) -> (Vector3<f64>, Vector3<f64>) {
    let origin = correct(d, &Vector3::new(x, y, 0.0));
    let step = correct(d, &Vector3::new(x, y, dz)) - origin;
    (origin, step)
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CalibrationError {
    #[error("too few B-scans with a detectable slide surface ({found} of {needed} needed)")]
    TooFewProfiles { found: usize, needed: usize },
    #[error("the slide surface is not curved enough to locate the pivot (radius {radius_mm:.1} mm)")]
    Degenerate { radius_mm: f64 },
    #[error("the reversal scans differ in dimensions or voxel size")]
    MismatchedScans,
    #[error("unusable slide scan: {0}")]
    Unusable(String),
}

/// Pivot from the circle fitted to one raw profile of a flat surface: returns (lateral centre,
/// pivot distance). The raw profile is an arch (edges deeper), so the circle's centre lies ρ below
/// its apex at depth c; the model gives ρ = z_p²/(c + z_p).
fn pivot_from_circle(center: [f64; 2], radius: f64) -> (f64, f64) {
    let apex = center[1] - radius;
    let z_p = 0.5 * (radius + (radius * radius + 4.0 * radius * apex.max(0.0)).sqrt());
    (center[0], z_p)
}

/// Raw depth (m) of a flat true plane at depth `c` seen through the pivots `d`, at raw lateral
/// position (x, y): Eq. 4.1 solved for z with z' = c. Every A-scan is a straight ray (unit
/// direction (sin θ, cos θ sin φ, cos θ cos φ), raw depth = path length), so
/// z = [(c + z_yc)/cos φ − z_yc + z_xc]/cos θ − z_xc.
pub fn plane_raw_depth(d: &Distortion, c: f64, x: f64, y: f64) -> f64 {
    let theta = (x - d.x_c) / d.z_xc;
    let phi = (y - d.y_c) / d.z_yc;
    ((c + d.z_yc) / phi.cos() - d.z_yc + d.z_xc) / theta.cos() - d.z_xc
}

/// The joint least-squares fit of Eq. 4.1 to a flat slide's raw top surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PivotFit {
    pub distortion: Distortion,
    /// True depth of the slide plane (m).
    pub plane_depth: f64,
    /// RMS residual in raw depth over the inliers (m).
    pub rms: f64,
    pub inliers: usize,
}

/// Fit (x_c, z_xc, y_c, z_yc) and the plane depth c jointly to raw surface points (x, y, z) of
/// a flat surface (all B-scans at once) by Levenberg–Marquardt on the raw-depth residual
/// z − [`plane_raw_depth`], starting from `init`; points whose residual exceeds 4·(1.4826·MAD)
/// are dropped and the fit repeated (twice). The slide is assumed perpendicular to O.z: a tilt is
/// indistinguishable from a shift of x_c, y_c (to second order both move the apex of the arch).
pub fn fit_pivots(points: &[Vector3<f64>], init: &Distortion) -> Result<PivotFit, CalibrationError> {
    fit_pivots_multi(&[points], init)
}

/// [`fit_pivots`] over several scans of flat surfaces sharing the pivots, each with its own plane
/// depth (`PivotFit::plane_depth` is the first scan's).
pub fn fit_pivots_multi(scans: &[&[Vector3<f64>]], init: &Distortion) -> Result<PivotFit, CalibrationError> {
    fit_multi(scans, init, 2)
}

/// [`fit_pivots_multi`] with `trim_rounds` rounds of outlier rejection.
fn fit_multi(scans: &[&[Vector3<f64>]], init: &Distortion, trim_rounds: usize) -> Result<PivotFit, CalibrationError> {
    const NEEDED: usize = 50;
    let total: usize = scans.iter().map(|s| s.len()).sum();
    if scans.is_empty() || scans.iter().any(|s| s.len() < NEEDED) {
        return Err(CalibrationError::TooFewProfiles { found: scans.iter().map(|s| s.len()).min().unwrap_or(0), needed: NEEDED });
    }
    let n = 4 + scans.len();
    // Parameters in mm: [x_c, z_xc, y_c, z_yc, c_0, c_1, …].
    let to_d = |p: &[f64]| Distortion { x_c: p[0] * 1e-3, z_xc: p[1] * 1e-3, y_c: p[2] * 1e-3, z_yc: p[3] * 1e-3 };
    let mut p = vec![init.x_c * 1e3, init.z_xc * 1e3, init.y_c * 1e3, init.z_yc * 1e3];
    for scan in scans {
        let mut r: Vec<f64> = scan.iter().map(|q| q.z - plane_raw_depth(init, 0.0, q.x, q.y)).collect();
        p.push(median(&mut r) * 1e3);
    }
    let mut active: Vec<(usize, &Vector3<f64>)> = scans.iter().enumerate().flat_map(|(k, s)| s.iter().map(move |q| (k, q))).collect();
    // Residual in µm.
    let residual = |p: &[f64], k: usize, q: &Vector3<f64>| (q.z - plane_raw_depth(&to_d(p), p[4 + k] * 1e-3, q.x, q.y)) * 1e6;
    let cost = |p: &[f64], pts: &[(usize, &Vector3<f64>)]| pts.iter().map(|&(k, q)| residual(p, k, q).powi(2)).sum::<f64>();
    for round in 0..=trim_rounds {
        let mut lambda = 1e-3;
        let mut current = cost(&p, &active);
        for _ in 0..60 {
            let mut jtj = nalgebra::DMatrix::<f64>::zeros(n, n);
            let mut jtr = nalgebra::DVector::<f64>::zeros(n);
            let mut row = nalgebra::DVector::<f64>::zeros(n);
            for &(k, q) in &active {
                let r0 = residual(&p, k, q);
                row.fill(0.0);
                for j in (0..4).chain([4 + k]) {
                    let step = [1e-4, 1e-2, 1e-4, 1e-2].get(j).copied().unwrap_or(1e-5);
                    let (mut hi, mut lo) = (p.clone(), p.clone());
                    hi[j] += step;
                    lo[j] -= step;
                    row[j] = (residual(&hi, k, q) - residual(&lo, k, q)) / (2.0 * step);
                }
                jtj.ger(1.0, &row, &row, 1.0);
                jtr.axpy(r0, &row, 1.0);
            }
            let mut improved = false;
            for _ in 0..12 {
                let mut a = jtj.clone();
                for j in 0..n {
                    a[(j, j)] *= 1.0 + lambda;
                }
                let Some(delta) = a.lu().solve(&(-&jtr)) else {
                    lambda *= 10.0;
                    continue;
                };
                let trial: Vec<f64> = p.iter().zip(delta.iter()).map(|(v, d)| v + d).collect();
                if trial[1] <= 0.0 || trial[3] <= 0.0 {
                    lambda *= 10.0;
                    continue;
                }
                let c = cost(&trial, &active);
                if c < current {
                    let small = delta.iter().zip(&p).all(|(d, v)| d.abs() <= 1e-10 * v.abs().max(1.0));
                    p = trial;
                    current = c;
                    lambda = (lambda * 0.3).max(1e-9);
                    improved = !small;
                    break;
                }
                lambda *= 10.0;
            }
            if !improved {
                break;
            }
        }
        if round == trim_rounds {
            break;
        }
        let mut abs: Vec<f64> = active.iter().map(|&(k, q)| residual(&p, k, q).abs()).collect();
        let limit = 4.0 * 1.4826 * median(&mut abs).max(1e-6);
        let kept: Vec<(usize, &Vector3<f64>)> = active.iter().copied().filter(|&(k, q)| residual(&p, k, q).abs() <= limit).collect();
        if kept.len() < NEEDED || kept.len() == active.len() {
            break;
        }
        active = kept;
    }
    let d = to_d(&p);
    for z in [d.z_xc, d.z_yc] {
        if !(z.is_finite() && z > 0.0 && z < 100.0) {
            return Err(CalibrationError::Degenerate { radius_mm: z * 1e3 });
        }
    }
    let rms = (cost(&p, &active) / active.len() as f64).sqrt() * 1e-6;
    debug_assert!(active.len() <= total);
    Ok(PivotFit { distortion: d, plane_depth: p[4] * 1e-3, rms, inliers: active.len() })
}

/// Golden-section minimum of `f` on [lo, hi] after `iterations` reductions.
fn golden_min(mut lo: f64, mut hi: f64, iterations: usize, f: impl Fn(f64) -> f64) -> f64 {
    let r = (5f64.sqrt() - 1.0) / 2.0;
    let (mut a, mut b) = (hi - r * (hi - lo), lo + r * (hi - lo));
    let (mut fa, mut fb) = (f(a), f(b));
    for _ in 0..iterations {
        if fa < fb {
            hi = b;
            b = a;
            fb = fa;
            a = hi - r * (hi - lo);
            fa = f(a);
        } else {
            lo = a;
            a = b;
            fa = fb;
            b = lo + r * (hi - lo);
            fb = f(b);
        }
    }
    0.5 * (lo + hi)
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mid = v.len() / 2;
    v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    v[mid]
}

/// Axial profile of an interface line in the log-compressed image: the one-sided pulse
/// u·e^{1−u}, u = (z − t0)/w, in grey levels g(z) = a + b·(ln u + 1 − u). This is the line model
/// of the OCT simulator (SPEC §3); for a real engine the measured axial PSF replaces it. With
/// (b, w) fixed the fit has two unknowns (a, t0) per A-scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineProfile {
    /// Grey levels per unit of ln intensity (255/DR·10/ln 10 for a DR-dB log compression).
    pub b: f64,
    /// Rise length w in voxels.
    pub w: f64,
}

/// Samples of one A-scan's first bright line: from two voxels before the first voxel over
/// `threshold` to five after its first maximum, above (peak − 60). Saturated samples (255) stay:
/// the fit treats them as censored (the true value is ≥ 255).
/// (samples (voxel, grey), peak grey, index of the first maximum).
type LineSamples = (Vec<(f64, f64)>, f64, usize);

fn line_samples(column: &[u8], threshold: u8) -> Option<LineSamples> {
    let k = column.iter().position(|&v| v >= threshold)?;
    let n = column.len();
    let mut m = k;
    while m + 1 < n && column[m + 1] >= column[m] {
        m += 1;
    }
    let peak = column[m] as f64;
    let samples: Vec<(f64, f64)> =
        (k.saturating_sub(2)..(m + 6).min(n)).filter(|&i| column[i] as f64 > peak - 60.0).map(|i| (i as f64, column[i] as f64)).collect();
    (samples.len() >= 4).then_some((samples, peak, m))
}

fn line_model(p: &[f64; 4], z: f64) -> f64 {
    // p = [a, t0, b, w]; below the rising edge the model continues linearly (steeply) so the
    // fit stays differentiable.
    const U0: f64 = 1e-3;
    let u = (z - p[1]) / p[3];
    if u <= U0 {
        p[0] + p[2] * (U0.ln() + 1.0 - U0) - p[2] * (1.0 / U0 - 1.0) * (U0 - u)
    } else {
        p[0] + p[2] * (u.ln() + 1.0 - u)
    }
}

/// Levenberg–Marquardt on the samples over the parameters flagged in `free`.
/// A saturated sample is censored: it only costs when the model is below 255. Dropping
/// saturated samples instead biases the edge (the slide's top line peaks at the top of the grey
/// range, and speckle decides which samples clip), which moved z_yc by ≈ 1 % on a flat slide.
fn line_residual(p: &[f64; 4], z: f64, g: f64) -> f64 {
    let m = line_model(p, z);
    if g >= 255.0 {
        (255.0 - m).max(0.0)
    } else {
        g - m
    }
}

fn fit_line(samples: &[(f64, f64)], mut p: [f64; 4], free: [bool; 4]) -> [f64; 4] {
    let cost = |p: &[f64; 4]| samples.iter().map(|&(z, g)| line_residual(p, z, g).powi(2)).sum::<f64>();
    let mut current = cost(&p);
    let mut lambda = 1e-2;
    for _ in 0..40 {
        let mut jtj = nalgebra::Matrix4::<f64>::zeros();
        let mut jtr = nalgebra::Vector4::<f64>::zeros();
        for &(z, g) in samples {
            let r = line_residual(&p, z, g);
            let mut row = nalgebra::Vector4::<f64>::zeros();
            for k in (0..4).filter(|&k| free[k]) {
                let (mut hi, mut lo) = (p, p);
                hi[k] += 1e-5;
                lo[k] -= 1e-5;
                // d(model)/dp, sign matched to r = g − model (zero where censored and met).
                row[k] = -(line_residual(&hi, z, g) - line_residual(&lo, z, g)) / 2e-5;
            }
            jtj += row * row.transpose();
            jtr += row * r;
        }
        let mut improved = false;
        for _ in 0..8 {
            let mut a = jtj;
            for k in 0..4 {
                a[(k, k)] = if free[k] { a[(k, k)] * (1.0 + lambda) + 1e-9 } else { 1.0 };
            }
            if let Some(d) = a.lu().solve(&jtr) {
                let trial = [p[0] + d[0], p[1] + d[1], (p[2] + d[2]).max(1.0), (p[3] + d[3]).clamp(0.2, 5.0)];
                let c = cost(&trial);
                if c < current {
                    let small = d.iter().all(|v| v.abs() < 1e-7);
                    p = trial;
                    current = c;
                    lambda *= 0.3;
                    improved = !small;
                    break;
                }
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    p
}

/// Sub-voxel depth t0 (voxels) of the rising edge of the first bright line of an A-scan, by
/// fitting [`LineProfile`] with `profile` fixed (or free when `None`, returning the fitted one).
pub fn line_edge(column: &[u8], threshold: u8, profile: Option<LineProfile>) -> Option<(f64, LineProfile)> {
    let (samples, peak, m) = line_samples(column, threshold)?;
    let (b, w, free) = match profile {
        Some(lp) => (lp.b, lp.w, [true, true, false, false]),
        None => (255.0 / 50.0 * 10.0 / std::f64::consts::LN_10, 1.0, [true; 4]),
    };
    let p = fit_line(&samples, [peak, m as f64 - w, b, w], free);
    let ok = p.iter().all(|v| v.is_finite()) && (p[1] - m as f64).abs() < 4.0;
    ok.then_some((p[1], LineProfile { b: p[2], w: p[3] }))
}

/// Sub-voxel depth of the first bright crossing along an A-scan (half-way between the vitreous
/// level and the surface peak), in voxels.
fn surface_crossing(column: &[u8], threshold: u8) -> Option<f64> {
    let k = column.iter().position(|&v| v >= threshold)?;
    let peak = column[k..column.len().min(k + 6)].iter().copied().max().unwrap_or(threshold) as f64;
    let floor = column[..k].iter().rev().take(8).map(|&v| v as f64).sum::<f64>() / (k.clamp(1, 8)) as f64;
    let half = 0.5 * (peak + floor);
    // Walk back/forward to the half-maximum crossing and interpolate linearly.
    let mut j = k;
    while j > 0 && column[j] as f64 > half {
        j -= 1;
    }
    while j + 1 < column.len() && (column[j + 1] as f64) < half {
        j += 1;
    }
    let (a, b) = (column[j] as f64, column.get(j + 1).copied().unwrap_or(column[j]) as f64);
    let frac = if (b - a).abs() > 1e-9 { ((half - a) / (b - a)).clamp(0.0, 1.0) } else { 0.0 };
    Some(j as f64 + frac)
}

/// The slide's raw top surface, one point per A-scan (x, y, sub-voxel depth; m). The line
/// profile (b, w) is estimated first as the median over ~600 A-scans of a free fit, then
/// every A-scan is fitted with it fixed: sub-voxel edges without the phase bias of a
/// half-maximum or parabolic peak (which moved z_yc by 1–3 % on a noiseless slide, see
/// BENCHMARKS.md). Where the line model does not describe the image (fewer than half of the
/// sampled A-scans fit it within 6 grey levels RMS) the half-maximum crossing is used.
pub fn detect_slide_surface(volume: &Volume) -> Vec<Vector3<f64>> {
    let [nx, ny, nz] = volume.dims;
    let [sx, sy, sz] = volume.voxel_size;
    let max = volume.data.iter().copied().max().unwrap_or(0);
    if max < 100 {
        return Vec::new();
    }
    let threshold = ((max as u16 + 40) / 2).min(255) as u8;
    let column = |x: usize, y: usize| {
        let start = volume.index(x, y, 0);
        &volume.data[start..start + nz]
    };
    // The shared profile: minimise the summed residual of the per-A-scan (a, t0) fits over
    // (b, w) on ~600 A-scans (alternating golden-section searches). Per-A-scan free fits and
    // their medians are biased by speckle (b ≈ 12 instead of 22 grey levels), which biased z_yc.
    let subset: Vec<Vec<(f64, f64)>> =
        (0..nx * ny).step_by((nx * ny / 600).max(1)).filter_map(|i| line_samples(column(i % nx, i / nx), threshold)).map(|(samples, _, _)| samples).collect();
    if subset.is_empty() {
        return Vec::new();
    }
    let total = |lp: LineProfile| -> f64 {
        subset
            .iter()
            .map(|samples| {
                let (m, peak) = samples.iter().fold((0.0, f64::NEG_INFINITY), |acc, &(z, g)| if g > acc.1 { (z, g) } else { acc });
                let p = fit_line(samples, [peak, m - lp.w, lp.b, lp.w], [true, true, false, false]);
                samples.iter().map(|&(z, g)| line_residual(&p, z, g).powi(2)).sum::<f64>()
            })
            .sum()
    };
    let mut profile = LineProfile { b: 255.0 / 50.0 * 10.0 / std::f64::consts::LN_10, w: 1.0 };
    for _ in 0..2 {
        profile.w = golden_min(0.3, 2.5, 20, |w| total(LineProfile { w, ..profile }));
        profile.b = golden_min(4.0, 60.0, 20, |b| total(LineProfile { b, ..profile }));
    }
    // Does the line model describe this image? (Not, e.g., a hard-edged plateau.) If fewer than
    // half of the sampled A-scans fit it to 6 grey levels RMS, use the half-maximum crossing.
    let fits_model = subset
        .iter()
        .filter(|samples| {
            let (m, peak) = samples.iter().fold((0.0, f64::NEG_INFINITY), |acc, &(z, g)| if g > acc.1 { (z, g) } else { acc });
            let p = fit_line(samples, [peak, m - profile.w, profile.b, profile.w], [true, true, false, false]);
            let ss = samples.iter().map(|&(z, g)| line_residual(&p, z, g).powi(2)).sum::<f64>();
            (ss / samples.len() as f64).sqrt() <= 6.0
        })
        .count();
    let model_ok = 2 * fits_model >= subset.len();
    let mut out = Vec::with_capacity(nx * ny);
    for y in 0..ny {
        for x in 0..nx {
            let edge = if model_ok { line_edge(column(x, y), threshold, Some(profile)).map(|e| e.0) } else { surface_crossing(column(x, y), threshold) };
            if let Some(t0) = edge {
                out.push(Vector3::new(x as f64 * sx, y as f64 * sy, t0 * sz));
            }
        }
    }
    out
}

/// Per-B-scan circle fits (the thesis's procedure, §4.3.1): in every B-scan fit a circle to the
/// raw surface, average the centres → (x_c, z_xc); then along Y on the X-corrected depths z* →
/// (y_c, z_yc). `depth` is the raw surface depth per A-scan (NaN where none), row-major in x.
fn circle_pivots(depth: &[f64], dims: [usize; 3], voxel: [f64; 3]) -> Result<Distortion, CalibrationError> {
    let [nx, ny, _] = dims;
    let [sx, sy, _] = voxel;
    let needed = 3;
    let mut x_fits = Vec::new();
    for y in 0..ny {
        let pts: Vec<[f64; 2]> = (0..nx)
            .filter_map(|x| {
                let d = depth[y * nx + x];
                d.is_finite().then_some([x as f64 * sx, d])
            })
            .collect();
        if pts.len() >= nx / 2 {
            if let Some((c, r)) = fit_shallow_arc(&pts) {
                x_fits.push(pivot_from_circle(c, r));
            }
        }
    }
    if x_fits.len() < needed {
        return Err(CalibrationError::TooFewProfiles { found: x_fits.len(), needed });
    }
    let x_c = x_fits.iter().map(|f| f.0).sum::<f64>() / x_fits.len() as f64;
    let z_xc = x_fits.iter().map(|f| f.1).sum::<f64>() / x_fits.len() as f64;
    if !(z_xc.is_finite() && z_xc > 0.0 && z_xc < 100.0) {
        return Err(CalibrationError::Degenerate { radius_mm: z_xc * 1e3 });
    }
    let mut y_fits = Vec::new();
    for x in 0..nx {
        let pts: Vec<[f64; 2]> = (0..ny)
            .filter_map(|y| {
                let d = depth[y * nx + x];
                if !d.is_finite() {
                    return None;
                }
                let theta = (x as f64 * sx - x_c) / z_xc;
                let z_star = (z_xc + d) * theta.cos() - z_xc;
                Some([y as f64 * sy, z_star])
            })
            .collect();
        if pts.len() >= ny / 2 {
            if let Some((c, r)) = fit_shallow_arc(&pts) {
                y_fits.push(pivot_from_circle(c, r));
            }
        }
    }
    if y_fits.len() < needed {
        return Err(CalibrationError::TooFewProfiles { found: y_fits.len(), needed });
    }
    let y_c = y_fits.iter().map(|f| f.0).sum::<f64>() / y_fits.len() as f64;
    let z_yc = y_fits.iter().map(|f| f.1).sum::<f64>() / y_fits.len() as f64;
    if !(z_yc.is_finite() && z_yc > 0.0 && z_yc < 100.0) {
        return Err(CalibrationError::Degenerate { radius_mm: z_yc * 1e3 });
    }
    Ok(Distortion { x_c, z_xc, y_c, z_yc })
}

/// Raw surface depth grid (NaN where none) from detected points on the volume's lateral grid.
fn depth_grid(points: &[Vector3<f64>], dims: [usize; 3], voxel: [f64; 3]) -> Vec<f64> {
    let [nx, ny, _] = dims;
    let mut depth = vec![f64::NAN; nx * ny];
    for p in points {
        let (ix, iy) = ((p.x / voxel[0]).round() as usize, (p.y / voxel[1]).round() as usize);
        if ix < nx && iy < ny {
            depth[iy * nx + ix] = p.z;
        }
    }
    depth
}

/// Calibrate the galvanometer pivots from one raw scan of a flat glass slide (§4.3.1, Eq. 4.1):
/// detect the top surface per A-scan with a sub-voxel line fit ([`detect_slide_surface`]),
/// initialise with the thesis's per-B-scan circle fits, then fit Eq. 4.1 jointly to all A-scans
/// ([`fit_pivots`]).
///
/// Accuracy limit: the slide's own form error enters one-to-one. The Y mirror's sag over a 3 mm
/// field is only Δy²/(2·z_yc) ≈ 2.6 µm, so a slide bow of 26 nm over the field moves z_yc by 1 %;
/// a ±3 µm slide gives 3–38 % in y_c or z_yc (BENCHMARKS.md). Use [`calibrate_distortion_reversal`] with
/// such a slide.
pub fn calibrate_distortion(volume: &Volume) -> Result<Distortion, CalibrationError> {
    if let Some(reason) = crate::slide_scan::unusable_slide_scan(volume) {
        return Err(CalibrationError::Unusable(reason));
    }
    let points = detect_slide_surface(volume);
    if points.len() < 50 {
        return Err(CalibrationError::TooFewProfiles { found: 0, needed: 3 });
    }
    let init = circle_pivots(&depth_grid(&points, volume.dims, volume.voxel_size), volume.dims, volume.voxel_size)?;
    Ok(fit_pivots(&points, &init)?.distortion)
}

/// Calibrate from four scans of the same slide in the four reversal orientations, in this order:
/// as placed; turned 180° about O.z; turned over about the O.y axis (x mirrored, face down); turned
/// over about the O.x axis (y mirrored, face down), each centred on the field. A surface term
/// xⁱyʲ of the slide's form appears with signs +1, (−1)^(i+j), −(−1)^i, −(−1)^j in the four scans
/// (a turned-over plate of uniform thickness shows its form inverted), so the average of the
/// four raw depth maps keeps only the terms with i and j both odd (twist xy, x³y, …), which are
/// orthogonal on the centred grid to everything Eq. 4.1 produces, while the distortion's
/// signature is the same in all four. The circle fits on the averaged map initialise a joint
/// fit of Eq. 4.1 to all four scans ([`fit_pivots_multi`]: shared pivots, one plane depth each;
/// on a common set of A-scans its normal equations see exactly the averaged map), which is
/// refitted on the A-scans that are inliers in all four scans. This is the
/// classical reversal technique of flatness metrology; it cancels the slide's bending, not a
/// thickness variation between its two faces (half of which remains).
pub fn calibrate_distortion_reversal(volumes: &[Volume]) -> Result<Distortion, CalibrationError> {
    if volumes.len() != 4 {
        return Err(CalibrationError::TooFewProfiles { found: volumes.len(), needed: 4 });
    }
    let (dims, voxel) = (volumes[0].dims, volumes[0].voxel_size);
    if volumes.iter().any(|v| v.dims != dims || v.voxel_size != voxel) {
        return Err(CalibrationError::MismatchedScans);
    }
    for (i, volume) in volumes.iter().enumerate() {
        if let Some(reason) = crate::slide_scan::unusable_slide_scan(volume) {
            return Err(CalibrationError::Unusable(format!("scan {}: {reason}", i + 1)));
        }
    }
    let scans: Vec<Vec<Vector3<f64>>> = volumes.iter().map(detect_slide_surface).collect();
    let grids: Vec<Vec<f64>> = scans.iter().map(|s| depth_grid(s, dims, voxel)).collect();
    let mean: Vec<f64> = (0..grids[0].len()).map(|i| grids.iter().map(|g| g[i]).sum::<f64>() / 4.0).collect();
    let init = circle_pivots(&mean, dims, voxel)?;
    let refs: Vec<&[Vector3<f64>]> = scans.iter().map(|s| s.as_slice()).collect();
    let first = fit_pivots_multi(&refs, &init)?.distortion;
    // Balance: keep only the A-scans that are present and inliers (4·1.4826·MAD about the scan's
    // median residual) in all four scans, so the form cancels point by point; refit untrimmed.
    let [nx, ny, _] = dims;
    let mut good = vec![0u8; nx * ny];
    for scan in &scans {
        let mut r: Vec<f64> = scan.iter().map(|q| q.z - plane_raw_depth(&first, 0.0, q.x, q.y)).collect();
        let centre = median(&mut r.clone());
        let mut abs: Vec<f64> = r.iter().map(|v| (v - centre).abs()).collect();
        let limit = 4.0 * 1.4826 * median(&mut abs);
        for (q, v) in scan.iter().zip(r.iter_mut()) {
            let (ix, iy) = ((q.x / voxel[0]).round() as usize, (q.y / voxel[1]).round() as usize);
            if ix < nx && iy < ny && (*v - centre).abs() <= limit {
                good[iy * nx + ix] += 1;
            }
        }
    }
    let balanced: Vec<Vec<Vector3<f64>>> = scans
        .iter()
        .map(|scan| {
            scan.iter()
                .copied()
                .filter(|q| {
                    let (ix, iy) = ((q.x / voxel[0]).round() as usize, (q.y / voxel[1]).round() as usize);
                    ix < nx && iy < ny && good[iy * nx + ix] == 4
                })
                .collect()
        })
        .collect();
    let refs: Vec<&[Vector3<f64>]> = balanced.iter().map(|s| s.as_slice()).collect();
    Ok(fit_multi(&refs, &first, 0)?.distortion)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{Background, Scene};

    #[test]
    fn correct_and_distort_are_inverse() {
        let d = Distortion::THESIS;
        for p in [Vector3::new(0.0, 0.0, 0.0), Vector3::new(3e-3, 1e-3, 2e-3), Vector3::new(0.2e-3, 2.9e-3, 0.7e-3)] {
            let back = correct(&d, &distort(&d, &p));
            assert!((back - p).norm() < 1e-12, "{p} {back}");
        }
        // A flat true surface appears deeper at the edges of the field (concave-up arc).
        let centre = distort(&d, &Vector3::new(d.x_c, d.y_c, 1e-3));
        let edge = distort(&d, &Vector3::new(0.0, d.y_c, 1e-3));
        assert!(edge.z - centre.z > 5e-6, "{}", edge.z - centre.z);
    }

    #[test]
    fn calibrate_from_flat_slide_recovers_pivots() {
        let scene = Scene {
            background: Background::FlatSlide { depth: 0.8e-3 },
            needle: None,
            distortion: Some(Distortion::THESIS),
            ..Scene::needle_above_retina([256, 64, 1024], 11)
        };
        let (volume, _) = scene.render();
        let d = calibrate_distortion(&volume).unwrap();
        let t = Distortion::THESIS;
        assert!((d.x_c - t.x_c).abs() < 0.1e-3, "{d:?}");
        assert!((d.z_xc / t.z_xc - 1.0).abs() < 0.15, "{d:?}");
        assert!((d.y_c - t.y_c).abs() < 0.3e-3, "{d:?}");
        assert!((d.z_yc / t.z_yc - 1.0).abs() < 0.4, "{d:?}");
        // What matters: correcting with the calibration flattens the slide to within a few µm.
        let mut worst: f64 = 0.0;
        for (x, y) in [(0.1e-3, 0.1e-3), (2.9e-3, 2.9e-3), (1.5e-3, 1.5e-3), (0.1e-3, 2.9e-3)] {
            let raw = distort(&t, &Vector3::new(x, y, 0.8e-3));
            worst = worst.max((correct(&d, &raw).z - 0.8e-3).abs());
        }
        assert!(worst < 3e-6, "{worst}");
    }

    #[test]
    fn blank_volume_gives_typed_error() {
        let scene = Scene { background: Background::Empty, needle: None, ..Scene::needle_above_retina([64, 16, 128], 1) };
        let (volume, _) = scene.render();
        assert!(calibrate_distortion(&volume).is_err());
    }
}
