//! Marker-free hand-eye calibration (thesis §4.3.3, SPEC §6): pure solvers for
//! `A' = [R|T]·B` (Eq. 4.3) from paired tip positions — B in the OCT frame O, A' in the robot
//! frame R — and the per-point calibration error e_i = ‖A'_i − (R·B_i + T)‖ (Eq. 4.5).
//!
//! - [`solve_svdt`] (SVDT): rotation and translation separately, from the SVD of the
//!   cross-covariance of the centred point sets (Arun / Kabsch), with the reflection fix
//!   `diag(1, 1, det(V·Uᵀ))`.
//! - [`solve_qt`] (QT): Horn's closed form with unit quaternions — the rotation is the
//!   eigenvector of the largest eigenvalue of the symmetric 4 × 4 matrix N built from the
//!   cross-covariance.
//! - [`solve_qkt`] (QKT): a linear Kalman filter (forward pass + Rauch–Tung–Striebel smoother,
//!   independently per axis) on the OCT tip track along the micro-trajectory, then QT on the
//!   smoothed points. The residuals of Eq. 4.5 are always computed on the *measured* B, so the
//!   three methods are compared on the same data.
//! - [`fit_sphere_ransac`]: the marker-based reference of §4.4 — a 0.5 mm steel ball on the tip,
//!   whose visible half-sphere is fitted by RANSAC; its centre stands in for the tip.
//!
//! Everything is in metres; no function panics on its input.

use crate::geometry::SplitMix64;
use nalgebra::{Isometry3, Matrix3, Matrix4, Point3, Rotation3, SymmetricEigen, Translation3, UnitQuaternion, Vector3, Vector4};
use serde::{Deserialize, Serialize};

/// Fewest point pairs a calibration accepts (3 determine a rigid motion; one more gives a
/// residual).
pub const MIN_POINTS: usize = 4;

/// Why a calibration (or a sphere fit) could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HandEyeError {
    #[error("too few point pairs: {found}, need at least {needed}")]
    TooFewPoints { found: usize, needed: usize },
    #[error("{oct} OCT points but {robot} robot points: the sets must be paired")]
    LengthMismatch { oct: usize, robot: usize },
    #[error("point {index} is not finite")]
    NonFinite { index: usize },
    #[error("degenerate geometry: {reason}")]
    Degenerate { reason: String },
}

/// Which solver produced a calibration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Svdt,
    Qt,
    Qkt,
}

impl Method {
    pub const ALL: [Method; 3] = [Method::Svdt, Method::Qt, Method::Qkt];

    pub fn name(self) -> &'static str {
        match self {
            Method::Svdt => "SVDT",
            Method::Qt => "QT",
            Method::Qkt => "QKT",
        }
    }
}

/// Summary of the per-point errors e_i (Eq. 4.5), metres.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ErrorStats {
    pub mean: f64,
    pub max: f64,
    pub min: f64,
    pub median: f64,
    /// First and third quartile (the box of thesis Fig. 4.10).
    pub q1: f64,
    pub q3: f64,
    pub rms: f64,
}

impl ErrorStats {
    /// Statistics of `errors` (all zeros for an empty slice).
    pub fn of(errors: &[f64]) -> Self {
        if errors.is_empty() {
            return Self::default();
        }
        let mut v = errors.to_vec();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        let quantile = |q: f64| crate::stats::quantile_sorted(&v, q).unwrap_or(f64::NAN);
        Self {
            mean: v.iter().sum::<f64>() / n as f64,
            max: v[n - 1],
            min: v[0],
            median: quantile(0.5),
            q1: quantile(0.25),
            q3: quantile(0.75),
            rms: (v.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt(),
        }
    }
}

/// A solved `[R|T]` (Eq. 4.3, 4.4) mapping frame O into frame R, with its residuals.
#[derive(Debug, Clone, PartialEq)]
pub struct HandEyeSolution {
    pub method: Method,
    /// `T_RO`: a point of O expressed in R is `transform · b`.
    pub transform: Isometry3<f64>,
    /// e_i of Eq. 4.5 per point pair (on the measured OCT points).
    pub residuals: Vec<f64>,
    pub stats: ErrorStats,
}

impl HandEyeSolution {
    fn new(method: Method, transform: Isometry3<f64>, b: &[Vector3<f64>], a: &[Vector3<f64>]) -> Self {
        let residuals = residuals(&transform, b, a);
        let stats = ErrorStats::of(&residuals);
        Self { method, transform, residuals, stats }
    }

