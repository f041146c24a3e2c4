//! The soft remote-centre-of-motion step of thesis §2.2.2 (Eq. 2.3–2.9, Algorithm 1).
//!
//! The needle state is the two-point vector x = (x_tip, x_base). A desired tip motion and the
//! registered RCM point give a target state x^targ (Eq. 2.8) whose base lies on the line from the
//! new tip through x_rcm, one needle length L away; `Δq += J⁺(x^targ − x)` (Eq. 2.5) is iterated
//! until ‖x^targ − x‖ ≤ ε1. If the RCM error e_rcm (Eq. 2.9) half-way through the step exceeds
//! ε2, the tip motion is halved recursively (bounded depth). Targets outside the motor travel
//! give Δq = 0.

use devices::{MotorVector, RobotGeometry};
use nalgebra::{Matrix5, Rotation3, Unit, Vector3, Vector6};

/// A desired motion of the needle for one control cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TipMotion {
    /// Tip displacement Δx_tip in frame R (m).
    Translate(Vector3<f64>),
    /// Rotation of the needle by `angle` (rad) about `axis` through the RCM point.
    Pivot { axis: Unit<Vector3<f64>>, angle: f64 },
}

impl TipMotion {
    fn halved(self) -> Self {
        match self {
            TipMotion::Translate(d) => TipMotion::Translate(d * 0.5),
            TipMotion::Pivot { axis, angle } => TipMotion::Pivot { axis, angle: angle * 0.5 },
        }
    }
}

/// How a step ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RcmStepStatus {
    /// Δq reaches the (possibly halved) target within ε1 with mid-step e_rcm ≤ ε2.
    Accepted,
    /// The target is outside the motor travel: Δq = 0.
    Unreachable,
    /// Newton did not converge within the iteration bound: Δq = 0.
    NotConverged,
    /// Even the most-halved step leaves e_rcm > ε2: Δq = 0.
    RcmErrorTooLarge,
}

/// Result of one RCM step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RcmStep {
    pub dq: MotorVector,
    pub status: RcmStepStatus,
    /// Number of halvings applied (0: the full motion).
    pub halvings: u32,
    /// Newton iterations used in total.
    pub iterations: u32,
    /// e_rcm at the mid-step of the accepted step (m).
    pub mid_step_rcm_error: f64,
}

/// Tolerances of Algorithm 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RcmTolerances {
    pub eps1: f64,
    pub eps2: f64,
    pub max_halving_depth: u32,
    pub max_iterations: u32,
}

/// e_rcm of Eq. 2.9: distance of x_rcm from the needle line through tip and base,
/// ‖(x_rcm − x_tip) × (x_rcm − x_base)‖ / ‖x_tip − x_base‖.
pub fn rcm_error(tip: &Vector3<f64>, base: &Vector3<f64>, rcm: &Vector3<f64>) -> f64 {
    let n = tip - base;
    let norm = n.norm();
    if norm <= f64::EPSILON {
        return (rcm - tip).norm();
    }
    (rcm - tip).cross(&(rcm - base)).norm() / norm
}

/// λ = |x_rcm − p_base| / L: where the RCM point sits along the needle (1 at the tip, at
/// registration; decreasing as the needle advances; Eq. 2.6–2.7 in SPEC §4's reading).
pub fn rcm_fraction(base: &Vector3<f64>, rcm: &Vector3<f64>, needle_length: f64) -> f64 {
    (rcm - base).norm() / needle_length
}

