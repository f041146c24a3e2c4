//! The pivots of Eq. 4.1 from a flat slide's raw surface: the thesis's per-B-scan circle fits,
//! and the joint least-squares fit to every A-scan that they initialise.

use super::{plane_raw_depth, CalibrationError};
use crate::geometry::fit_shallow_arc;
use crate::stats::upper_median_in_place;
use crate::volume::Distortion;
use nalgebra::Vector3;

/// Pivot from the circle fitted to one raw profile of a flat surface: returns (lateral centre,
/// pivot distance). The raw profile is an arch (edges deeper), so the circle's centre lies ρ below
/// its apex at depth c; the model gives ρ = z_p²/(c + z_p).
fn pivot_from_circle(center: [f64; 2], radius: f64) -> (f64, f64) {
    let apex = center[1] - radius;
    let z_p = 0.5 * (radius + (radius * radius + 4.0 * radius * apex.max(0.0)).sqrt());
    (center[0], z_p)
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
pub(super) fn fit_multi(scans: &[&[Vector3<f64>]], init: &Distortion, trim_rounds: usize) -> Result<PivotFit, CalibrationError> {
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
        p.push(upper_median_in_place(&mut r).unwrap_or(f64::NAN) * 1e3);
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
        let limit = 4.0 * 1.4826 * upper_median_in_place(&mut abs).unwrap_or(f64::NAN).max(1e-6);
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

/// Per-B-scan circle fits (the thesis's procedure, §4.3.1): in every B-scan fit a circle to the
/// raw surface, average the centres → (x_c, z_xc); then along Y on the X-corrected depths z* →
/// (y_c, z_yc). `depth` is the raw surface depth per A-scan (NaN where none), row-major in x.
pub(super) fn circle_pivots(depth: &[f64], dims: [usize; 3], voxel: [f64; 3]) -> Result<Distortion, CalibrationError> {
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
