//! Fault injection (SPEC §9): the catalogue of `specs/faults.toml`, the `ID[:k=v,...]@TRIGGER`
//! syntax of `--fault`, the schedule that fires faults at a time or a phase, and their effects on
//! the simulated devices, the links, the estimators, the controller and the clock.

use crate::control::Controller;
use devices::link::chaos::ChaosAction;
use devices::{MotorCommand, RobotFaults, RobotState};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

mod kind;

pub use kind::FaultKind;

pub const FAULTS_TOML: &str = include_str!("../specs/faults.toml");

/// One catalogue entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultDefinition {
    pub id: FaultKind,
    pub description: String,
    pub params: BTreeMap<String, f64>,
    /// Requirements expected to detect it (first = primary); empty: mitigated by design.
    pub detected_by: Vec<safety::RequirementId>,
    pub max_latency_ms: f64,
    pub phases: Vec<String>,
    /// A fault of the network link to a robot server (datagrams, the server process): it exists
    /// only in a run over the link with a chaos proxy in front of the server (a campaign case
    /// over the loopback link), so the all-faults expansion over the in-process robot skips it.
    #[serde(default)]
    pub link: bool,
    /// The allowed range of every parameter.
    #[serde(default)]
    pub ranges: BTreeMap<String, ParamRange>,
    /// Parameters of which at least one must be non-zero (all zero would inject nothing).
    #[serde(default)]
    pub any_nonzero: Vec<String>,
}

/// The allowed values of one fault parameter: `[min, max]`, optionally whole numbers only, or
/// excluding zero (a magnitude of zero injects nothing).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamRange {
    pub min: f64,
    pub max: f64,
    #[serde(default)]
    pub integer: bool,
    #[serde(default)]
    pub nonzero: bool,
}

