//! The typed parameters of every fault kind: one struct per parameter shape, one
//! [`FaultParams`] variant per [`FaultKind`]. They are built once, when the catalogue loads or a
//! fault spec is parsed, from values by catalogue name checked against the ranges of
//! `specs/faults.toml`; the code that injects a fault reads named fields.

use super::FaultKind;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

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

/// Which rule of its [`ParamRange`] a value breaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RangeRule {
    Finite,
    Bounds,
    WholeNumber,
    NonZero,
}

/// A value refused by its range: the rule it breaks and the range, for the message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeViolation {
    pub rule: RangeRule,
    pub range: ParamRange,
}

impl std::fmt::Display for RangeViolation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let range = format!("[{}, {}]", self.range.min, self.range.max);
        match self.rule {
            RangeRule::Finite => write!(f, "must be a finite number in {range}"),
            RangeRule::Bounds => write!(f, "must be in {range}"),
            RangeRule::WholeNumber => write!(f, "must be a whole number in {range}"),
            RangeRule::NonZero => write!(f, "must be non-zero (in {range}): zero injects nothing"),
        }
    }
}

impl ParamRange {
    /// `value` if the range allows it, else the rule it breaks.
    pub fn check(&self, value: f64) -> Result<f64, RangeViolation> {
        let rule = if !value.is_finite() {
            Some(RangeRule::Finite)
        } else if value < self.min || value > self.max {
            Some(RangeRule::Bounds)
        } else if self.integer && value.fract() != 0.0 {
            Some(RangeRule::WholeNumber)
        } else if self.nonzero && value == 0.0 {
            Some(RangeRule::NonZero)
        } else {
            None
        };
        match rule {
            Some(rule) => Err(RangeViolation { rule, range: *self }),
            None => Ok(value),
        }
    }
}

/// What is wrong with a fault's parameter values (the fault and the file or flag are named by
/// the error around it).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamError {
    #[error("unknown parameter `{field}` (allowed: {allowed})")]
    Unknown { field: String, allowed: String },
    #[error("required parameter `{field}` has no value (give its default in `params`)")]
    Missing { field: &'static str },
    #[error("parameter `{field}` has no entry in `ranges`")]
    NoRange { field: &'static str },
    #[error("parameter `{field}` is a whole number from 0: its range needs `integer = true` and `min >= 0`")]
    NotAWholeNumberRange { field: &'static str },
    #[error("parameter `motor`: its range's max {max} is past the last motor ({last}: {})", devices::kinematics::MOTOR_NAMES.join(", "))]
    MotorRange { max: f64, last: usize },
    #[error("parameter `{field}` = {value}: {violation}{}", motor_names(field))]
    OutOfRange { field: &'static str, value: f64, violation: RangeViolation },
    #[error("parameters {fields}: at least one must be non-zero: all zero injects nothing")]
    AllZero { fields: String },
}

/// The motors' names after a refused motor index, so the message says which index is which.
fn motor_names(field: &str) -> String {
    if field == "motor" {
        format!(" ({})", devices::kinematics::MOTOR_NAMES.join(", "))
    } else {
        String::new()
    }
}

/// The rules a fault's parameter values must pass: its catalogue entry's ranges and
/// `any_nonzero` list.
pub struct ParamRules<'a> {
    pub ranges: &'a BTreeMap<String, ParamRange>,
    pub any_nonzero: &'a [String],
}

/// A fault's values by catalogue name with the rules they must pass: each field of the struct
/// being built reads its own value through it.
struct ParamSource<'a> {
    values: &'a BTreeMap<String, f64>,
    rules: &'a ParamRules<'a>,
}

impl ParamSource<'_> {
    /// The value of `field`: given, with a range, in that range.
    fn read<T: ParamValue>(&self, field: &'static str) -> Result<T, ParamError> {
        let value = *self.values.get(field).ok_or(ParamError::Missing { field })?;
        let range = self.rules.ranges.get(field).ok_or(ParamError::NoRange { field })?;
        if T::WHOLE_NUMBER && !(range.integer && range.min >= 0.0) {
            return Err(ParamError::NotAWholeNumberRange { field });
        }
        let last_motor = devices::kinematics::MOTOR_NAMES.len() - 1;
        if field == "motor" && range.max > last_motor as f64 {
            return Err(ParamError::MotorRange { max: range.max, last: last_motor });
        }
        range.check(value).map_err(|violation| ParamError::OutOfRange { field, value, violation })?;
        Ok(T::from_checked(value))
    }
}

