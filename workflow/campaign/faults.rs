//! Fault injection (SPEC §9): the catalogue of `specs/faults.toml`, the `ID[:k=v,...]@TRIGGER`
//! syntax of `--fault`, the schedule that fires faults at a time or a phase, and their effects on
//! the simulated devices, the links, the estimators, the controller and the clock.

use crate::control_core::control::Controller;
use devices::link::chaos::ChaosAction;
use devices::{MotorCommand, RobotFaults, RobotState};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

mod catalogue;
mod kind;
pub mod params;
#[cfg(test)]
mod tests;
mod timeline;

pub use catalogue::{load_catalogue, CatalogueError, FaultCatalogue, FaultDefinition, FAULTS_TOML};
pub use kind::FaultKind;
pub use params::{FaultParams, ParamError, ParamRange};
pub use timeline::{DueFault, FaultTimeline};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum FaultError {
    #[error("unknown fault id `{0}` (see specs/faults.toml)")]
    UnknownId(String),
    #[error("fault `{id}`: {problem}")]
    Param { id: String, problem: ParamError },
    #[error("fault `{id}`: parameter `{field}` = {value}: not a number")]
    NotANumber { id: String, field: String, value: String },
    #[error("fault spec `{0}`: expected ID[:key=value,...]@t=SECONDS or @phase=NAME+SECONDS")]
    Syntax(String),
    #[error("fault spec `{spec}`: unknown phase `{phase}`")]
    UnknownPhase { spec: String, phase: String },
    #[error("{file}: {problem}")]
    Catalogue { file: String, problem: CatalogueError },
}

/// When a fault fires.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Trigger {
    /// At this run time (s).
    Time { t: f64 },
    /// This many seconds after the supervisor enters the phase.
    Phase { phase: String, after: f64 },
}

impl std::fmt::Display for Trigger {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Trigger::Time { t } => write!(f, "t={t}"),
            Trigger::Phase { phase, after } => write!(f, "phase={phase}+{after}"),
        }
    }
}

/// A fault to inject: catalogue id, parameters (defaults filled in, checked against their
/// ranges) and trigger.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaultSpec {
    pub id: FaultKind,
    pub params: FaultParams,
    pub trigger: Trigger,
}

pub const PHASE_NAMES: [&str; 8] = ["approach", "trocar_registration", "rcm", "calibration", "awaiting_approval", "insertion", "hold", "retract"];

impl FaultSpec {
    /// Parse `ID[:key=value,...]@t=SECONDS` or `ID[:...]@phase=NAME+SECONDS`.
    pub fn parse(spec: &str, catalogue: &FaultCatalogue) -> Result<Self, FaultError> {
        let (head, trigger) = spec.split_once('@').ok_or_else(|| FaultError::Syntax(spec.into()))?;
        let (id, params_text) = match head.split_once(':') {
            Some((id, p)) => (id, Some(p)),
            None => (head, None),
        };
        let mut params = BTreeMap::new();
        if let Some(p) = params_text {
            for kv in p.split(',').filter(|s| !s.is_empty()) {
                let (k, v) = kv.split_once('=').ok_or_else(|| FaultError::Syntax(spec.into()))?;
                let value: f64 = v.trim().parse().map_err(|_| FaultError::NotANumber { id: id.into(), field: k.into(), value: v.into() })?;
                params.insert(k.trim().to_string(), value);
            }
        }
        let trigger = if let Some(t) = trigger.strip_prefix("t=") {
            let t: f64 = t.parse().map_err(|_| FaultError::Syntax(spec.into()))?;
            if !(t.is_finite() && t >= 0.0) {
                return Err(FaultError::Syntax(spec.into()));
            }
            Trigger::Time { t }
        } else if let Some(p) = trigger.strip_prefix("phase=") {
            let (phase, after) = match p.split_once('+') {
                Some((name, s)) => (name, s.parse::<f64>().map_err(|_| FaultError::Syntax(spec.into()))?),
                None => (p, 0.0),
            };
            if !PHASE_NAMES.contains(&phase) {
                return Err(FaultError::UnknownPhase { spec: spec.into(), phase: phase.into() });
            }
            if !(after.is_finite() && after >= 0.0) {
                return Err(FaultError::Syntax(spec.into()));
            }
            Trigger::Phase { phase: phase.into(), after }
        } else {
            return Err(FaultError::Syntax(spec.into()));
        };
        Self::new(id, params, trigger, catalogue)
    }

