//! The fault kinds of `specs/faults.toml`: one variant per catalogue id, so every place that
//! acts on a fault matches on all of them (no catch-all) and an id no code implements is refused
//! when the catalogue loads.

use serde::{Deserialize, Serialize};

/// One kind of injectable fault (SPEC §9). The serde form is the catalogue id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum FaultKind {
    #[serde(rename = "encoder.bias")]
    EncoderBias,
    #[serde(rename = "encoder.drift")]
    EncoderDrift,
    #[serde(rename = "encoder.freeze")]
    EncoderFreeze,
    #[serde(rename = "encoder.noise")]
    EncoderNoise,
    #[serde(rename = "encoder.dropout")]
    EncoderDropout,
    #[serde(rename = "motor.stall")]
    MotorStall,
    #[serde(rename = "motor.runaway")]
    MotorRunaway,
    #[serde(rename = "motor.sign_flip")]
    MotorSignFlip,
    #[serde(rename = "command.spike")]
    CommandSpike,
    #[serde(rename = "command.nan")]
    CommandNan,
    #[serde(rename = "link.loss")]
    LinkLoss,
    #[serde(rename = "link.delay")]
    LinkDelay,
    #[serde(rename = "control.stall")]
    ControlStall,
    #[serde(rename = "watchdog.kill")]
    WatchdogKill,
    #[serde(rename = "oct.dropout")]
    OctDropout,
    #[serde(rename = "oct.blank")]
    OctBlank,
    #[serde(rename = "oct.saturate")]
    OctSaturate,
    #[serde(rename = "oct.noise")]
    OctNoise,
    #[serde(rename = "oct.late")]
    OctLate,
    #[serde(rename = "perception.depth_bias")]
    PerceptionDepthBias,
    #[serde(rename = "perception.wrong_needle")]
    PerceptionWrongNeedle,
    #[serde(rename = "eye.translate")]
    EyeTranslate,
    #[serde(rename = "eye.rotate")]
    EyeRotate,
    #[serde(rename = "master.spike")]
    MasterSpike,
    #[serde(rename = "controller.rcm_off")]
    ControllerRcmOff,
    #[serde(rename = "calibration.outliers")]
    CalibrationOutliers,
    #[serde(rename = "config.target_below_rpe")]
    ConfigTargetBelowRpe,
    #[serde(rename = "link.corrupt")]
    LinkCorrupt,
    #[serde(rename = "link.forge")]
    LinkForge,
    #[serde(rename = "link.replay")]
    LinkReplay,
    #[serde(rename = "link.reorder")]
    LinkReorder,
    #[serde(rename = "server.kill")]
    ServerKill,
}

impl FaultKind {
    pub const ALL: [FaultKind; 32] = [
        FaultKind::EncoderBias,
        FaultKind::EncoderDrift,
        FaultKind::EncoderFreeze,
        FaultKind::EncoderNoise,
        FaultKind::EncoderDropout,
        FaultKind::MotorStall,
        FaultKind::MotorRunaway,
        FaultKind::MotorSignFlip,
        FaultKind::CommandSpike,
        FaultKind::CommandNan,
        FaultKind::LinkLoss,
        FaultKind::LinkDelay,
        FaultKind::ControlStall,
        FaultKind::WatchdogKill,
        FaultKind::OctDropout,
        FaultKind::OctBlank,
        FaultKind::OctSaturate,
        FaultKind::OctNoise,
        FaultKind::OctLate,
        FaultKind::PerceptionDepthBias,
        FaultKind::PerceptionWrongNeedle,
        FaultKind::EyeTranslate,
        FaultKind::EyeRotate,
        FaultKind::MasterSpike,
        FaultKind::ControllerRcmOff,
        FaultKind::CalibrationOutliers,
        FaultKind::ConfigTargetBelowRpe,
        FaultKind::LinkCorrupt,
        FaultKind::LinkForge,
        FaultKind::LinkReplay,
        FaultKind::LinkReorder,
        FaultKind::ServerKill,
    ];