/// A number type a parameter field may have.
trait ParamValue: Copy {
    const WHOLE_NUMBER: bool;
    /// From a value its range has allowed (a whole number from 0 where `WHOLE_NUMBER`).
    fn from_checked(value: f64) -> Self;
    fn to_f64(self) -> f64;
}

impl ParamValue for f64 {
    const WHOLE_NUMBER: bool = false;
    fn from_checked(value: f64) -> Self {
        value
    }
    fn to_f64(self) -> f64 {
        self
    }
}

impl ParamValue for usize {
    const WHOLE_NUMBER: bool = true;
    fn from_checked(value: f64) -> Self {
        value as usize
    }
    fn to_f64(self) -> f64 {
        self as f64
    }
}

/// A parameter struct: its fields by catalogue name, built from checked values.
trait ParamSet: Sized {
    /// The catalogue names of the fields.
    const NAMES: &'static [&'static str];
    fn read(source: &ParamSource) -> Result<Self, ParamError>;
    fn values(&self) -> Vec<(&'static str, f64)>;
}

/// A parameter struct and its [`ParamSet`]: `Name { field: type = "catalogue name", ... }`.
macro_rules! param_struct {
    ($(#[$doc:meta])* $name:ident { $($(#[$field_doc:meta])* $field:ident: $ty:ty = $key:literal),+ $(,)? }) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq)]
        pub struct $name {
            $($(#[$field_doc])* pub $field: $ty),+
        }

        impl ParamSet for $name {
            const NAMES: &'static [&'static str] = &[$($key),+];
            fn read(source: &ParamSource) -> Result<Self, ParamError> {
                Ok(Self { $($field: source.read::<$ty>($key)?),+ })
            }
            fn values(&self) -> Vec<(&'static str, f64)> {
                vec![$(($key, ParamValue::to_f64(self.$field))),+]
            }
        }
    };
}

param_struct! {
    /// A fault on one motor.
    OneMotor {
        /// The motor's index (a1, a2, b1, b2, s).
        motor: usize = "motor",
    }
}

param_struct! {
    /// A step in one motor's encoder reading.
    EncoderBias { motor: usize = "motor", bias_um: f64 = "bias_um" }
}

param_struct! {
    /// One motor's encoder reading drifting at a constant rate.
    EncoderDrift { motor: usize = "motor", rate_um_s: f64 = "rate_um_s" }
}

param_struct! {
    /// Gaussian noise on every encoder.
    EncoderNoise { sigma_um: f64 = "sigma_um" }
}

param_struct! {
    /// One motor running at a fixed speed.
    MotorRunaway { motor: usize = "motor", speed_mm_s: f64 = "speed_mm_s" }
}

param_struct! {
    /// A one-shot setpoint spike on one motor.
    CommandSpike { motor: usize = "motor", spike_um: f64 = "spike_um" }
}

param_struct! {
    /// A fault that lasts a while.
    Lasting { duration_s: f64 = "duration_s" }
}

param_struct! {
    /// Data arriving late.
    Late { delay_s: f64 = "delay_s" }
}

param_struct! {
    /// A noise burst on the B-scans.
    OctNoise {
        /// In grey levels.
        sigma_grey: f64 = "sigma",
    }
}

param_struct! {
    /// The reported tip depth biased shallower.
    DepthBias { bias_um: f64 = "bias_um" }
}

param_struct! {
    /// The eye translated over a while.
    EyeTranslate { dx_um: f64 = "dx_um", dy_um: f64 = "dy_um", dz_um: f64 = "dz_um", duration_s: f64 = "duration_s" }
}

param_struct! {
    /// The eye rotated about y through its centre over a while.
    EyeRotate { angle_deg: f64 = "angle_deg", duration_s: f64 = "duration_s" }
}

param_struct! {
    /// A spike on the master input.
    MasterSpike { magnitude_mm_s: f64 = "magnitude_mm_s", duration_s: f64 = "duration_s" }
}

param_struct! {
    /// Outliers among the hand-eye calibration's tip localizations.
    CalibrationOutliers { outlier_um: f64 = "outlier_um", count: usize = "count" }
}

param_struct! {
    /// A scenario misconfigured with this target depth.
    TargetDepth { target_depth_um: f64 = "target_depth_um" }
}

param_struct! {
    /// A chaos-proxy action on the link's datagrams.
    LinkChaos {
        /// The probability per datagram.
        rate: f64 = "rate",
        duration_s: f64 = "duration_s",
    }
}

/// The parameters of one fault, a variant per [`FaultKind`] of the same name.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultParams {
    EncoderBias(EncoderBias),
    EncoderDrift(EncoderDrift),
    EncoderFreeze(OneMotor),
    EncoderNoise(EncoderNoise),
    EncoderDropout(OneMotor),
    MotorStall(OneMotor),
    MotorRunaway(MotorRunaway),
    MotorSignFlip(OneMotor),
    CommandSpike(CommandSpike),
    CommandNan(OneMotor),
    LinkLoss(Lasting),
    LinkDelay(Late),
    ControlStall(Lasting),
    WatchdogKill,
    OctDropout,
    OctBlank,
    OctSaturate,
    OctNoise(OctNoise),
    OctLate(Late),
    PerceptionDepthBias(DepthBias),
    PerceptionWrongNeedle,
    EyeTranslate(EyeTranslate),
    EyeRotate(EyeRotate),
    MasterSpike(MasterSpike),
    ControllerRcmOff,
    CalibrationOutliers(CalibrationOutliers),
    ConfigTargetBelowRpe(TargetDepth),
    LinkCorrupt(LinkChaos),
    LinkForge(LinkChaos),
    LinkReplay(LinkChaos),
    LinkReorder(LinkChaos),
    ServerKill,
}

/// The catalogue names of the fields of `kind`'s parameter struct.
pub fn names(kind: FaultKind) -> &'static [&'static str] {
    match kind {
        FaultKind::EncoderBias => EncoderBias::NAMES,
        FaultKind::EncoderDrift => EncoderDrift::NAMES,
        FaultKind::EncoderNoise => EncoderNoise::NAMES,
        FaultKind::EncoderFreeze | FaultKind::EncoderDropout | FaultKind::MotorStall | FaultKind::MotorSignFlip | FaultKind::CommandNan => OneMotor::NAMES,
        FaultKind::MotorRunaway => MotorRunaway::NAMES,
        FaultKind::CommandSpike => CommandSpike::NAMES,
        FaultKind::LinkLoss | FaultKind::ControlStall => Lasting::NAMES,
        FaultKind::LinkDelay | FaultKind::OctLate => Late::NAMES,
        FaultKind::OctNoise => OctNoise::NAMES,
        FaultKind::PerceptionDepthBias => DepthBias::NAMES,
        FaultKind::EyeTranslate => EyeTranslate::NAMES,
        FaultKind::EyeRotate => EyeRotate::NAMES,
        FaultKind::MasterSpike => MasterSpike::NAMES,
        FaultKind::CalibrationOutliers => CalibrationOutliers::NAMES,
        FaultKind::ConfigTargetBelowRpe => TargetDepth::NAMES,
        FaultKind::LinkCorrupt | FaultKind::LinkForge | FaultKind::LinkReplay | FaultKind::LinkReorder => LinkChaos::NAMES,
        FaultKind::WatchdogKill
        | FaultKind::OctDropout
        | FaultKind::OctBlank
        | FaultKind::OctSaturate
        | FaultKind::PerceptionWrongNeedle
        | FaultKind::ControllerRcmOff
        | FaultKind::ServerKill => &[],
    }
}