    /// The rotation matrix R of Eq. 4.4.
    pub fn rotation_matrix(&self) -> Matrix3<f64> {
        self.transform.rotation.to_rotation_matrix().into_inner()
    }
}

/// Per-point calibration error e_i = ‖A'_i − (R·B_i + T)‖ (Eq. 4.5).
pub fn residuals(transform: &Isometry3<f64>, b: &[Vector3<f64>], a: &[Vector3<f64>]) -> Vec<f64> {
    b.iter().zip(a).map(|(bi, ai)| (transform.transform_point(&Point3::from(*bi)).coords - ai).norm()).collect()
}

fn check_pairs(b: &[Vector3<f64>], a: &[Vector3<f64>]) -> Result<(), HandEyeError> {
    if b.len() != a.len() {
        return Err(HandEyeError::LengthMismatch { oct: b.len(), robot: a.len() });
    }
    if b.len() < MIN_POINTS {
        return Err(HandEyeError::TooFewPoints { found: b.len(), needed: MIN_POINTS });
    }
    for (i, (bi, ai)) in b.iter().zip(a).enumerate() {
        if !(bi.iter().chain(ai.iter()).all(|v| v.is_finite())) {
            return Err(HandEyeError::NonFinite { index: i });
        }
    }
    Ok(())
}

fn centroid(p: &[Vector3<f64>]) -> Vector3<f64> {
    p.iter().sum::<Vector3<f64>>() / p.len() as f64
}

/// Rotation is determined only when the points span at least a plane: the second-largest
/// principal spread must not vanish against the largest.
fn check_spread(p: &[Vector3<f64>], which: &str) -> Result<(), HandEyeError> {
    let c = centroid(p);
    let mut s = Matrix3::zeros();
    for q in p {
        let d = q - c;
        s += d * d.transpose();
    }
    let mut ev: Vec<f64> = s.symmetric_eigenvalues().iter().copied().collect();
    ev.sort_by(|x, y| y.total_cmp(x));
    let (l1, l2) = (ev[0].max(0.0), ev[1].max(0.0));
    // Absolute floor: 0.1 µm RMS spread.
    let floor = 1e-14 * p.len() as f64;
    if l1 <= floor {
        return Err(HandEyeError::Degenerate { reason: format!("the {which} points coincide") });
    }
    if l2 <= floor.max(1e-8 * l1) {
        return Err(HandEyeError::Degenerate { reason: format!("the {which} points are collinear: the rotation about their line is undetermined") });
    }
    Ok(())
}

/// Cross-covariance H = Σ (b_i − b̄)(a_i − ā)ᵀ and the centroids.
fn cross_covariance(b: &[Vector3<f64>], a: &[Vector3<f64>]) -> (Matrix3<f64>, Vector3<f64>, Vector3<f64>) {
    let (cb, ca) = (centroid(b), centroid(a));
    let mut h = Matrix3::zeros();
    for (bi, ai) in b.iter().zip(a) {
        h += (bi - cb) * (ai - ca).transpose();
    }
    (h, cb, ca)
}

fn isometry(r: UnitQuaternion<f64>, cb: &Vector3<f64>, ca: &Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(ca - r * cb), r)
}

/// SVDT: solve Eq. 4.3 `A' = [R|T]·B` in the least-squares sense by the SVD of the
/// cross-covariance H = U Σ Vᵀ: R = V·diag(1, 1, det(V Uᵀ))·Uᵀ, T = ā − R b̄. The residuals are
/// e_i of Eq. 4.5.
pub fn solve_svdt(b: &[Vector3<f64>], a: &[Vector3<f64>]) -> Result<HandEyeSolution, HandEyeError> {
    check_pairs(b, a)?;
    check_spread(b, "OCT")?;
    check_spread(a, "robot")?;
    let (h, cb, ca) = cross_covariance(b, a);
    let svd = h.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(HandEyeError::Degenerate { reason: "SVD did not converge".into() });
    };
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok(HandEyeSolution::new(Method::Svdt, isometry(rotation, &cb, &ca), b, a))
}

