//! The tip-track Kalman filter of QKT (thesis §4.3.3): a linear filter and
//! Rauch–Tung–Striebel smoother per axis, with a random-walk or a constant-velocity model.

use super::HandEyeError;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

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
