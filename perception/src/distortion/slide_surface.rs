//! The slide's raw top surface, one sub-voxel depth per A-scan, from a fit of the line profile
//! of an interface (or, where that model does not fit the image, the half-maximum crossing).

use crate::volume::Volume;
use nalgebra::Vector3;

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