/// Horn's quaternion rotation for the cross-covariance H (b → a).
fn horn_rotation(h: &Matrix3<f64>) -> Result<UnitQuaternion<f64>, HandEyeError> {
    let s = |i: usize, j: usize| h[(i, j)];
    let (sxx, sxy, sxz) = (s(0, 0), s(0, 1), s(0, 2));
    let (syx, syy, syz) = (s(1, 0), s(1, 1), s(1, 2));
    let (szx, szy, szz) = (s(2, 0), s(2, 1), s(2, 2));
    #[rustfmt::skip]
    let n = Matrix4::new(
        sxx + syy + szz, syz - szy,        szx - sxz,        sxy - syx,
        syz - szy,       sxx - syy - szz,  sxy + syx,        szx + sxz,
        szx - sxz,       sxy + syx,        -sxx + syy - szz, syz + szy,
        sxy - syx,       szx + sxz,        syz + szy,        -sxx - syy + szz,
    );
    let eig = SymmetricEigen::new(n);
    let mut best = 0;
    for i in 1..4 {
        if eig.eigenvalues[i] > eig.eigenvalues[best] {
            best = i;
        }
    }
    let q: Vector4<f64> = eig.eigenvectors.column(best).into_owned();
    let norm = q.norm();
    if !(norm.is_finite() && norm > 1e-12) {
        return Err(HandEyeError::Degenerate { reason: "no dominant quaternion eigenvector".into() });
    }
    // (w, x, y, z) in Horn's ordering.
    Ok(UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3])))
}

/// QT: solve Eq. 4.3 with Horn's unit quaternions: the rotation is the unit eigenvector of the
/// largest eigenvalue of the symmetric 4 × 4 matrix N(H), T = ā − R b̄; residuals e_i by Eq. 4.5.
pub fn solve_qt(b: &[Vector3<f64>], a: &[Vector3<f64>]) -> Result<HandEyeSolution, HandEyeError> {
    check_pairs(b, a)?;
    check_spread(b, "OCT")?;
    check_spread(a, "robot")?;
    let (h, cb, ca) = cross_covariance(b, a);
    let rotation = horn_rotation(&h)?;
    Ok(HandEyeSolution::new(Method::Qt, isometry(rotation, &cb, &ca), b, a))
}

/// State model of the tip-track Kalman filter, per axis, one step per captured volume.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MotionModel {
    /// x_k = x_{k−1} + u_k + w_k: position only; u_k the commanded displacement (0 without
    /// controls), w_k ~ N(0, process_sigma²).
    RandomWalk,
    /// (p, v): p_k = p_{k−1} + v_{k−1} + u_k, v_k = v_{k−1}, driven by white acceleration of
    /// standard deviation process_sigma per step².
    ConstantVelocity,
}

/// Parameters of the linear Kalman filter of QKT.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KalmanParams {
    pub model: MotionModel,
    /// Standard deviation of one tip localization per axis (m).
    pub measurement_sigma: f64,
    /// Process noise per step (m, or m/step² for constant velocity).
    pub process_sigma: f64,
    /// Feed the robot's displacements (rotated into O by a first QT solution) to the filter as
    /// control input. Without it the filter only knows the motion model.
    pub use_robot_steps: bool,
}

impl Default for KalmanParams {
    /// The robot's steps are known to its PID accuracy (1 µm, SPEC §2), a tip localization to a
    /// few µm (SPEC §5).
    fn default() -> Self {
        Self { model: MotionModel::RandomWalk, measurement_sigma: 4e-6, process_sigma: 1e-6, use_robot_steps: true }
    }
}