impl FaultParams {
    /// `kind`'s parameters from `values` by catalogue name: every field given, no other name,
    /// each value in its range, and one of `any_nonzero` non-zero.
    pub fn build(kind: FaultKind, values: &BTreeMap<String, f64>, rules: &ParamRules) -> Result<Self, ParamError> {
        let names = names(kind);
        if let Some(unknown) = values.keys().find(|name| !names.contains(&name.as_str())) {
            let mut allowed = names.to_vec();
            allowed.sort_unstable();
            return Err(ParamError::Unknown { field: unknown.clone(), allowed: allowed.join(", ") });
        }
        let params = Self::read(kind, &ParamSource { values, rules })?;
        let all_zero = rules.any_nonzero.iter().all(|name| values.get(name).is_some_and(|v| *v == 0.0));
        if !rules.any_nonzero.is_empty() && all_zero {
            return Err(ParamError::AllZero { fields: rules.any_nonzero.join(", ") });
        }
        Ok(params)
    }

    fn read(kind: FaultKind, v: &ParamSource) -> Result<Self, ParamError> {
        Ok(match kind {
            FaultKind::EncoderBias => Self::EncoderBias(EncoderBias::read(v)?),
            FaultKind::EncoderDrift => Self::EncoderDrift(EncoderDrift::read(v)?),
            FaultKind::EncoderFreeze => Self::EncoderFreeze(OneMotor::read(v)?),
            FaultKind::EncoderNoise => Self::EncoderNoise(EncoderNoise::read(v)?),
            FaultKind::EncoderDropout => Self::EncoderDropout(OneMotor::read(v)?),
            FaultKind::MotorStall => Self::MotorStall(OneMotor::read(v)?),
            FaultKind::MotorRunaway => Self::MotorRunaway(MotorRunaway::read(v)?),
            FaultKind::MotorSignFlip => Self::MotorSignFlip(OneMotor::read(v)?),
            FaultKind::CommandSpike => Self::CommandSpike(CommandSpike::read(v)?),
            FaultKind::CommandNan => Self::CommandNan(OneMotor::read(v)?),
            FaultKind::LinkLoss => Self::LinkLoss(Lasting::read(v)?),
            FaultKind::LinkDelay => Self::LinkDelay(Late::read(v)?),
            FaultKind::ControlStall => Self::ControlStall(Lasting::read(v)?),
            FaultKind::WatchdogKill => Self::WatchdogKill,
            FaultKind::OctDropout => Self::OctDropout,
            FaultKind::OctBlank => Self::OctBlank,
            FaultKind::OctSaturate => Self::OctSaturate,
            FaultKind::OctNoise => Self::OctNoise(OctNoise::read(v)?),
            FaultKind::OctLate => Self::OctLate(Late::read(v)?),
            FaultKind::PerceptionDepthBias => Self::PerceptionDepthBias(DepthBias::read(v)?),
            FaultKind::PerceptionWrongNeedle => Self::PerceptionWrongNeedle,
            FaultKind::EyeTranslate => Self::EyeTranslate(EyeTranslate::read(v)?),
            FaultKind::EyeRotate => Self::EyeRotate(EyeRotate::read(v)?),
            FaultKind::MasterSpike => Self::MasterSpike(MasterSpike::read(v)?),
            FaultKind::ControllerRcmOff => Self::ControllerRcmOff,
            FaultKind::CalibrationOutliers => Self::CalibrationOutliers(CalibrationOutliers::read(v)?),
            FaultKind::ConfigTargetBelowRpe => Self::ConfigTargetBelowRpe(TargetDepth::read(v)?),
            FaultKind::LinkCorrupt => Self::LinkCorrupt(LinkChaos::read(v)?),
            FaultKind::LinkForge => Self::LinkForge(LinkChaos::read(v)?),
            FaultKind::LinkReplay => Self::LinkReplay(LinkChaos::read(v)?),
            FaultKind::LinkReorder => Self::LinkReorder(LinkChaos::read(v)?),
            FaultKind::ServerKill => Self::ServerKill,
        })
    }