/// d_rcm of Eq. 2.12 from a needle pose: the distance between x_rcm and p_rcm, the closest point
/// of the needle segment (base … tip) to it.
pub fn rcm_deviation(tip: &Vector3<f64>, base: &Vector3<f64>, rcm: &Vector3<f64>) -> f64 {
    let seg = tip - base;
    let len2 = seg.norm_squared();
    let t = if len2 > 0.0 { ((rcm - base).dot(&seg) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (rcm - (base + seg * t)).norm()
}

/// The stateless solver; holds only the geometry and the tolerances.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RcmSolver {
    pub geometry: RobotGeometry,
    pub tolerances: RcmTolerances,
}

fn stack(tip: &Vector3<f64>, base: &Vector3<f64>) -> Vector6<f64> {
    Vector6::new(tip.x, tip.y, tip.z, base.x, base.y, base.z)
}

impl RcmSolver {
    pub fn new(geometry: RobotGeometry, tolerances: RcmTolerances) -> Self {
        Self { geometry, tolerances }
    }

    /// x^targ of Eq. 2.8 for `motion` from the current state.
    pub fn target(&self, tip: &Vector3<f64>, base: &Vector3<f64>, motion: TipMotion, rcm: &Vector3<f64>) -> Vector6<f64> {
        match motion {
            TipMotion::Translate(d) => {
                let new_tip = tip + d;
                // M(x_tip + Δx_tip, x_rcm, λ): the base on the ray from the new tip through x_rcm.
                let towards_rcm = rcm - new_tip;
                let dir = if towards_rcm.norm() > 1e-9 { towards_rcm.normalize() } else { (base - tip).normalize() };
                stack(&new_tip, &(new_tip + dir * self.geometry.needle_length))
            }
            TipMotion::Pivot { axis, angle } => {
                let r = Rotation3::from_axis_angle(&axis, angle);
                stack(&(rcm + r * (tip - rcm)), &(rcm + r * (base - rcm)))
            }
        }
    }

    /// One RCMSTEP of Algorithm 1 from motor vector `q`.
    pub fn step(&self, q: &MotorVector, motion: TipMotion, rcm: &Vector3<f64>) -> RcmStep {
        self.step_at_depth(q, motion, rcm, 0, 0)
    }

    fn step_at_depth(&self, q: &MotorVector, motion: TipMotion, rcm: &Vector3<f64>, depth: u32, iterations_so_far: u32) -> RcmStep {
        let g = &self.geometry;
        let tol = &self.tolerances;
        let pose = g.forward(q);
        let target = self.target(&pose.tip, &pose.base, motion, rcm);
        let mut x = stack(&pose.tip, &pose.base);
        let mut dq = MotorVector::zeros();
        let mut iterations = iterations_so_far;
        let zero = |status, iterations| RcmStep { dq: MotorVector::zeros(), status, halvings: depth, iterations, mid_step_rcm_error: f64::NAN };
        for _ in 0..tol.max_iterations {
            iterations += 1;
            let j = g.jacobian(&(q + dq));
            // J⁺ = (JᵀJ)⁻¹Jᵀ: J has full column rank over the travel (no singularity, §2.2.1).
            let jt = j.transpose();
            let normal: Matrix5<f64> = jt * j;
            let Some(chol) = normal.cholesky() else {
                return zero(RcmStepStatus::NotConverged, iterations);
            };
            dq += chol.solve(&(jt * (target - x)));
            let q_new = q + dq;
            if !g.within_travel(&q_new) {
                return zero(RcmStepStatus::Unreachable, iterations);
            }
            let p = g.forward(&q_new);
            x = stack(&p.tip, &p.base);
            if (target - x).norm() <= tol.eps1 {
                let mid = g.forward(&(q + dq * 0.5));
                let e_mid = rcm_error(&mid.tip, &mid.base, rcm).max(rcm_error(&p.tip, &p.base, rcm));
                if e_mid > tol.eps2 {
                    if depth < tol.max_halving_depth {
                        return self.step_at_depth(q, motion.halved(), rcm, depth + 1, iterations);
                    }
                    return zero(RcmStepStatus::RcmErrorTooLarge, iterations);
                }
                return RcmStep { dq, status: RcmStepStatus::Accepted, halvings: depth, iterations, mid_step_rcm_error: e_mid };
            }
        }
        zero(RcmStepStatus::NotConverged, iterations)
    }
}
