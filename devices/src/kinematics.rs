//! Forward and inverse kinematics and analytic Jacobians of the 5-DoF hybrid
//! parallel-serial robot (thesis §2.2.1, SPEC §2).
//!
//! Chain: `T_RB(m) = Trans(a1,0,0)·RotY(θA)·Trans(0,0,−h_AB)·Trans(0,b1,0)·RotX(−θB)·Trans(0,0,−h_BC)`
//! with the virtual rotation joints of Eq. 2.1–2.2, `θA = atan((a2 − a1)/d_A)` and
//! `θB = atan((b2 − b1)/d_B)`. The needle runs along −z of B; a point at distance `k` below B's
//! origin is `p(k) = c + k·n̂` with
//! `c = (a1 − sin θA·h_AB, b1, −cos θA·h_AB)` and `n̂ = (−sin θA cos θB, −sin θB, −cos θA cos θB)`.
//! The tip is at `k = h_BC + ℓ0 + s`, the base (hub) `L` behind it.

use crate::params::RobotParams;
use nalgebra::{Matrix3x5, Matrix6x5, SVector, Vector3};

/// Motor vector `m = (a1, a2, b1, b2, s)` in metres, as the encoders report it.
pub type MotorVector = SVector<f64, 5>;

/// Index of each motor in a [`MotorVector`].
pub const A1: usize = 0;
pub const A2: usize = 1;
pub const B1: usize = 2;
pub const B2: usize = 3;
pub const SLIDER: usize = 4;
pub const MOTOR_NAMES: [&str; 5] = ["a1", "a2", "b1", "b2", "s"];

/// The geometric constants the kinematics needs, copied out of [`RobotParams`] so the
/// control loop holds a small `Copy` value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotGeometry {
    pub d_a: f64,
    pub d_b: f64,
    pub h_ab: f64,
    pub h_bc: f64,
    pub l0: f64,
    pub needle_length: f64,
    pub motor_min: MotorVector,
    pub motor_max: MotorVector,
}

/// Needle pose in frame R: tip, base (hub) and the unit axis pointing from base to tip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedlePose {
    pub tip: Vector3<f64>,
    pub base: Vector3<f64>,
    pub axis: Vector3<f64>,
}

/// Why an inverse-kinematics request has no solution.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    #[error("needle axis must be a non-zero finite vector")]
    BadAxis,
    #[error("needle axis {axis:?} points away from the workspace (the needle must point along −z of R within ±90°)")]
    AxisUnreachable { axis: [f64; 3] },
    #[error("motor {motor} would be at {value_mm:.4} mm, outside its travel [{min_mm:.4}, {max_mm:.4}] mm")]
    OutOfTravel { motor: &'static str, value_mm: f64, min_mm: f64, max_mm: f64 },
    #[error("tip position must be finite")]
    BadTip,
}

/// Virtual joints of Eq. 2.1–2.2 and the trigonometry shared by FK and the Jacobians.
struct Virtual {
    sa: f64,
    ca: f64,
    sb: f64,
    cb: f64,
    /// ∂θA/∂a2 = −∂θA/∂a1.
    ga: f64,
    /// ∂θB/∂b2 = −∂θB/∂b1.
    gb: f64,
}

impl RobotGeometry {
    pub fn from_params(p: &RobotParams) -> Self {
        let g = &p.geometry;
        Self {
            d_a: g.d_a,
            d_b: g.d_b,
            h_ab: g.h_ab,
            h_bc: g.h_bc,
            l0: g.l0,
            needle_length: g.needle_length,
            motor_min: p.motor_min(),
            motor_max: p.motor_max(),
        }
    }

    fn virtual_joints(&self, m: &MotorVector) -> Virtual {
        let ua = (m[A2] - m[A1]) / self.d_a;
        let ub = (m[B2] - m[B1]) / self.d_b;
        // cos(atan u) = 1/√(1+u²), sin(atan u) = u/√(1+u²): no trig calls in the loop.
        let ra = (1.0 + ua * ua).sqrt().recip();
        let rb = (1.0 + ub * ub).sqrt().recip();
        Virtual { sa: ua * ra, ca: ra, sb: ub * rb, cb: rb, ga: ra * ra / self.d_a, gb: rb * rb / self.d_b }
    }

    /// θA and θB of Eq. 2.2 (radians).
    pub fn joint_angles(&self, m: &MotorVector) -> (f64, f64) {
        (((m[A2] - m[A1]) / self.d_a).atan(), ((m[B2] - m[B1]) / self.d_b).atan())
    }

    /// Distance from B's origin to the tip along the needle.
    fn tip_offset(&self, m: &MotorVector) -> f64 {
        self.h_bc + self.l0 + m[SLIDER]
    }

    /// Forward kinematics: tip, base and axis in frame R.
    pub fn forward(&self, m: &MotorVector) -> NeedlePose {
        let v = self.virtual_joints(m);
        let c = Vector3::new(m[A1] - v.sa * self.h_ab, m[B1], -v.ca * self.h_ab);
        let axis = Vector3::new(-v.sa * v.cb, -v.sb, -v.ca * v.cb);
        let k_tip = self.tip_offset(m);
        NeedlePose { tip: c + axis * k_tip, base: c + axis * (k_tip - self.needle_length), axis }
    }

