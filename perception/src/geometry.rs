//! Small geometric estimators shared by the stages: a seeded PRNG (so every RANSAC is
//! deterministic), the Halíř–Flusser direct ellipse fit (§3.3.1), an algebraic circle fit (§4.3.1),
//! principal-axis line and plane fits, RANSAC lines and planes, and a tiny Levenberg–Marquardt
//! solver (Eq. 3.7, 3.11).

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

/// SplitMix64: tiny, fast and reproducible on every platform — RANSAC and the synthetic fixture
/// must give the same answer for the same seed (determinism is a test requirement).
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
    /// Uniform index in [0, n).
    #[inline]
    pub fn index(&mut self, n: usize) -> usize {
        ((self.next_u64() >> 32) as usize * n) >> 32
    }
    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// An ellipse in a plane: centre, semi-axes (major ≥ minor) and the major axis angle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ellipse {
    pub center: [f64; 2],
    pub semi_major: f64,
    pub semi_minor: f64,
    pub angle: f64,
}

/// Direct least-squares ellipse fit (Fitzgibbon 1999, numerically stable form of Halíř & Flusser
/// 1998). The thesis fits an ellipse to the topmost contour of each B-scan to recognise the
/// needle's half-ellipse cross-section (§3.3.1). Returns None when the points do not determine an
/// ellipse (fewer than 6 points, degenerate, or the best conic is not an ellipse).
pub fn fit_ellipse(points: &[[f64; 2]]) -> Option<Ellipse> {
    if points.len() < 6 {
        return None;
    }
    // Normalise for conditioning: centre and scale to unit RMS radius.
    let n = points.len() as f64;
    let (mx, my) = points.iter().fold((0.0, 0.0), |a, p| (a.0 + p[0], a.1 + p[1]));
    let (mx, my) = (mx / n, my / n);
    let scale = (points.iter().map(|p| (p[0] - mx).powi(2) + (p[1] - my).powi(2)).sum::<f64>() / n).sqrt();
    if !scale.is_finite() || scale <= 0.0 {
        return None;
    }
    let mut s1 = Matrix3::<f64>::zeros();
    let mut s2 = Matrix3::<f64>::zeros();
    let mut s3 = Matrix3::<f64>::zeros();
    for p in points {
        let x = (p[0] - mx) / scale;
        let y = (p[1] - my) / scale;
        let d1 = Vector3::new(x * x, x * y, y * y);
        let d2 = Vector3::new(x, y, 1.0);
        s1 += d1 * d1.transpose();
        s2 += d1 * d2.transpose();
        s3 += d2 * d2.transpose();
    }
    let s3_inv = s3.try_inverse()?;
    let t = -s3_inv * s2.transpose();
    let m = s1 + s2 * t;
    // Premultiply by C1⁻¹ (the constraint matrix 4ac − b² = 1).
    let mm = Matrix3::from_rows(&[(m.row(2) / 2.0), -m.row(1), (m.row(0) / 2.0)]);
    let eig = mm.eigenvalues()?;
    let mut best: Option<Vector3<f64>> = None;
    for k in 0..3 {
        let a = mm - Matrix3::identity() * eig[k];
        let rows = [a.row(0).transpose(), a.row(1).transpose(), a.row(2).transpose()];
        let candidates = [rows[0].cross(&rows[1]), rows[0].cross(&rows[2]), rows[1].cross(&rows[2])];
        let v = candidates.iter().max_by(|p, q| p.norm_squared().total_cmp(&q.norm_squared()))?;
        if v.norm_squared() < 1e-300 {
            continue;
        }
        let cond = 4.0 * v[0] * v[2] - v[1] * v[1];
        if cond > 0.0 {
            best = Some(*v);
        }
    }
    let a1 = best?;
    let a2 = t * a1;
    let (a, b, c, d, e, f) = (a1[0], a1[1], a1[2], a2[0], a2[1], a2[2]);
    let den = b * b - 4.0 * a * c;
    if den.abs() < 1e-300 {
        return None;
    }
    let x0 = (2.0 * c * d - b * e) / den;
    let y0 = (2.0 * a * e - b * d) / den;
    let f0 = a * x0 * x0 + b * x0 * y0 + c * y0 * y0 + d * x0 + e * y0 + f;
    let q = nalgebra::Matrix2::new(a, b / 2.0, b / 2.0, c);
    let se = q.symmetric_eigen();
    let (l1, l2) = (se.eigenvalues[0], se.eigenvalues[1]);
    let r1 = -f0 / l1;
    let r2 = -f0 / l2;
    if !(r1 > 0.0 && r2 > 0.0) {
        return None;
    }
    let (ax1, ax2) = (r1.sqrt() * scale, r2.sqrt() * scale);
    let (major, minor, major_vec) = if ax1 >= ax2 { (ax1, ax2, se.eigenvectors.column(0)) } else { (ax2, ax1, se.eigenvectors.column(1)) };
    let ellipse = Ellipse { center: [x0 * scale + mx, y0 * scale + my], semi_major: major, semi_minor: minor, angle: major_vec[1].atan2(major_vec[0]) };
    if ellipse.center.iter().all(|v| v.is_finite()) && major.is_finite() {
        Some(ellipse)
    } else {
        None
    }
}