impl ParamRange {
    /// Why `value` is outside the range, if it is.
    pub fn refusal(&self, value: f64) -> Option<String> {
        let range = format!("[{}, {}]", self.min, self.max);
        if !value.is_finite() {
            Some(format!("must be a finite number in {range}"))
        } else if value < self.min || value > self.max {
            Some(format!("must be in {range}"))
        } else if self.integer && value.fract() != 0.0 {
            Some(format!("must be a whole number in {range}"))
        } else if self.nonzero && value == 0.0 {
            Some(format!("must be non-zero (in {range}): zero injects nothing"))
        } else {
            None
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultCatalogue {
    pub fault: Vec<FaultDefinition>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum FaultError {
    #[error("unknown fault id `{0}` (see specs/faults.toml)")]
    UnknownId(String),
    #[error("fault `{id}`: unknown parameter `{key}` (allowed: {allowed})")]
    UnknownParam { id: String, key: String, allowed: String },
    #[error("fault `{id}`: parameter `{key}` = {value}: {reason}")]
    BadParam { id: String, key: String, value: String, reason: String },
    #[error("fault spec `{0}`: expected ID[:key=value,...]@t=SECONDS or @phase=NAME+SECONDS")]
    Syntax(String),
    #[error("fault spec `{spec}`: unknown phase `{phase}`")]
    UnknownPhase { spec: String, phase: String },
    #[error("specs/faults.toml: {0}")]
    Catalogue(String),
}

impl FaultCatalogue {
    pub fn builtin() -> Self {
        Self::from_toml_str(FAULTS_TOML).expect("the embedded specs/faults.toml is valid (checked by tests)")
    }

    pub fn from_toml_str(text: &str) -> Result<Self, FaultError> {
        let c: FaultCatalogue = toml::from_str(text).map_err(|e| FaultError::Catalogue(e.to_string()))?;
        for (i, f) in c.fault.iter().enumerate() {
            if c.fault[..i].iter().any(|other| other.id == f.id) {
                return Err(FaultError::Catalogue(format!("fault `{}` is listed twice", f.id)));
            }
            if f.link && link_chaos_action(f.id).is_none() && f.id != FaultKind::ServerKill {
                return Err(FaultError::Catalogue(format!("fault `{}`: marked `link = true` but no link fault of that id is implemented", f.id)));
            }
            for (key, default) in &f.params {
                let Some(range) = f.ranges.get(key) else {
                    return Err(FaultError::Catalogue(format!("fault `{}`: parameter `{key}` has no entry in `ranges`", f.id)));
                };
                if let Some(why) = range.refusal(*default) {
                    return Err(FaultError::Catalogue(format!("fault `{}`: the default `{key}` = {default} {why}", f.id)));
                }
            }
            if let Some(extra) = f.ranges.keys().find(|k| !f.params.contains_key(*k)) {
                return Err(FaultError::Catalogue(format!("fault `{}`: `ranges.{extra}` is not one of its parameters", f.id)));
            }
            if let Some(extra) = f.any_nonzero.iter().find(|k| !f.params.contains_key(*k)) {
                return Err(FaultError::Catalogue(format!("fault `{}`: `any_nonzero` names `{extra}`, not one of its parameters", f.id)));
            }
        }
        Ok(c)
    }

    /// The entry of catalogue id `id`.
    pub fn get(&self, id: &str) -> Option<&FaultDefinition> {
        self.fault.iter().find(|f| f.id.as_str() == id)
    }

    /// The entry of `kind`.
    pub fn definition(&self, kind: FaultKind) -> Option<&FaultDefinition> {
        self.fault.iter().find(|f| f.id == kind)
    }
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

/// A fault to inject: catalogue id, parameters (defaults filled in) and trigger.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultSpec {
    pub id: FaultKind,
    pub params: BTreeMap<String, f64>,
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
                let value: f64 =
                    v.trim().parse().map_err(|_| FaultError::BadParam { id: id.into(), key: k.into(), value: v.into(), reason: "not a number".into() })?;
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

    /// Validate `params` against the catalogue and fill in defaults.
    pub fn new(id: &str, params: BTreeMap<String, f64>, trigger: Trigger, catalogue: &FaultCatalogue) -> Result<Self, FaultError> {
        let def = catalogue.get(id).ok_or_else(|| FaultError::UnknownId(id.into()))?;
        let mut full = def.params.clone();
        for (k, v) in params {
            if !def.params.contains_key(&k) {
                return Err(FaultError::UnknownParam { id: id.into(), key: k, allowed: def.params.keys().cloned().collect::<Vec<_>>().join(", ") });
            }
            if let Some(why) = def.ranges.get(&k).and_then(|r| r.refusal(v)) {
                let why = if k == "motor" { format!("{why} (a1, a2, b1, b2, s)") } else { why };
                return Err(FaultError::BadParam { id: id.into(), key: k, value: v.to_string(), reason: why });
            }
            full.insert(k, v);
        }
        if !def.any_nonzero.is_empty() && def.any_nonzero.iter().all(|k| full.get(k).is_some_and(|v| *v == 0.0)) {
            return Err(FaultError::BadParam {
                id: id.into(),
                key: def.any_nonzero.join(", "),
                value: "0".into(),
                reason: "at least one must be non-zero: all zero injects nothing".into(),
            });
        }
        Ok(Self { id: def.id, params: full, trigger })
    }

    pub fn param(&self, key: &str) -> f64 {
        self.params.get(key).copied().unwrap_or(0.0)
    }

    fn motor(&self) -> usize {
        self.param("motor") as usize
    }

    pub fn params_text(&self) -> String {
        self.params.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join(",")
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

/// Faults waiting for their trigger and those that fired.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaultSchedule {
    waiting: Vec<FaultSpec>,
    /// (fault, activation time)
    pub fired: Vec<(FaultSpec, f64)>,
    phase_entered: BTreeMap<String, f64>,
}

impl FaultSchedule {
    pub fn new(faults: Vec<FaultSpec>) -> Self {
        Self { waiting: faults, fired: Vec::new(), phase_entered: BTreeMap::new() }
    }

    /// Faults whose trigger has come at `time` in `phase`.
    pub fn due(&mut self, time: f64, phase: &str) -> Vec<FaultSpec> {
        if self.waiting.is_empty() {
            return Vec::new();
        }
        self.phase_entered.entry(phase.to_string()).or_insert(time);
        let entered = &self.phase_entered;
        let (due, waiting): (Vec<FaultSpec>, Vec<FaultSpec>) = std::mem::take(&mut self.waiting).into_iter().partition(|f| match &f.trigger {
            Trigger::Time { t } => time >= *t,
            Trigger::Phase { phase: p, after } => entered.get(p).is_some_and(|start| time >= start + after),
        });
        self.waiting = waiting;
        for f in &due {
            self.fired.push((f.clone(), time));
        }
        due
    }

    pub fn pending(&self) -> &[FaultSpec] {
        &self.waiting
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
        match fault.id {
            FaultKind::EncoderBias => robot.encoder_bias[fault.motor()] += fault.param("bias_um") * um,
            FaultKind::EncoderDrift => {
                robot.encoder_drift[fault.motor()] = fault.param("rate_um_s") * um;
                robot.drift_since = robot_time;
            }
            FaultKind::EncoderFreeze => robot.encoder_freeze[fault.motor()] = true,
            FaultKind::EncoderNoise => robot.encoder_noise = fault.param("sigma_um") * um,
            FaultKind::EncoderDropout => robot.encoder_dropout[fault.motor()] = true,
            FaultKind::MotorStall => robot.motor_stall[fault.motor()] = true,
            FaultKind::MotorRunaway => robot.motor_runaway[fault.motor()] = fault.param("speed_mm_s") * 1e-3,
            FaultKind::MotorSignFlip => robot.motor_sign_flip[fault.motor()] = true,
            FaultKind::CommandSpike => self.command_spike = Some((fault.motor(), fault.param("spike_um") * um)),
            FaultKind::CommandNan => self.command_nan = Some(fault.motor()),
            FaultKind::LinkLoss => self.link_loss_until = robot_time + fault.param("duration_s"),
            FaultKind::LinkDelay => self.link_delay = fault.param("delay_s"),
            FaultKind::LinkCorrupt | FaultKind::LinkForge | FaultKind::LinkReplay | FaultKind::LinkReorder => {
                effect.link_chaos = link_chaos_action(fault.id).map(|action| (action, fault.param("rate"), fault.param("duration_s")));
            }
            FaultKind::ServerKill => effect.kill_server = true,
            FaultKind::ControlStall => effect.control_stall = Some(fault.param("duration_s")),
            FaultKind::WatchdogKill => effect.kill_watchdog = true,
            FaultKind::OctDropout => self.oct_dropout = true,
            FaultKind::OctBlank => self.oct_blank = true,
            FaultKind::OctSaturate => self.oct_saturate = true,
            FaultKind::OctNoise => self.oct_noise = fault.param("sigma"),
            FaultKind::OctLate => self.oct_late = fault.param("delay_s"),
            FaultKind::PerceptionDepthBias => self.depth_bias = fault.param("bias_um") * um,
            FaultKind::PerceptionWrongNeedle => self.wrong_needle = true,
            FaultKind::EyeTranslate => {
                let d = Vector3::new(fault.param("dx_um"), fault.param("dy_um"), fault.param("dz_um")) * um;
                effect.eye_motion = Some((d, Vector3::zeros(), fault.param("duration_s").max(1e-3)));
            }
            FaultKind::EyeRotate => {
                let r = Vector3::y() * fault.param("angle_deg").to_radians();
                effect.eye_motion = Some((Vector3::zeros(), r, fault.param("duration_s").max(1e-3)));
            }
            FaultKind::MasterSpike => self.master_spike = fault.param("magnitude_mm_s") * 1e-3,
            FaultKind::ControllerRcmOff => controller.rcm_constraint_disabled = true,
            FaultKind::CalibrationOutliers => self.calibration_outliers = Some((fault.param("outlier_um") * um, fault.param("count") as usize)),
            // Applied when the run is configured (SR-CONFIG at load).
            FaultKind::ConfigTargetBelowRpe => {}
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

/// Load an external catalogue (same schema), with the file in errors.
pub fn load_catalogue(path: &Path) -> Result<FaultCatalogue, FaultError> {
    let text = std::fs::read_to_string(path).map_err(|e| FaultError::Catalogue(format!("{}: {e}", path.display())))?;
    FaultCatalogue::from_toml_str(&text)
}
