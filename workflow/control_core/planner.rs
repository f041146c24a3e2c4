//! Autonomous planners: each turns a goal (a pose, a pivot, an advance) into the same master
//! input an operator's joystick would produce (SPEC §4), so the controller and its limits treat
//! planned and manual motion alike.

use crate::control_core::control::needle_frame;
use devices::NeedlePose;
use nalgebra::Vector3;

/// Speed toward a goal `error` away that a rate-limited axis can still stop from:
/// min(v_max, √(2·a·|e|)·brake_margin, gain·|e|), with the sign of the error.
pub fn approach_speed(error: f64, v_max: f64, a_max: f64, gain: f64, brake_margin: f64) -> f64 {
    let e = error.abs();
    let brake = (2.0 * a_max * e).sqrt() * brake_margin;
    (v_max.min(brake).min(gain * e)).copysign(error)
}

/// Per-axis tolerances for "arrived".
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arrival {
    pub position: f64,
    pub angle: f64,
}

/// Free-motion planner to a goal pose (tip + axis) outside the eye: first align the axis, then
/// bring the needle line through the goal tip laterally, then move along the axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseGoal {
    pub tip: Vector3<f64>,
    pub axis: Vector3<f64>,
}

/// Speed bounds the planner plans with (it never asks for more than the limiter allows), and
/// its gains (`specs/workflow.toml` `[planner]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannerLimits {
    pub translation_speed: f64,
    pub translation_accel: f64,
    pub rotation_speed: f64,
    pub rotation_accel: f64,
    /// 1/s: translation speed per metre of remaining error.
    pub position_gain: f64,
    /// 1/s: angular speed per radian of remaining error.
    pub angle_gain: f64,
    /// Fraction of the braking speed planned with.
    pub brake_margin: f64,
}

impl PlannerLimits {
    /// [`approach_speed`] of a translation `error` (m) away.
    pub fn translation_speed_towards(&self, error: f64) -> f64 {
        approach_speed(error, self.translation_speed, self.translation_accel, self.position_gain, self.brake_margin)
    }

    /// [`approach_speed`] of a rotation `error` (rad) away.
    pub fn rotation_speed_towards(&self, error: f64) -> f64 {
        approach_speed(error, self.rotation_speed, self.rotation_accel, self.angle_gain, self.brake_margin)
    }
}

/// One cycle of the pose planner; returns the input and whether the goal is reached.
pub fn plan_pose(pose: &NeedlePose, goal: &PoseGoal, limits: &PlannerLimits, arrival: &Arrival) -> ([f64; 5], bool) {
    let mut m = [0.0; 5];
    // Rotation that turns the current axis into the goal axis.
    let w = pose.axis.cross(&goal.axis);
    let angle = w.norm().asin();
    if angle > arrival.angle {
        let w = w.normalize() * angle;
        m[3] = limits.rotation_speed_towards(w.x);
        m[4] = limits.rotation_speed_towards(w.y);
        return (m, false);
    }
    let [e1, e2, e3] = needle_frame(&pose.axis);
    let d = goal.tip - pose.tip;
    let (x, y, z) = (d.dot(&e1), d.dot(&e2), d.dot(&e3));
    let lateral = (x * x + y * y).sqrt();
    if lateral > arrival.position {
        m[0] = limits.translation_speed_towards(x);
        m[1] = limits.translation_speed_towards(y);
        return (m, false);
    }
    if z.abs() > arrival.position {
        m[2] = limits.translation_speed_towards(z);
        return (m, false);
    }
    (m, true)
}

/// RCM planner: pivot the needle about the RCM until its axis points at `aim`, returning the
/// input and the remaining angle (rad).
pub fn plan_pivot_towards(pose: &NeedlePose, rcm: &Vector3<f64>, aim: &Vector3<f64>, limits: &PlannerLimits) -> ([f64; 5], f64) {
    let desired = (aim - rcm).normalize();
    let w = pose.axis.cross(&desired);
    let angle = w.norm().asin();
    let mut m = [0.0; 5];
    if angle > 0.0 {
        let w = w.normalize() * angle;
        m[3] = limits.rotation_speed_towards(w.x);
        m[4] = limits.rotation_speed_towards(w.y);
    }
    (m, angle)
}

/// RCM planner: advance (positive) or withdraw along the needle by `remaining` metres.
pub fn plan_advance(remaining: f64, limits: &PlannerLimits) -> [f64; 5] {
    [0.0, 0.0, limits.translation_speed_towards(remaining), 0.0, 0.0]
}