/// Algebraic (Kåsa) circle fit on centred data: centre and radius. Used on the flat-slide top
/// surface per B-scan to find the galvanometer pivots (§4.3.1).
pub fn fit_circle(points: &[[f64; 2]]) -> Option<([f64; 2], f64)> {
    if points.len() < 3 {
        return None;
    }
    let n = points.len() as f64;
    let (mx, my) = points.iter().fold((0.0, 0.0), |a, p| (a.0 + p[0], a.1 + p[1]));
    let (mx, my) = (mx / n, my / n);
    let mut ata = Matrix3::<f64>::zeros();
    let mut atb = Vector3::<f64>::zeros();
    for p in points {
        let (x, y) = (p[0] - mx, p[1] - my);
        let row = Vector3::new(x, y, 1.0);
        let rhs = -(x * x + y * y);
        ata += row * row.transpose();
        atb += row * rhs;
    }
    let sol = ata.lu().solve(&atb)?;
    let (cx, cy) = (-sol[0] / 2.0, -sol[1] / 2.0);
    let r2 = cx * cx + cy * cy - sol[2];
    if r2.is_nan() || r2 <= 0.0 {
        return None;
    }
    Some(([cx + mx, cy + my], r2.sqrt()))
}

/// Circle through a shallow arc z(x) (sag ≪ chord, e.g. a flat slide seen through the scan
/// pivots: 7 µm over 3 mm): the osculating circle at the vertex of the least-squares parabola
/// z = a + b x + c x². Unlike the algebraic circle fit, it is unbiased for noise in z only.
/// Returns (centre, radius); the centre is on the concave side.
pub fn fit_shallow_arc(points: &[[f64; 2]]) -> Option<([f64; 2], f64)> {
    if points.len() < 3 {
        return None;
    }
    let n = points.len() as f64;
    let mx = points.iter().map(|p| p[0]).sum::<f64>() / n;
    let mut ata = Matrix3::<f64>::zeros();
    let mut atb = Vector3::<f64>::zeros();
    for p in points {
        let x = p[0] - mx;
        let row = Vector3::new(1.0, x, x * x);
        ata += row * row.transpose();
        atb += row * p[1];
    }
    let s = ata.lu().solve(&atb)?;
    let (a, b, c) = (s[0], s[1], s[2]);
    if c.abs() < 1e-300 {
        return None;
    }
    let xv = -b / (2.0 * c);
    let zv = a + b * xv + c * xv * xv;
    let radius = 1.0 / (2.0 * c.abs());
    Some(([xv + mx, zv + radius * c.signum()], radius))
}

/// A 3-D line through `point` with unit `direction`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Line3 {
    pub point: Vector3<f64>,
    pub direction: Vector3<f64>,
}

impl Line3 {
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        (p - self.point).cross(&self.direction).norm()
    }
    /// Orthogonal projection of `p` on the line (Eq. 3.5).
    pub fn project(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.point + self.direction * (p - self.point).dot(&self.direction)
    }
}

/// A plane n·p = offset with unit normal n.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub offset: f64,
}

impl Plane {
    pub fn signed_distance(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p) - self.offset
    }
}

fn centroid_and_covariance(points: &[Vector3<f64>]) -> (Vector3<f64>, Matrix3<f64>) {
    let n = points.len().max(1) as f64;
    let c = points.iter().fold(Vector3::zeros(), |a, p| a + p) / n;
    let cov = points.iter().fold(Matrix3::zeros(), |a, p| {
        let d = p - c;
        a + d * d.transpose()
    }) / n;
    (c, cov)
}

/// Total-least-squares line (principal axis).
pub fn fit_line(points: &[Vector3<f64>]) -> Option<Line3> {
    if points.len() < 2 {
        return None;
    }
    let (c, cov) = centroid_and_covariance(points);
    let se = cov.symmetric_eigen();
    let imax = se.eigenvalues.imax();
    let dir = se.eigenvectors.column(imax).into_owned();
    if dir.norm().is_nan() || dir.norm() <= 0.5 {
        return None;
    }
    Some(Line3 { point: c, direction: dir.normalize() })
}

