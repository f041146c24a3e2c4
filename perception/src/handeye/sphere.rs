//! The marker-based reference of §4.4: a RANSAC sphere fit to the visible half of the steel ball
//! on the tip, whose centre stands in for the tip.

use super::HandEyeError;
use crate::geometry::SplitMix64;
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

/// A fitted sphere (the marker ball of §4.4).
#[derive(Debug, Clone, PartialEq)]
pub struct Sphere {
    pub centre: Vector3<f64>,
    pub radius: f64,
    /// Indices of the inliers of the final model.
    pub inliers: Vec<usize>,
    /// RMS radial distance of the inliers (m).
    pub rms: f64,
}

/// Sphere through 4 points: x² + y² + z² + D x + E y + F z + G = 0.
fn sphere_through(p: [&Vector3<f64>; 4]) -> Option<(Vector3<f64>, f64)> {
    let o = *p[0];
    // Relative to p0 for conditioning: 2 (p_i − p0)·c' = |p_i − p0|², c = c' + p0.
    let mut m = Matrix3::zeros();
    let mut rhs = Vector3::zeros();
    for i in 0..3 {
        let d = p[i + 1] - o;
        m.set_row(i, &(2.0 * d).transpose());
        rhs[i] = d.norm_squared();
    }
    let c = m.lu().solve(&rhs)?;
    let r = c.norm();
    (r.is_finite()).then_some((c + o, r))
}

/// Geometric least-squares refinement (Gauss–Newton on r_i = |p_i − c| − ρ).
fn refine_sphere(points: &[Vector3<f64>], idx: &[usize], mut c: Vector3<f64>, mut rho: f64) -> (Vector3<f64>, f64) {
    for _ in 0..20 {
        let mut jtj = Matrix4::<f64>::zeros();
        let mut jtr = Vector4::<f64>::zeros();
        for &i in idx {
            let d = points[i] - c;
            let dist = d.norm();
            if dist < 1e-15 {
                continue;
            }
            let g = -d / dist;
            let j = Vector4::new(g.x, g.y, g.z, -1.0);
            let res = dist - rho;
            jtj += j * j.transpose();
            jtr += j * res;
        }
        let Some(step) = jtj.lu().solve(&(-jtr)) else { break };
        c += Vector3::new(step[0], step[1], step[2]);
        rho += step[3];
        if step.norm() < 1e-12 {
            break;
        }
    }
    (c, rho)
}

/// RANSAC sphere fit (the marker-based reference, thesis §4.4, Fig. 4.7): sample 4 points,
/// keep candidates whose radius is within 20 % of `radius_hint` (ignored when ≤ 0), count the
/// points within `threshold` of the surface, refine the best model by geometric least squares
/// on its inliers. Deterministic in `seed`.
pub fn fit_sphere_ransac(points: &[Vector3<f64>], radius_hint: f64, threshold: f64, seed: u64) -> Result<Sphere, HandEyeError> {
    if points.len() < 4 {
        return Err(HandEyeError::TooFewPoints { found: points.len(), needed: 4 });
    }
    if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(HandEyeError::NonFinite { index: i });
    }
    if !(threshold.is_finite() && threshold > 0.0) {
        return Err(HandEyeError::Degenerate { reason: format!("RANSAC threshold {threshold} must be positive") });
    }
    let mut rng = SplitMix64::new(seed);
    let n = points.len();
    let iterations = 400;
    let mut best: Option<(usize, Vector3<f64>, f64)> = None;
    for _ in 0..iterations {
        let pick = [rng.index(n), rng.index(n), rng.index(n), rng.index(n)];
        if (0..4).any(|i| (i + 1..4).any(|j| pick[i] == pick[j])) {
            continue;
        }
        let Some((c, r)) = sphere_through(pick.map(|i| &points[i])) else { continue };
        if radius_hint > 0.0 && (r - radius_hint).abs() > 0.2 * radius_hint {
            continue;
        }
        let count = points.iter().filter(|p| ((*p - c).norm() - r).abs() <= threshold).count();
        if best.is_none_or(|(bc, _, _)| count > bc) {
            best = Some((count, c, r));
        }
    }
    let Some((count, c, r)) = best else {
        return Err(HandEyeError::Degenerate { reason: "no sphere of the expected radius through the points".into() });
    };
    if count < 4 {
        return Err(HandEyeError::Degenerate { reason: format!("only {count} points on the best sphere") });
    }
    let mut inliers: Vec<usize> = (0..n).filter(|&i| ((points[i] - c).norm() - r).abs() <= threshold).collect();
    let (mut c, mut r) = refine_sphere(points, &inliers, c, r);
    // One re-selection of inliers around the refined model.
    let again: Vec<usize> = (0..n).filter(|&i| ((points[i] - c).norm() - r).abs() <= threshold).collect();
    if again.len() >= 4 {
        inliers = again;
        (c, r) = refine_sphere(points, &inliers, c, r);
    }
    if !(c.iter().all(|v| v.is_finite()) && r.is_finite() && r > 0.0) {
        return Err(HandEyeError::Degenerate { reason: "sphere refinement diverged".into() });
    }
    let rms = (inliers.iter().map(|&i| ((points[i] - c).norm() - r).powi(2)).sum::<f64>() / inliers.len() as f64).sqrt();
    Ok(Sphere { centre: c, radius: r, inliers, rms })
}