    /// `id`'s parameters: the catalogue's defaults with `overrides` by name, checked against the
    /// catalogue's ranges.
    pub fn new(id: &str, overrides: BTreeMap<String, f64>, trigger: Trigger, catalogue: &FaultCatalogue) -> Result<Self, FaultError> {
        let def = catalogue.get(id).ok_or_else(|| FaultError::UnknownId(id.into()))?;
        let mut values = def.params.clone();
        values.extend(overrides);
        let params = FaultParams::build(def.id, &values, &def.rules()).map_err(|problem| FaultError::Param { id: id.into(), problem })?;
        Ok(Self { id: def.id, params, trigger })
    }

    /// The parameters as `key=value,...` in name order (`--fault` text, recordings).
    pub fn params_text(&self) -> String {
        self.params.values().iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join(",")
    }

    /// The spec in `--fault` syntax.
    pub fn to_arg(&self) -> String {
        let p = self.params_text();
        if p.is_empty() {
            format!("{}@{}", self.id, self.trigger)
        } else {
            format!("{}:{}@{}", self.id, p, self.trigger)
        }
    }
}

/// What activating a fault asks the engine to do beyond the device state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FaultEffect {
    pub kill_watchdog: bool,
    pub control_stall: Option<f64>,
    /// Eye motion: translation (m), rotation vector (rad), over this many seconds.
    pub eye_motion: Option<(Vector3<f64>, Vector3<f64>, f64)>,
    /// A chaos-proxy action on the robot link's datagrams: its per-datagram rate, for this
    /// many seconds.
    pub link_chaos: Option<(ChaosAction, f64, f64)>,
    /// The robot server process dies.
    pub kill_server: bool,
}

/// The chaos-proxy action of a link fault.
pub fn link_chaos_action(kind: FaultKind) -> Option<ChaosAction> {
    match kind {
        FaultKind::LinkCorrupt => Some(ChaosAction::Corrupt),
        FaultKind::LinkForge => Some(ChaosAction::Forge),
        FaultKind::LinkReplay => Some(ChaosAction::Replay),
        FaultKind::LinkReorder => Some(ChaosAction::Reorder),
        FaultKind::EncoderBias
        | FaultKind::EncoderDrift
        | FaultKind::EncoderFreeze
        | FaultKind::EncoderNoise
        | FaultKind::EncoderDropout
        | FaultKind::MotorStall
        | FaultKind::MotorRunaway
        | FaultKind::MotorSignFlip
        | FaultKind::CommandSpike
        | FaultKind::CommandNan
        | FaultKind::LinkLoss
        | FaultKind::LinkDelay
        | FaultKind::ControlStall
        | FaultKind::WatchdogKill
        | FaultKind::OctDropout
        | FaultKind::OctBlank
        | FaultKind::OctSaturate
        | FaultKind::OctNoise
        | FaultKind::OctLate
        | FaultKind::PerceptionDepthBias
        | FaultKind::PerceptionWrongNeedle
        | FaultKind::EyeTranslate
        | FaultKind::EyeRotate
        | FaultKind::MasterSpike
        | FaultKind::ControllerRcmOff
        | FaultKind::CalibrationOutliers
        | FaultKind::ConfigTargetBelowRpe
        | FaultKind::ServerKill => None,
    }
}

/// Faults in force on the links, estimators and commands (device faults live in `SimRobot`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ActiveFaults {
    pub link_loss_until: f64,
    pub link_delay: f64,
    last_state: Option<RobotState>,
    delayed: std::collections::VecDeque<RobotState>,
    pub command_spike: Option<(usize, f64)>,
    pub command_nan: Option<usize>,
    pub oct_dropout: bool,
    pub oct_blank: bool,
    pub oct_saturate: bool,
    pub oct_noise: f64,
    pub oct_late: f64,
    pub depth_bias: f64,
    pub wrong_needle: bool,
    pub master_spike: f64,
    pub calibration_outliers: Option<(f64, usize)>,
}