/// Total-least-squares plane (normal = least principal axis); also used for tangent planes
/// (Eq. 5.8, Hoppe et al.).
pub fn fit_plane(points: &[Vector3<f64>]) -> Option<Plane> {
    if points.len() < 3 {
        return None;
    }
    let (c, cov) = centroid_and_covariance(points);
    let se = cov.symmetric_eigen();
    let imin = se.eigenvalues.imin();
    let normal = se.eigenvectors.column(imin).into_owned().normalize();
    if !normal.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(Plane { normal, offset: normal.dot(&c) })
}

/// RANSAC line with inlier threshold `threshold` (m), then a least-squares refit on the inliers.
/// Seeded so the same points give the same line. Returns the line and the inlier mask.
pub fn ransac_line(points: &[Vector3<f64>], threshold: f64, iterations: usize, seed: u64) -> Option<(Line3, Vec<bool>)> {
    if points.len() < 2 {
        return None;
    }
    let mut rng = SplitMix64::new(seed);
    let mut best_count = 0usize;
    let mut best: Option<Line3> = None;
    for _ in 0..iterations {
        let i = rng.index(points.len());
        let j = rng.index(points.len());
        let d = points[j] - points[i];
        if i == j || d.norm() < 1e-12 {
            continue;
        }
        let line = Line3 { point: points[i], direction: d.normalize() };
        let count = points.iter().filter(|p| line.distance(p) <= threshold).count();
        if count > best_count {
            best_count = count;
            best = Some(line);
        }
    }
    let line = best.or_else(|| fit_line(points))?;
    let mask: Vec<bool> = points.iter().map(|p| line.distance(p) <= threshold).collect();
    let inliers: Vec<Vector3<f64>> = points.iter().zip(&mask).filter(|(_, &m)| m).map(|(p, _)| *p).collect();
    let refined = fit_line(&inliers).unwrap_or(line);
    let mask = points.iter().map(|p| refined.distance(p) <= threshold).collect();
    Some((refined, mask))
}

/// RANSAC plane (threshold in m), least-squares refit on inliers. Used for the bevel (Ch. 5).
pub fn ransac_plane(points: &[Vector3<f64>], threshold: f64, iterations: usize, seed: u64) -> Option<(Plane, Vec<bool>)> {
    if points.len() < 3 {
        return None;
    }
    let mut rng = SplitMix64::new(seed);
    let mut best_count = 0usize;
    let mut best: Option<Plane> = None;
    for _ in 0..iterations {
        let (a, b, c) = (points[rng.index(points.len())], points[rng.index(points.len())], points[rng.index(points.len())]);
        let n = (b - a).cross(&(c - a));
        if n.norm() < 1e-15 {
            continue;
        }
        let n = n.normalize();
        let plane = Plane { normal: n, offset: n.dot(&a) };
        let count = points.iter().filter(|p| plane.signed_distance(p).abs() <= threshold).count();
        if count > best_count {
            best_count = count;
            best = Some(plane);
        }
    }
    let plane = best?;
    let inliers: Vec<Vector3<f64>> = points.iter().filter(|p| plane.signed_distance(p).abs() <= threshold).copied().collect();
    let refined = fit_plane(&inliers).unwrap_or(plane);
    let mask = points.iter().map(|p| refined.signed_distance(p).abs() <= threshold).collect();
    Some((refined, mask))
}

/// Rotation matrix about unit axis `n` by `angle` (Rodrigues; Eq. 3.8–3.10).
pub fn axis_angle(n: &Vector3<f64>, angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    let k = Matrix3::new(0.0, -n.z, n.y, n.z, 0.0, -n.x, -n.y, n.x, 0.0);
    Matrix3::identity() * c + k * s + (n * n.transpose()) * (1.0 - c)
}

/// The rotation taking unit vector `a` onto unit vector `b` (the R(a, b) of Eq. 5.6, 5.7).
pub fn rotation_between(a: &Vector3<f64>, b: &Vector3<f64>) -> Matrix3<f64> {
    let axis = a.cross(b);
    let s = axis.norm();
    let c = a.dot(b);
    if s < 1e-12 {
        if c > 0.0 {
            return Matrix3::identity();
        }
        let ortho = if a.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
        let axis = a.cross(&ortho).normalize();
        return axis_angle(&axis, std::f64::consts::PI);
    }
    axis_angle(&(axis / s), s.atan2(c))
}

