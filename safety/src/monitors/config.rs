//! SR-CONFIG: relations between limits, robot and scenario that no single key's range can
//! express — an impossible configuration is rejected before anything moves, with a clear
//! error naming the keys (SPEC §8).

use crate::limits::Limits;
use crate::requirement::{RequirementId, Trip};
use devices::RobotParams;

/// The scenario-level values the safety case depends on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScenarioSafety {
    /// Target depth below the ILM (m).
    pub target_depth: f64,
    /// Thinnest retina (ILM to RPE) expected at the target (m).
    pub retina_thickness: f64,
    /// Slider advance per insertion step between depth estimates (m).
    pub insertion_step: f64,
}

/// A configuration that cannot be run safely.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigViolation {
    #[error("target depth {value:e} m must be a finite depth below the ILM (> 0)")]
    TargetNotBelowIlm { value: f64 },
    #[error(
        "target depth {target:e} m + depth_tolerance {tolerance:e} m = {deepest:e} m exceeds retina thickness {thickness:e} m − rpe_margin {rpe_margin:e} m = {limit:e} m: the target lies at or below the RPE safety margin"
    )]
    TargetBelowRpeMargin { target: f64, tolerance: f64, deepest: f64, thickness: f64, rpe_margin: f64, limit: f64 },
    #[error("retina thickness {value:e} m must be finite and positive")]
    BadRetinaThickness { value: f64 },
    #[error("insertion step {value:e} m must be positive and ≤ safety.blind_advance {limit:e} m, or every step trips SR-BLIND")]
    InsertionStep { value: f64, limit: f64 },
    #[error("`{key}` = {value:e}: {reason} (bound {bound:e})")]
    Inconsistent { key: &'static str, value: f64, bound: f64, reason: &'static str },
}

impl ConfigViolation {
    /// The violation as an SR-CONFIG trip, for the record and the evidence report.
    pub fn to_trip(&self, cycle: u64, time: f64) -> Trip {
        let (measured, limit) = match *self {
            ConfigViolation::TargetNotBelowIlm { value } => (value, 0.0),
            ConfigViolation::TargetBelowRpeMargin { deepest, limit, .. } => (deepest, limit),
            ConfigViolation::BadRetinaThickness { value } => (value, 0.0),
            ConfigViolation::InsertionStep { value, limit } => (value, limit),
            ConfigViolation::Inconsistent { value, bound, .. } => (value, bound),
        };
        Trip { requirement: RequirementId::Config, cycle, time, measured, limit, message: crate::inline_text!("{self}") }
    }
}

/// Check a scenario's target against the retina and the depth limits:
/// `target + depth_tolerance ≤ thickness − rpe_margin`, `0 < step ≤ blind_advance`.
pub fn validate_scenario(limits: &Limits, scenario: &ScenarioSafety) -> Result<(), ConfigViolation> {
    let f = &limits.safety;
    if !(scenario.target_depth.is_finite() && scenario.target_depth > 0.0) {
        return Err(ConfigViolation::TargetNotBelowIlm { value: scenario.target_depth });
    }
    if !(scenario.retina_thickness.is_finite() && scenario.retina_thickness > 0.0) {
        return Err(ConfigViolation::BadRetinaThickness { value: scenario.retina_thickness });
    }
    let deepest = scenario.target_depth + f.depth_tolerance;
    let limit = scenario.retina_thickness - f.rpe_margin;
    if !(deepest <= limit) {
        return Err(ConfigViolation::TargetBelowRpeMargin {
            target: scenario.target_depth,
            tolerance: f.depth_tolerance,
            deepest,
            thickness: scenario.retina_thickness,
            rpe_margin: f.rpe_margin,
            limit,
        });
    }
    if !(scenario.insertion_step > 0.0 && scenario.insertion_step <= f.blind_advance) {
        return Err(ConfigViolation::InsertionStep { value: scenario.insertion_step, limit: f.blind_advance });
    }
    Ok(())
}

/// Check the limits against the robot and the control rate: deadlines no shorter than one
/// control period, a full-speed motor step that still looks plausible, windows that cover at
/// least a period, a history long enough for the slowest perception result, and a tracking
/// tolerance above the encoder's resolution.
pub fn validate_against_robot(limits: &Limits, robot: &RobotParams) -> Result<(), ConfigViolation> {
    let f = &limits.safety;
    let period = limits.period();
    let inconsistent = |key, value, bound, reason| Err(ConfigViolation::Inconsistent { key, value, bound, reason });
    if f.heartbeat_timeout < period {
        return inconsistent("safety.heartbeat_timeout", f.heartbeat_timeout, period, "shorter than one control period: the gate would always hold");
    }
    if f.state_deadline < period {
        return inconsistent("safety.state_deadline", f.state_deadline, period, "shorter than one control period");
    }
    if f.loop_deadline < period {
        return inconsistent("safety.loop_deadline", f.loop_deadline, period, "shorter than one control period");
    }
    let full_speed_step = robot.motors.max_speed * period;
    if f.plausible_step < full_speed_step * (1.0 - 1e-9) {
        return inconsistent(
            "safety.plausible_step",
            f.plausible_step,
            full_speed_step,
            "below one period at motor max_speed: nominal motion would look implausible",
        );
    }
    if f.speed_window < period {
        return inconsistent("safety.speed_window", f.speed_window, period, "shorter than one control period");
    }
    if f.accel_window < period {
        return inconsistent("safety.accel_window", f.accel_window, period, "shorter than one control period");
    }
    if f.consistency_history < f.perception_deadline {
        return inconsistent(
            "safety.consistency_history",
            f.consistency_history,
            f.perception_deadline,
            "shorter than the perception deadline: acquisition times would fall out of the history",
        );
    }
    let resolution = robot.motors.encoder_resolution;
    if f.tracking_tolerance <= 2.0 * resolution {
        return inconsistent("safety.tracking_tolerance", f.tracking_tolerance, 2.0 * resolution, "not above the encoder resolution");
    }
    if f.blind_advance <= f.stale_advance_deadband {
        return inconsistent("safety.blind_advance", f.blind_advance, f.stale_advance_deadband, "not above safety.stale_advance_deadband");
    }
    Ok(())
}