/// Linear Kalman filter + Rauch–Tung–Striebel smoother on a 3-D track, independently per axis.
/// `controls[k]` is the displacement commanded between sample k−1 and k (`controls[0]` unused);
/// without controls the model runs free. Returns the smoothed positions.
pub fn kalman_smooth(points: &[Vector3<f64>], controls: Option<&[Vector3<f64>]>, params: &KalmanParams) -> Result<Vec<Vector3<f64>>, HandEyeError> {
    if points.is_empty() {
        return Err(HandEyeError::TooFewPoints { found: 0, needed: 1 });
    }
    if let Some(u) = controls {
        if u.len() != points.len() {
            return Err(HandEyeError::LengthMismatch { oct: points.len(), robot: u.len() });
        }
    }
    if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(HandEyeError::NonFinite { index: i });
    }
    let r = params.measurement_sigma.max(1e-12).powi(2);
    let q = params.process_sigma.max(0.0).powi(2);
    let n = points.len();
    let mut out = vec![Vector3::zeros(); n];
    for axis in 0..3 {
        let z: Vec<f64> = points.iter().map(|p| p[axis]).collect();
        let u: Vec<f64> = (0..n).map(|k| controls.map_or(0.0, |c| if k == 0 { 0.0 } else { c[k][axis] })).collect();
        let smoothed = match params.model {
            MotionModel::RandomWalk => rts_random_walk(&z, &u, q, r),
            MotionModel::ConstantVelocity => rts_constant_velocity(&z, &u, q, r),
        };
        for (k, v) in smoothed.into_iter().enumerate() {
            out[k][axis] = v;
        }
    }
    Ok(out)
}