/// Levenberg–Marquardt on a small parameter vector with a forward-difference Jacobian.
/// `residuals(params, out)` fills `out`; `steps` are the finite-difference steps per parameter.
/// Returns the parameters and the final sum of squares.
pub fn levenberg_marquardt<F>(mut params: Vec<f64>, steps: &[f64], max_iterations: usize, mut residuals: F) -> (Vec<f64>, f64)
where
    F: FnMut(&[f64], &mut Vec<f64>),
{
    let np = params.len();
    let mut r = Vec::new();
    residuals(&params, &mut r);
    let mut cost: f64 = r.iter().map(|v| v * v).sum();
    let mut lambda = 1e-3;
    let mut r_step = Vec::new();
    let mut trial = Vec::new();
    for _ in 0..max_iterations {
        let m = r.len();
        if m == 0 {
            break;
        }
        let mut jac = DMatrix::<f64>::zeros(m, np);
        let mut p = params.clone();
        for k in 0..np {
            p[k] = params[k] + steps[k];
            residuals(&p, &mut r_step);
            if r_step.len() != m {
                return (params, cost);
            }
            for i in 0..m {
                jac[(i, k)] = (r_step[i] - r[i]) / steps[k];
            }
            p[k] = params[k];
        }
        let jt = jac.transpose();
        let jtj = &jt * &jac;
        let g = &jt * DVector::from_column_slice(&r);
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj.clone();
            for k in 0..np {
                a[(k, k)] += lambda * (jtj[(k, k)].max(1e-30));
            }
            let Some(delta) = a.lu().solve(&(-&g)) else {
                lambda *= 10.0;
                continue;
            };
            let candidate: Vec<f64> = params.iter().zip(delta.iter()).map(|(p, d)| p + d).collect();
            residuals(&candidate, &mut trial);
            let c: f64 = trial.iter().map(|v| v * v).sum();
            if trial.len() == m && c < cost {
                let rel = (cost - c) / cost.max(1e-300);
                params = candidate;
                cost = c;
                std::mem::swap(&mut r, &mut trial);
                lambda = (lambda * 0.3).max(1e-9);
                improved = true;
                if rel < 1e-10 {
                    return (params, cost);
                }
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    (params, cost)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ellipse_fit_recovers_half_ellipse() {
        let pts: Vec<[f64; 2]> = (0..60)
            .map(|i| {
                let t = std::f64::consts::PI * (1.0 + i as f64 / 59.0);
                [0.3 + 0.2 * t.cos(), 0.5 + 0.15 * t.sin()]
            })
            .collect();
        let e = fit_ellipse(&pts).unwrap();
        assert!((e.center[0] - 0.3).abs() < 1e-9 && (e.center[1] - 0.5).abs() < 1e-9, "{e:?}");
        assert!((e.semi_major - 0.2).abs() < 1e-9 && (e.semi_minor - 0.15).abs() < 1e-9, "{e:?}");
    }

    #[test]
    fn circle_fit_recovers_arc() {
        let pts: Vec<[f64; 2]> = (0..50)
            .map(|i| {
                let t = -0.01 + 0.02 * i as f64 / 49.0;
                [1.5 + 150.0 * t.sin(), -150.0 + 150.0 * t.cos()]
            })
            .collect();
        let (c, r) = fit_circle(&pts).unwrap();
        assert!((c[0] - 1.5).abs() < 1e-6 && (c[1] + 150.0).abs() < 1e-4 && (r - 150.0).abs() < 1e-4, "{c:?} {r}");
    }

    #[test]
    fn ransac_line_ignores_outliers_and_is_deterministic() {
        let mut pts: Vec<Vector3<f64>> = (0..40).map(|i| Vector3::new(0.1 * i as f64, 0.05 * i as f64, 1.0)).collect();
        pts.push(Vector3::new(1.0, 5.0, 3.0));
        pts.push(Vector3::new(-2.0, 1.0, 0.0));
        let (l, mask) = ransac_line(&pts, 0.01, 100, 7).unwrap();
        assert_eq!(mask.iter().filter(|m| **m).count(), 40);
        assert!(l.direction.cross(&Vector3::new(0.1, 0.05, 0.0).normalize()).norm() < 1e-9);
        let (l2, _) = ransac_line(&pts, 0.01, 100, 7).unwrap();
        assert_eq!(l, l2);
    }

    #[test]
    fn lm_fits_a_line() {
        let (p, cost) = levenberg_marquardt(vec![0.0, 0.0], &[1e-6, 1e-6], 50, |p, r| {
            r.clear();
            for i in 0..10 {
                let x = i as f64;
                r.push(p[0] * x + p[1] - (2.0 * x + 1.0));
            }
        });
        assert!((p[0] - 2.0).abs() < 1e-6 && (p[1] - 1.0).abs() < 1e-6 && cost < 1e-10);
    }
}