impl ActiveFaults {
    /// Put `fault` into force now.
    ///
    /// `robot` are the simulated hardware's fault switches and `robot_time` the robot's clock now.
    pub fn activate(&mut self, fault: &FaultSpec, robot: &mut RobotFaults, robot_time: f64, controller: &mut Controller) -> FaultEffect {
        let mut effect = FaultEffect::default();
        let um = 1e-6;
        match fault.params {
            FaultParams::EncoderBias(p) => robot.encoder_bias[p.motor] += p.bias_um * um,
            FaultParams::EncoderDrift(p) => {
                robot.encoder_drift[p.motor] = p.rate_um_s * um;
                robot.drift_since = robot_time;
            }
            FaultParams::EncoderFreeze(p) => robot.encoder_freeze[p.motor] = true,
            FaultParams::EncoderNoise(p) => robot.encoder_noise = p.sigma_um * um,
            FaultParams::EncoderDropout(p) => robot.encoder_dropout[p.motor] = true,
            FaultParams::MotorStall(p) => robot.motor_stall[p.motor] = true,
            FaultParams::MotorRunaway(p) => robot.motor_runaway[p.motor] = p.speed_mm_s * 1e-3,
            FaultParams::MotorSignFlip(p) => robot.motor_sign_flip[p.motor] = true,
            FaultParams::CommandSpike(p) => self.command_spike = Some((p.motor, p.spike_um * um)),
            FaultParams::CommandNan(p) => self.command_nan = Some(p.motor),
            FaultParams::LinkLoss(p) => self.link_loss_until = robot_time + p.duration_s,
            FaultParams::LinkDelay(p) => self.link_delay = p.delay_s,
            FaultParams::LinkCorrupt(p) | FaultParams::LinkForge(p) | FaultParams::LinkReplay(p) | FaultParams::LinkReorder(p) => {
                effect.link_chaos = link_chaos_action(fault.id).map(|action| (action, p.rate, p.duration_s));
            }
            FaultParams::ServerKill => effect.kill_server = true,
            FaultParams::ControlStall(p) => effect.control_stall = Some(p.duration_s),
            FaultParams::WatchdogKill => effect.kill_watchdog = true,
            FaultParams::OctDropout => self.oct_dropout = true,
            FaultParams::OctBlank => self.oct_blank = true,
            FaultParams::OctSaturate => self.oct_saturate = true,
            FaultParams::OctNoise(p) => self.oct_noise = p.sigma_grey,
            FaultParams::OctLate(p) => self.oct_late = p.delay_s,
            FaultParams::PerceptionDepthBias(p) => self.depth_bias = p.bias_um * um,
            FaultParams::PerceptionWrongNeedle => self.wrong_needle = true,
            FaultParams::EyeTranslate(p) => {
                let d = Vector3::new(p.dx_um, p.dy_um, p.dz_um) * um;
                effect.eye_motion = Some((d, Vector3::zeros(), p.duration_s.max(1e-3)));
            }
            FaultParams::EyeRotate(p) => {
                let r = Vector3::y() * p.angle_deg.to_radians();
                effect.eye_motion = Some((Vector3::zeros(), r, p.duration_s.max(1e-3)));
            }
            FaultParams::MasterSpike(p) => self.master_spike = p.magnitude_mm_s * 1e-3,
            FaultParams::ControllerRcmOff => controller.rcm_constraint_disabled = true,
            FaultParams::CalibrationOutliers(p) => self.calibration_outliers = Some((p.outlier_um * um, p.count)),
            // Applied when the run is configured (SR-CONFIG at load).
            FaultParams::ConfigTargetBelowRpe(_) => {}
        }
        effect
    }

    /// Link faults on the state packet on its way to the controller and the watchdog.
    pub fn corrupt_state(&mut self, state: RobotState) -> RobotState {
        let out = if state.time < self.link_loss_until {
            // Lost packets: the receiver still holds the last one it got.
            self.last_state.unwrap_or(state)
        } else if self.link_delay > 0.0 {
            self.delayed.push_back(state);
            while self.delayed.len() > 1 && self.delayed.front().is_some_and(|s| s.time < state.time - self.link_delay) {
                self.delayed.pop_front();
            }
            self.delayed.front().copied().unwrap_or(state)
        } else {
            state
        };
        self.last_state = Some(out);
        out
    }

    /// Command corruption on its way from the controller to the gate (one-shot).
    pub fn corrupt_command(&mut self, command: &mut MotorCommand) {
        if let Some((motor, spike)) = self.command_spike.take() {
            command.setpoint[motor] += spike;
        }
        if let Some(motor) = self.command_nan.take() {
            command.setpoint[motor] = f64::NAN;
        }
    }
}
