//! `specs/limits.toml`: the control and safety limits (SPEC §4, §8), validated at load
//! (SR-CONFIG). The controller and the watchdog each hold their own validated copy.

use devices::config::{load_toml, parse_toml, ConfigError, Validator};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const DEFAULT_LIMITS_TOML: &str = include_str!("../../specs/limits.toml");

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ControlLimits {
    pub rate_hz: f64,
    pub eps1: f64,
    pub eps2: f64,
    pub max_halving_depth: u32,
    pub max_iterations: u32,
    pub kappa: f64,
    pub rcm_tolerance: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SpeedLimits {
    pub tip_outside: f64,
    pub tip_inside: f64,
    pub rotation_deg_s: f64,
    pub slider_insertion: f64,
    pub retract: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AccelLimits {
    pub translation: f64,
    pub rotation_deg_s2: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SafetyLimits {
    pub rcm_warning_fraction: f64,
    pub speed_tolerance: f64,
    pub speed_cycles: u32,
    pub accel_tolerance: f64,
    pub depth_tolerance: f64,
    pub rpe_margin: f64,
    pub min_height_above_ilm: f64,
    pub blind_advance: f64,
    pub estimate_max_age: f64,
    pub tracking_tolerance: f64,
    pub tracking_cycles: u32,
    pub plausible_step: f64,
    pub state_deadline: f64,
    pub loop_deadline: f64,
    pub perception_deadline: f64,
    pub heartbeat_timeout: f64,
    pub consistency_tolerance: f64,
    /// SR-CONSIST: largest disagreement (m) between a perception result's depth and its own tip
    /// and ILM height (depth = tip z − ILM z, Eq. 5.9 in frame O). A result that contradicts
    /// itself is wrong somewhere, whichever of its fields the controller would use.
    #[serde(default = "default_depth_agreement_tolerance")]
    pub depth_agreement_tolerance: f64,
    /// SR-CONSIST: consecutive volumes that perception refuses because the needle in view is
    /// not its CAD model (`Rejection::NeedleModelMismatch`) before the model is taken as wrong.
    /// More than one, so an isolated mismatch (a thin needle's radius poorly resolved in one
    /// volume: the microcannula's 32G thin part, 2–6 of 84 volumes a run) only drops the volume.
    #[serde(default = "default_model_mismatch_volumes")]
    pub model_mismatch_volumes: u32,
    pub calibration_max_mean: f64,
    pub calibration_max_max: f64,
    /// SR-CAL: largest change of the ILM height under the tip between the first capture of the
    /// hand-eye calibration and the capture back at the same tip position (eye motion).
    pub calibration_max_eye_motion: f64,
    /// SR-SPEED: span (s) of the encoder finite difference behind every speed. Longer spans
    /// shrink the encoder-quantisation deadband (2·e/T) at the cost of detection latency.
    #[serde(default = "default_speed_window")]
    pub speed_window: f64,
    /// SR-ACCEL: span (s) between the two windowed speeds whose difference is an acceleration.
    #[serde(default = "default_accel_window")]
    pub accel_window: f64,
    /// SR-PLAUS: consecutive robot packets that may be lost before the stream is implausible.
    #[serde(default = "default_max_lost_packets")]
    pub max_lost_packets: u32,
    /// SR-MODE: largest change (m) of a motor that a mode forbids to move, to absorb
    /// floating-point round-off in controllers that recompute the frozen setpoints.
    #[serde(default = "default_mode_tolerance")]
    pub mode_tolerance: f64,
    /// SR-BLIND: slider advance (m) still accepted while the depth estimate is stale (PID settling).
    #[serde(default = "default_stale_advance_deadband")]
    pub stale_advance_deadband: f64,
    /// SR-CONSIST / SR-DEPTH: seconds of kinematic history kept to match an OCT acquisition time.
    #[serde(default = "default_consistency_history")]
    pub consistency_history: f64,
    /// SR-PLAUS: commanded travel (m) of a motor with a bit-identical encoder reading after which
    /// the encoder is taken as frozen (or the motor as stalled).
    #[serde(default = "default_frozen_travel")]
    pub frozen_travel: f64,
    /// SR-PLAUS: travel (m) a motor's drive may issue (`RobotState::drive_travel`) while its
    /// encoder reads bit-identical before the encoder is taken as frozen or the carriage as
    /// stalled.
    #[serde(default = "default_drive_frozen_travel")]
    pub drive_frozen_travel: f64,
    /// SR-RCM: d_rcm (m) above which the RCM control is taken as not holding, long before ε.
    #[serde(default = "default_rcm_holding_tolerance")]
    pub rcm_holding_tolerance: f64,
    /// SR-CONSIST: displacement of the trocar (m), inferred from the retina's motion in the OCT,
    /// at which eye rotation trips.
    #[serde(default = "default_trocar_motion_tolerance")]
    pub trocar_motion_tolerance: f64,
    /// SR-CONSIST: a trocar displacement beyond the tolerance by this many of its standard
    /// deviations trips even when the registration is too coarse to resolve half the tolerance.
    #[serde(default = "default_trocar_motion_sigmas")]
    pub trocar_motion_sigmas: f64,
    /// SR-CONSIST: the retina's radius of curvature assumed to turn its motion in the OCT into a
    /// rotation of the globe (m).
    #[serde(default = "default_retina_radius")]
    pub retina_radius: f64,
}

fn default_drive_frozen_travel() -> f64 {
    1e-6
}
fn default_rcm_holding_tolerance() -> f64 {
    30e-6
}
fn default_trocar_motion_tolerance() -> f64 {
    100e-6
}
fn default_trocar_motion_sigmas() -> f64 {
    3.0
}
fn default_retina_radius() -> f64 {
    11e-3
}

fn default_depth_agreement_tolerance() -> f64 {
    5e-6
}
fn default_model_mismatch_volumes() -> u32 {
    3
}

fn default_speed_window() -> f64 {
    0.020
}
fn default_accel_window() -> f64 {
    0.050
}
fn default_max_lost_packets() -> u32 {
    2
}
fn default_mode_tolerance() -> f64 {
    1.0e-9
}
fn default_stale_advance_deadband() -> f64 {
    1.0e-6
}
fn default_consistency_history() -> f64 {
    10.0
}
fn default_frozen_travel() -> f64 {
    5.0e-6
}

/// Unsupervised displacement each phase allows while the watchdog acts on stale information
/// (m): what the timing deadlines are derived from ([`crate::budget`]).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MotionBudget {
    pub free: f64,
    pub rcm: f64,
    pub insertion: f64,
    pub hold: f64,
    pub retract: f64,
}

impl Default for MotionBudget {
    fn default() -> Self {
        Self { free: 50e-6, rcm: 10e-6, insertion: 2e-6, hold: 2e-6, retract: 5e-6 }
    }
}

impl MotionBudget {
    pub fn get(&self, mode: devices::MotionMode) -> f64 {
        use devices::MotionMode::*;
        match mode {
            Free => self.free,
            Rcm => self.rcm,
            Insertion => self.insertion,
            Hold => self.hold,
            Retract => self.retract,
        }
    }
}

/// Everything `specs/limits.toml` holds.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    pub control: ControlLimits,
    pub speed: SpeedLimits,
    pub accel: AccelLimits,
    pub safety: SafetyLimits,
    #[serde(default)]
    pub motion_budget: MotionBudget,
}

impl Limits {
    pub fn builtin() -> Self {
        Self::from_toml_str(Path::new("specs/limits.toml"), DEFAULT_LIMITS_TOML).expect("the embedded specs/limits.toml is valid (checked by tests)")
    }

    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let l: Limits = load_toml(path)?;
        l.validate(path)?;
        Ok(l)
    }

    pub fn from_toml_str(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let l: Limits = parse_toml(path, text)?;
        l.validate(path)?;
        Ok(l)
    }

    /// Check every value against its range and the relations between values, table by table;
    /// the first failure is returned, naming its key.
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let v = Validator::new(path);
        self.validate_control(&v)?;
        self.validate_speed_and_accel(&v)?;
        self.validate_safety(&v)?;
        self.validate_motion_budget(&v)
    }

    /// `[control]`: the controller's rate, solver tolerances and RCM tolerance.
    fn validate_control(&self, v: &Validator<'_>) -> Result<(), ConfigError> {
        let c = &self.control;
        v.range("control.rate_hz", c.rate_hz, 50.0, 2000.0, "Hz")?;
        v.range("control.eps1", c.eps1, 1e-8, 1e-4, "m")?;
        v.range("control.eps2", c.eps2, 1e-8, 1e-4, "m")?;
        v.range("control.max_halving_depth", c.max_halving_depth as f64, 0.0, 16.0, "")?;
        v.range("control.max_iterations", c.max_iterations as f64, 1.0, 100.0, "")?;
        // Eq. 2.13 scales the RCM tolerance by kappa: 0 leaves no tolerance at all.
        v.positive("control.kappa", c.kappa, 1.0, "")?;
        v.positive("control.rcm_tolerance", c.rcm_tolerance, 5e-3, "m")?;
        Ok(())
    }

    /// `[speed]` and `[accel]`: the motion limits.
    fn validate_speed_and_accel(&self, v: &Validator<'_>) -> Result<(), ConfigError> {
        let s = &self.speed;
        v.positive("speed.tip_outside", s.tip_outside, 0.02, "m/s")?;
        v.positive("speed.tip_inside", s.tip_inside, 0.005, "m/s")?;
        v.require(s.tip_inside <= s.tip_outside, "speed.tip_inside", s.tip_inside, "must not exceed speed.tip_outside")?;
        v.positive("speed.rotation_deg_s", s.rotation_deg_s, 90.0, "deg/s")?;
        v.positive("speed.slider_insertion", s.slider_insertion, 0.002, "m/s")?;
        v.positive("speed.retract", s.retract, 0.005, "m/s")?;
        let a = &self.accel;
        v.positive("accel.translation", a.translation, 1.0, "m/s^2")?;
        v.positive("accel.rotation_deg_s2", a.rotation_deg_s2, 3600.0, "deg/s^2")?;
        Ok(())
    }

    /// `[safety]`: the watchdog's thresholds, deadlines and tolerances.
    fn validate_safety(&self, v: &Validator<'_>) -> Result<(), ConfigError> {
        let f = &self.safety;
        v.range("safety.rcm_warning_fraction", f.rcm_warning_fraction, 0.0, 1.0, "")?;
        v.range("safety.speed_tolerance", f.speed_tolerance, 0.0, 1.0, "(fraction)")?;
        v.range("safety.speed_cycles", f.speed_cycles as f64, 1.0, 1000.0, "cycles")?;
        v.range("safety.accel_tolerance", f.accel_tolerance, 0.0, 10.0, "(fraction)")?;
        v.positive("safety.depth_tolerance", f.depth_tolerance, 100e-6, "m")?;
        v.range("safety.rpe_margin", f.rpe_margin, 0.0, 200e-6, "m")?;
        v.range("safety.min_height_above_ilm", f.min_height_above_ilm, 0.0, 2e-3, "m")?;
        v.positive("safety.blind_advance", f.blind_advance, 200e-6, "m")?;
        v.positive("safety.estimate_max_age", f.estimate_max_age, 60.0, "s")?;
        v.positive("safety.tracking_tolerance", f.tracking_tolerance, 1e-3, "m")?;
        v.range("safety.tracking_cycles", f.tracking_cycles as f64, 1.0, 10_000.0, "cycles")?;
        v.positive("safety.plausible_step", f.plausible_step, 1e-3, "m")?;
        v.positive("safety.state_deadline", f.state_deadline, 1.0, "s")?;
        v.positive("safety.loop_deadline", f.loop_deadline, 1.0, "s")?;
        v.positive("safety.perception_deadline", f.perception_deadline, 60.0, "s")?;
        v.positive("safety.heartbeat_timeout", f.heartbeat_timeout, 1.0, "s")?;
        v.positive("safety.consistency_tolerance", f.consistency_tolerance, 1e-3, "m")?;
        v.positive("safety.depth_agreement_tolerance", f.depth_agreement_tolerance, 1e-4, "m")?;
        v.range("safety.model_mismatch_volumes", f.model_mismatch_volumes as f64, 1.0, 100.0, "volumes")?;
        v.positive("safety.calibration_max_mean", f.calibration_max_mean, 1e-3, "m")?;
        v.positive("safety.calibration_max_max", f.calibration_max_max, 1e-3, "m")?;
        v.positive("safety.calibration_max_eye_motion", f.calibration_max_eye_motion, 1e-3, "m")?;
        v.require(
            f.calibration_max_max >= f.calibration_max_mean,
            "safety.calibration_max_max",
            f.calibration_max_max,
            "must be >= safety.calibration_max_mean",
        )?;
        v.positive("safety.speed_window", f.speed_window, 1.0, "s")?;
        v.positive("safety.accel_window", f.accel_window, 2.0, "s")?;
        v.range("safety.max_lost_packets", f.max_lost_packets as f64, 0.0, 1000.0, "packets")?;
        v.range("safety.mode_tolerance", f.mode_tolerance, 0.0, 1e-6, "m")?;
        v.range("safety.stale_advance_deadband", f.stale_advance_deadband, 0.0, 20e-6, "m")?;
        v.positive("safety.consistency_history", f.consistency_history, 120.0, "s")?;
        v.positive("safety.frozen_travel", f.frozen_travel, 1e-3, "m")?;
        v.positive("safety.drive_frozen_travel", f.drive_frozen_travel, 1e-3, "m")?;
        v.positive("safety.rcm_holding_tolerance", f.rcm_holding_tolerance, 5e-3, "m")?;
        v.require(
            f.rcm_holding_tolerance < self.control.rcm_tolerance,
            "safety.rcm_holding_tolerance",
            f.rcm_holding_tolerance,
            "must be < control.rcm_tolerance (the RCM must be seen not holding before ε)",
        )?;
        v.positive("safety.trocar_motion_tolerance", f.trocar_motion_tolerance, 1e-3, "m")?;
        v.range("safety.trocar_motion_sigmas", f.trocar_motion_sigmas, 1.0, 10.0, "standard deviations")?;
        v.range("safety.retina_radius", f.retina_radius, 8e-3, 15e-3, "m")?;
        Ok(())
    }

    /// `[motion_budget]`: each mode's budget, and that the longest interval the watchdog may act on
    /// stale information keeps the uncontrolled motion within every budget.
    fn validate_motion_budget(&self, v: &Validator<'_>) -> Result<(), ConfigError> {
        let b = &self.motion_budget;
        let f = &self.safety;
        for (key, value) in [
            ("motion_budget.free", b.free),
            ("motion_budget.rcm", b.rcm),
            ("motion_budget.insertion", b.insertion),
            ("motion_budget.hold", b.hold),
            ("motion_budget.retract", b.retract),
        ] {
            v.positive(key, value, 1e-3, "m")?;
        }
        if let Some(broken) = crate::budget::first_broken(self) {
            let stale = crate::budget::stale_interval(self);
            let key = if stale == f.heartbeat_timeout {
                "safety.heartbeat_timeout"
            } else if stale == f.state_deadline {
                "safety.state_deadline"
            } else {
                "safety.loop_deadline"
            };
            v.require(
                false,
                key,
                stale,
                format!(
                    "moves the robot {:.2} um unsupervised in {:?} (budget {:.2} um at {:.3} mm/s): at most {:.2} ms",
                    broken.uncontrolled_motion * 1e6,
                    broken.mode,
                    broken.budget * 1e6,
                    broken.tolerated_speed * 1e3,
                    broken.allowed_stale * 1e3
                ),
            )?;
        }
        Ok(())
    }

    /// Control period Δt (s).
    pub fn period(&self) -> f64 {
        1.0 / self.control.rate_hz
    }

    pub fn rotation_speed(&self) -> f64 {
        self.speed.rotation_deg_s.to_radians()
    }

    pub fn rotation_accel(&self) -> f64 {
        self.accel.rotation_deg_s2.to_radians()
    }
}