    /// The catalogue id (`"encoder.bias"`, …).
    pub fn as_str(self) -> &'static str {
        match self {
            FaultKind::EncoderBias => "encoder.bias",
            FaultKind::EncoderDrift => "encoder.drift",
            FaultKind::EncoderFreeze => "encoder.freeze",
            FaultKind::EncoderNoise => "encoder.noise",
            FaultKind::EncoderDropout => "encoder.dropout",
            FaultKind::MotorStall => "motor.stall",
            FaultKind::MotorRunaway => "motor.runaway",
            FaultKind::MotorSignFlip => "motor.sign_flip",
            FaultKind::CommandSpike => "command.spike",
            FaultKind::CommandNan => "command.nan",
            FaultKind::LinkLoss => "link.loss",
            FaultKind::LinkDelay => "link.delay",
            FaultKind::ControlStall => "control.stall",
            FaultKind::WatchdogKill => "watchdog.kill",
            FaultKind::OctDropout => "oct.dropout",
            FaultKind::OctBlank => "oct.blank",
            FaultKind::OctSaturate => "oct.saturate",
            FaultKind::OctNoise => "oct.noise",
            FaultKind::OctLate => "oct.late",
            FaultKind::PerceptionDepthBias => "perception.depth_bias",
            FaultKind::PerceptionWrongNeedle => "perception.wrong_needle",
            FaultKind::EyeTranslate => "eye.translate",
            FaultKind::EyeRotate => "eye.rotate",
            FaultKind::MasterSpike => "master.spike",
            FaultKind::ControllerRcmOff => "controller.rcm_off",
            FaultKind::CalibrationOutliers => "calibration.outliers",
            FaultKind::ConfigTargetBelowRpe => "config.target_below_rpe",
            FaultKind::LinkCorrupt => "link.corrupt",
            FaultKind::LinkForge => "link.forge",
            FaultKind::LinkReplay => "link.replay",
            FaultKind::LinkReorder => "link.reorder",
            FaultKind::ServerKill => "server.kill",
        }
    }

    /// The kind of catalogue id `id`, if it is one.
    pub fn from_id(id: &str) -> Option<FaultKind> {
        FaultKind::ALL.into_iter().find(|k| k.as_str() == id)
    }
}

impl std::fmt::Display for FaultKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_round_trips_through_its_id() {
        for kind in FaultKind::ALL {
            assert_eq!(FaultKind::from_id(kind.as_str()), Some(kind));
            assert_eq!(serde_json::to_value(kind).expect("serialises"), serde_json::Value::String(kind.as_str().into()));
        }
        assert_eq!(FaultKind::from_id("encoder.nothing"), None);
    }

    /// The built-in catalogue has an entry for every kind, each once; a catalogue naming a
    /// fault no code implements, or one twice, is refused when it loads.
    #[test]
    fn the_catalogue_covers_every_kind_and_refuses_unknown_or_repeated_ids() {
        let catalogue = crate::campaign::faults::FaultCatalogue::builtin();
        for kind in FaultKind::ALL {
            assert_eq!(catalogue.fault.iter().filter(|f| f.id == kind).count(), 1, "{kind}");
        }
        assert_eq!(catalogue.fault.len(), FaultKind::ALL.len());
        let text = crate::campaign::faults::FAULTS_TOML;
        let unknown = text.replacen("id = \"encoder.bias\"", "id = \"encoder.tilt\"", 1);
        let error = crate::campaign::faults::FaultCatalogue::from_toml_str(&unknown).expect_err("unknown id").to_string();
        assert!(error.contains("encoder.tilt"), "{error}");
        let repeated = text.replacen("id = \"encoder.drift\"", "id = \"encoder.bias\"", 1);
        let error = crate::campaign::faults::FaultCatalogue::from_toml_str(&repeated).expect_err("repeated id").to_string();
        assert!(error.contains("listed twice"), "{error}");
    }
}