    /// Position Jacobian (3×5) of the needle point at distance `k` below B's origin,
    /// where `k` itself moves with the slider when `k_moves_with_slider`.
    fn point_jacobian(&self, m: &MotorVector, k: f64) -> Matrix3x5<f64> {
        let v = self.virtual_joints(m);
        // ∂n̂/∂θA, ∂n̂/∂θB
        let dn_da = Vector3::new(-v.ca * v.cb, 0.0, v.sa * v.cb);
        let dn_db = Vector3::new(v.sa * v.sb, -v.cb, v.ca * v.sb);
        // ∂c/∂θA
        let dc_da = Vector3::new(-v.ca * self.h_ab, 0.0, v.sa * self.h_ab);
        let dp_da = dc_da + dn_da * k;
        let dp_db = dn_db * k;
        let axis = Vector3::new(-v.sa * v.cb, -v.sb, -v.ca * v.cb);
        let mut j = Matrix3x5::zeros();
        j.set_column(A1, &(Vector3::x() - dp_da * v.ga));
        j.set_column(A2, &(dp_da * v.ga));
        j.set_column(B1, &(Vector3::y() - dp_db * v.gb));
        j.set_column(B2, &(dp_db * v.gb));
        j.set_column(SLIDER, &axis);
        j
    }

    /// `J_tip` (3×5), analytic.
    pub fn jacobian_tip(&self, m: &MotorVector) -> Matrix3x5<f64> {
        self.point_jacobian(m, self.tip_offset(m))
    }

    /// `J_base` (3×5), analytic.
    pub fn jacobian_base(&self, m: &MotorVector) -> Matrix3x5<f64> {
        self.point_jacobian(m, self.tip_offset(m) - self.needle_length)
    }

    /// The stacked two-point Jacobian `[J_tip; J_base]` of Eq. 2.5.
    pub fn jacobian(&self, m: &MotorVector) -> Matrix6x5<f64> {
        let mut j = Matrix6x5::zeros();
        j.fixed_view_mut::<3, 5>(0, 0).copy_from(&self.jacobian_tip(m));
        j.fixed_view_mut::<3, 5>(3, 0).copy_from(&self.jacobian_base(m));
        j
    }

    /// Closed-form inverse kinematics: the motor vector that puts the tip at `tip` with the
    /// needle along `axis` (base → tip). The solution is unique (the map is one-to-one).
    pub fn inverse(&self, tip: &Vector3<f64>, axis: &Vector3<f64>) -> Result<MotorVector, IkError> {
        if !tip.iter().all(|x| x.is_finite()) {
            return Err(IkError::BadTip);
        }
        let norm = axis.norm();
        if !(norm.is_finite() && norm > 1e-12) {
            return Err(IkError::BadAxis);
        }
        let n = axis / norm;
        if n.z >= -1e-9 {
            return Err(IkError::AxisUnreachable { axis: [n.x, n.y, n.z] });
        }
        // n̂ = (−sA cB, −sB, −cA cB)
        let theta_b = (-n.y).asin();
        let theta_a = (-n.x).atan2(-n.z);
        let (sa, ca) = theta_a.sin_cos();
        let k = (tip.z + ca * self.h_ab) / n.z;
        let s = k - self.h_bc - self.l0;
        let a1 = tip.x + sa * self.h_ab - k * n.x;
        let b1 = tip.y - k * n.y;
        let a2 = a1 + self.d_a * theta_a.tan();
        let b2 = b1 + self.d_b * theta_b.tan();
        let m = MotorVector::new(a1, a2, b1, b2, s);
        for i in 0..5 {
            if !(m[i] >= self.motor_min[i] && m[i] <= self.motor_max[i]) {
                return Err(IkError::OutOfTravel {
                    motor: MOTOR_NAMES[i],
                    value_mm: m[i] * 1e3,
                    min_mm: self.motor_min[i] * 1e3,
                    max_mm: self.motor_max[i] * 1e3,
                });
            }
        }
        Ok(m)
    }

    /// Whether every motor lies within its travel.
    pub fn within_travel(&self, m: &MotorVector) -> bool {
        (0..5).all(|i| m[i] >= self.motor_min[i] && m[i] <= self.motor_max[i])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geometry() -> RobotGeometry {
        RobotGeometry::from_params(&RobotParams::builtin())
    }

    #[test]
    fn zero_pose_points_straight_down() {
        let g = geometry();
        let p = g.forward(&MotorVector::zeros());
        assert!((p.axis - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-15);
        assert!((p.tip.z + (g.h_ab + g.h_bc + g.l0)).abs() < 1e-15);
        assert!(((p.tip - p.base).norm() - g.needle_length).abs() < 1e-15);
    }

    #[test]
    fn ik_rejects_axis_pointing_up_and_out_of_travel() {
        let g = geometry();
        assert!(matches!(g.inverse(&Vector3::zeros(), &Vector3::z()), Err(IkError::AxisUnreachable { .. })));
        assert!(matches!(g.inverse(&Vector3::new(0.5, 0.0, -0.04), &-Vector3::z()), Err(IkError::OutOfTravel { motor: "a1", .. })));
        assert_eq!(g.inverse(&Vector3::zeros(), &Vector3::zeros()), Err(IkError::BadAxis));
    }
}
