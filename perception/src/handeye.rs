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

mod kalman;
mod sphere;
#[cfg(test)]
mod tests;

pub use kalman::{kalman_smooth, KalmanParams, MotionModel};
pub use sphere::{fit_sphere_ransac, Sphere};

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
