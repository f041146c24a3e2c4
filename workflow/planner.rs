//! Autonomous planners: each turns a goal (a pose, a pivot, an advance) into the same master
//! input an operator's joystick would produce (SPEC §4), so the controller and its limits treat
//! planned and manual motion alike.

use crate::control::needle_frame;
use devices::NeedlePose;
use nalgebra::Vector3;

/// Speed toward a goal `error` away that a rate-limited axis can still stop from:
/// min(v_max, √(2·a·|e|)·margin, gain·|e|), with the sign of the error.
pub fn approach_speed(error: f64, v_max: f64, a_max: f64, gain: f64) -> f64 {
    let e = error.abs();
    let brake = (2.0 * a_max * e).sqrt() * 0.7;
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

/// Speed bounds the planner plans with (it never asks for more than the limiter allows).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannerLimits {
    pub translation_speed: f64,
    pub translation_accel: f64,
    pub rotation_speed: f64,
    pub rotation_accel: f64,
}

const POSITION_GAIN: f64 = 20.0;
const ANGLE_GAIN: f64 = 20.0;

/// One cycle of the pose planner; returns the input and whether the goal is reached.
pub fn plan_pose(pose: &NeedlePose, goal: &PoseGoal, limits: &PlannerLimits, arrival: &Arrival) -> ([f64; 5], bool) {
    let mut m = [0.0; 5];
    // Rotation that turns the current axis into the goal axis.
    let w = pose.axis.cross(&goal.axis);
    let angle = w.norm().asin();
    if angle > arrival.angle {
        let w = w.normalize() * angle;
        m[3] = approach_speed(w.x, limits.rotation_speed, limits.rotation_accel, ANGLE_GAIN);
        m[4] = approach_speed(w.y, limits.rotation_speed, limits.rotation_accel, ANGLE_GAIN);
        return (m, false);
    }
    let [e1, e2, e3] = needle_frame(&pose.axis);
    let d = goal.tip - pose.tip;
    let (x, y, z) = (d.dot(&e1), d.dot(&e2), d.dot(&e3));
    let lateral = (x * x + y * y).sqrt();
    if lateral > arrival.position {
        m[0] = approach_speed(x, limits.translation_speed, limits.translation_accel, POSITION_GAIN);
        m[1] = approach_speed(y, limits.translation_speed, limits.translation_accel, POSITION_GAIN);
        return (m, false);
    }
    if z.abs() > arrival.position {
        m[2] = approach_speed(z, limits.translation_speed, limits.translation_accel, POSITION_GAIN);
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
        m[3] = approach_speed(w.x, limits.rotation_speed, limits.rotation_accel, ANGLE_GAIN);
        m[4] = approach_speed(w.y, limits.rotation_speed, limits.rotation_accel, ANGLE_GAIN);
    }
    (m, angle)
}

/// RCM planner: advance (positive) or withdraw along the needle by `remaining` metres.
pub fn plan_advance(remaining: f64, limits: &PlannerLimits) -> [f64; 5] {
    [0.0, 0.0, approach_speed(remaining, limits.translation_speed, limits.translation_accel, POSITION_GAIN), 0.0, 0.0]
}