fn rts_random_walk(z: &[f64], u: &[f64], q: f64, r: f64) -> Vec<f64> {
    let n = z.len();
    let (mut xf, mut pf, mut xp, mut pp) = (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    // Diffuse-ish prior: the first measurement with a large variance.
    let (mut x, mut p) = (z[0], 1e6 * r);
    for k in 0..n {
        if k > 0 {
            x += u[k];
            p += q;
        }
        xp[k] = x;
        pp[k] = p;
        let gain = p / (p + r);
        x += gain * (z[k] - x);
        p *= 1.0 - gain;
        xf[k] = x;
        pf[k] = p;
    }
    let mut xs = xf.clone();
    for k in (0..n.saturating_sub(1)).rev() {
        let c = pf[k] / pp[k + 1];
        xs[k] = xf[k] + c * (xs[k + 1] - xp[k + 1]);
    }
    xs
}

fn rts_constant_velocity(z: &[f64], u: &[f64], q: f64, r: f64) -> Vec<f64> {
    use nalgebra::{Matrix2, Vector2};
    let n = z.len();
    let f = Matrix2::new(1.0, 1.0, 0.0, 1.0);
    let qm = Matrix2::new(0.25, 0.5, 0.5, 1.0) * q;
    let mut xf = Vec::with_capacity(n);
    let mut pf = Vec::with_capacity(n);
    let mut xp = Vec::with_capacity(n);
    let mut pp = Vec::with_capacity(n);
    let mut x = Vector2::new(z[0], 0.0);
    let mut p = Matrix2::new(1e6 * r, 0.0, 0.0, 1e6 * r);
    for k in 0..n {
        if k > 0 {
            x = f * x + Vector2::new(u[k], 0.0);
            p = f * p * f.transpose() + qm;
        }
        xp.push(x);
        pp.push(p);
        let s = p[(0, 0)] + r;
        let gain = p.column(0) / s;
        x += gain * (z[k] - x[0]);
        p -= gain * p.row(0);
        xf.push(x);
        pf.push(p);
    }
    let mut xs = xf.clone();
    for k in (0..n.saturating_sub(1)).rev() {
        let Some(inv) = pp[k + 1].try_inverse() else { continue };
        let c = pf[k] * f.transpose() * inv;
        xs[k] = xf[k] + c * (xs[k + 1] - xp[k + 1]);
    }
    xs.iter().map(|v| v[0]).collect()
}

/// QKT: Kalman-smooth the OCT tip track (see [`KalmanParams`]), then QT on the smoothed points.
/// With `use_robot_steps` the control input is the robot's displacement A'_k − A'_{k−1} rotated
/// into O by a first QT solution. The returned residuals e_i (Eq. 4.5) are on the measured B.
pub fn solve_qkt(b: &[Vector3<f64>], a: &[Vector3<f64>], params: &KalmanParams) -> Result<HandEyeSolution, HandEyeError> {
    check_pairs(b, a)?;
    let controls: Option<Vec<Vector3<f64>>> = if params.use_robot_steps {
        let first = solve_qt(b, a)?;
        let inv = first.transform.rotation.inverse();
        Some((0..a.len()).map(|k| if k == 0 { Vector3::zeros() } else { inv * (a[k] - a[k - 1]) }).collect())
    } else {
        None
    };
    let smoothed = kalman_smooth(b, controls.as_deref(), params)?;
    let on_smoothed = solve_qt(&smoothed, a)?;
    Ok(HandEyeSolution::new(Method::Qkt, on_smoothed.transform, b, a))
}

/// Solve with `method` (QKT with [`KalmanParams::default`]).
pub fn solve(method: Method, b: &[Vector3<f64>], a: &[Vector3<f64>]) -> Result<HandEyeSolution, HandEyeError> {
    match method {
        Method::Svdt => solve_svdt(b, a),
        Method::Qt => solve_qt(b, a),
        Method::Qkt => solve_qkt(b, a, &KalmanParams::default()),
    }
}

/// Rotation angle (rad) and translation difference (m) between two transforms, and the mean
/// distance (m) at which they map `points` — how far a solved `T_RO` is from the truth.
pub fn transform_error(solved: &Isometry3<f64>, truth: &Isometry3<f64>, points: &[Vector3<f64>]) -> (f64, f64, f64) {
    let angle = solved.rotation.angle_to(&truth.rotation);
    let dt = (solved.translation.vector - truth.translation.vector).norm();
    let mean = if points.is_empty() {
        0.0
    } else {
        points.iter().map(|p| (solved.transform_point(&Point3::from(*p)) - truth.transform_point(&Point3::from(*p))).norm()).sum::<f64>() / points.len() as f64
    };
    (angle, dt, mean)
}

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

#[cfg(test)]
mod tests {
    use super::*;

    fn truth() -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(12e-3, -4e-3, 30e-3), UnitQuaternion::from_euler_angles(0.3, -2.6, 1.1))
    }

    /// Trajectory #1 of SPEC §6 in O: 10 × 20 µm in X, Z, Y.
    fn track() -> Vec<Vector3<f64>> {
        let mut p = Vector3::new(1.5e-3, 1.5e-3, 0.5e-3);
        let mut out = vec![p];
        for axis in [0, 2, 1] {
            for _ in 0..10 {
                p[axis] += 20e-6;
                out.push(p);
            }
        }
        out
    }

    fn noisy(points: &[Vector3<f64>], sigma: f64, seed: u64) -> Vec<Vector3<f64>> {
        let mut rng = SplitMix64::new(seed);
        points.iter().map(|p| p + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * sigma).collect()
    }

    #[test]
    fn handeye_exact_transform_is_recovered_by_every_method() {
        let t = truth();
        let b = track();
        let a: Vec<_> = b.iter().map(|p| t.transform_point(&Point3::from(*p)).coords).collect();
        for m in Method::ALL {
            let s = solve(m, &b, &a).unwrap();
            let (angle, dt, _) = transform_error(&s.transform, &t, &b);
            assert!(angle < 1e-9 && dt < 1e-9, "{m:?}: {angle} {dt}");
            assert!(s.stats.max < 1e-12, "{m:?}: {:?}", s.stats);
        }
    }

    #[test]
    fn handeye_noisy_points_give_residual_near_noise() {
        let t = truth();
        let b_true = track();
        let a: Vec<_> = b_true.iter().map(|p| t.transform_point(&Point3::from(*p)).coords).collect();
        let sigma = 2e-6;
        let b = noisy(&b_true, sigma, 3);
        let mut means = Vec::new();
        for m in Method::ALL {
            let s = solve(m, &b, &a).unwrap();
            let (_, _, mean_err) = transform_error(&s.transform, &t, &b_true);
            println!("{}: mean e {:.2} µm, max {:.2} µm, vs truth {:.2} µm", m.name(), s.stats.mean * 1e6, s.stats.max * 1e6, mean_err * 1e6);
            // E|N(0, σ² I₃)| ≈ 1.6 σ.
            assert!(s.stats.mean < 2.5 * sigma && s.stats.mean > 0.8 * sigma, "{m:?} {:?}", s.stats);
            assert!(mean_err < 2.0 * sigma, "{m:?} {mean_err}");
            means.push(s.stats.mean);
        }
        // SVDT and QT solve the same least-squares problem.
        assert!((means[0] - means[1]).abs() < 1e-12);
    }

    #[test]
    fn handeye_svd_reflection_is_fixed() {
        // Coplanar points (a proper rotation only) with noise: the SVD may propose a reflection.
        let t = truth();
        let b: Vec<Vector3<f64>> = (0..12).map(|i| Vector3::new((i % 4) as f64 * 20e-6, (i / 4) as f64 * 20e-6, 0.4e-3)).collect();
        let a: Vec<_> = noisy(&b, 0.5e-6, 9).iter().map(|p| t.transform_point(&Point3::from(*p)).coords).collect();
        let s = solve_svdt(&b, &a).unwrap();
        assert!((s.rotation_matrix().determinant() - 1.0).abs() < 1e-9);
        let q = solve_qt(&b, &a).unwrap();
        assert!(s.transform.rotation.angle_to(&q.transform.rotation) < 1e-6);
    }

    #[test]
    fn handeye_typed_errors() {
        let b = track();
        let a = b.clone();
        assert_eq!(solve_svdt(&b[..3], &a[..3]), Err(HandEyeError::TooFewPoints { found: 3, needed: 4 }));
        assert!(matches!(solve_qt(&b, &a[..5]), Err(HandEyeError::LengthMismatch { .. })));
        let line: Vec<Vector3<f64>> = (0..8).map(|i| Vector3::new(i as f64 * 20e-6, 0.0, 0.0)).collect();
        assert!(matches!(solve_svdt(&line, &line), Err(HandEyeError::Degenerate { .. })));
        assert!(matches!(solve_qkt(&line, &line, &KalmanParams::default()), Err(HandEyeError::Degenerate { .. })));
        let mut bad = b.clone();
        bad[2].x = f64::NAN;
        assert_eq!(solve_qt(&bad, &a), Err(HandEyeError::NonFinite { index: 2 }));
        assert!(fit_sphere_ransac(&b[..3], 0.25e-3, 5e-6, 1).is_err());
    }

    #[test]
    fn handeye_kalman_reduces_track_noise() {
        let b_true = track();
        let b = noisy(&b_true, 4e-6, 5);
        let steps: Vec<Vector3<f64>> = (0..b.len()).map(|k| if k == 0 { Vector3::zeros() } else { b_true[k] - b_true[k - 1] }).collect();
        let rms = |p: &[Vector3<f64>]| (p.iter().zip(&b_true).map(|(x, y)| (x - y).norm_squared()).sum::<f64>() / p.len() as f64).sqrt();
        let with = kalman_smooth(&b, Some(&steps), &KalmanParams::default()).unwrap();
        let cv = KalmanParams { model: MotionModel::ConstantVelocity, process_sigma: 4e-6, use_robot_steps: false, ..KalmanParams::default() };
        let free = kalman_smooth(&b, None, &cv).unwrap();
        println!("track rms: raw {:.2} µm, RW+steps {:.2} µm, CV {:.2} µm", rms(&b) * 1e6, rms(&with) * 1e6, rms(&free) * 1e6);
        assert!(rms(&with) < 0.5 * rms(&b));
        assert!(rms(&free) < rms(&b) * 1.2);
    }

    #[test]
    fn handeye_sphere_ransac_finds_the_ball_centre() {
        let centre = Vector3::new(1.4e-3, 1.6e-3, 0.7e-3);
        let radius = 0.25e-3;
        let mut rng = SplitMix64::new(11);
        let mut pts = Vec::new();
        // The visible (upper, −z) half-sphere, 2 µm radial noise, plus 20 % clutter.
        for _ in 0..600 {
            let (u, v) = (rng.uniform(), rng.uniform());
            let phi = std::f64::consts::TAU * u;
            let cos_t = v; // upper hemisphere
            let sin_t = (1.0 - cos_t * cos_t).sqrt();
            let dir = Vector3::new(sin_t * phi.cos(), sin_t * phi.sin(), -cos_t);
            pts.push(centre + dir * (radius + 2e-6 * rng.normal()));
        }
        for _ in 0..150 {
            pts.push(centre + Vector3::new(rng.uniform() - 0.5, rng.uniform() - 0.5, rng.uniform() - 0.5) * 1e-3);
        }
        let s = fit_sphere_ransac(&pts, 0.25e-3, 6e-6, 4).unwrap();
        println!(
            "sphere: centre error {:.2} µm, radius {:.1} µm, rms {:.2} µm, inliers {}",
            (s.centre - centre).norm() * 1e6,
            s.radius * 1e6,
            s.rms * 1e6,
            s.inliers.len()
        );
        assert!((s.centre - centre).norm() < 1.5e-6);
        assert!((s.radius - radius).abs() < 1.5e-6);
    }
}