    /// Every value by catalogue name, in name order (the order of `--fault` text and records).
    pub fn values(&self) -> BTreeMap<&'static str, f64> {
        let values = match self {
            Self::EncoderBias(p) => p.values(),
            Self::EncoderDrift(p) => p.values(),
            Self::EncoderNoise(p) => p.values(),
            Self::EncoderFreeze(p) | Self::EncoderDropout(p) | Self::MotorStall(p) | Self::MotorSignFlip(p) | Self::CommandNan(p) => p.values(),
            Self::MotorRunaway(p) => p.values(),
            Self::CommandSpike(p) => p.values(),
            Self::LinkLoss(p) | Self::ControlStall(p) => p.values(),
            Self::LinkDelay(p) | Self::OctLate(p) => p.values(),
            Self::OctNoise(p) => p.values(),
            Self::PerceptionDepthBias(p) => p.values(),
            Self::EyeTranslate(p) => p.values(),
            Self::EyeRotate(p) => p.values(),
            Self::MasterSpike(p) => p.values(),
            Self::CalibrationOutliers(p) => p.values(),
            Self::ConfigTargetBelowRpe(p) => p.values(),
            Self::LinkCorrupt(p) | Self::LinkForge(p) | Self::LinkReplay(p) | Self::LinkReorder(p) => p.values(),
            Self::WatchdogKill
            | Self::OctDropout
            | Self::OctBlank
            | Self::OctSaturate
            | Self::PerceptionWrongNeedle
            | Self::ControllerRcmOff
            | Self::ServerKill => Vec::new(),
        };
        values.into_iter().collect()
    }
}

/// The values as a JSON object by catalogue name (campaign results).
impl Serialize for FaultParams {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        self.values().serialize(serializer)
    }
}
