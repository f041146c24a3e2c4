//! Scenarios (`specs/scenarios/*.toml`): what one run does — needle, retina, target depth,
//! perception mode, insertion and OCT settings, phase timeouts — validated at load (SR-CONFIG)
//! with the file, the key and the reason.

use devices::config::{load_toml, parse_toml, ConfigError, Validator};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The scenarios shipped in `specs/scenarios/`, embedded so `run` works from any directory.
pub const BUILTIN_SCENARIOS: [(&str, &str); 11] = [
    ("nominal", include_str!("../specs/scenarios/nominal.toml")),
    ("thin_retina", include_str!("../specs/scenarios/thin_retina.toml")),
    ("thick_retina", include_str!("../specs/scenarios/thick_retina.toml")),
    ("microcannula", include_str!("../specs/scenarios/microcannula.toml")),
    ("needle_41g", include_str!("../specs/scenarios/needle_41g.toml")),
    ("deep_target", include_str!("../specs/scenarios/deep_target.toml")),
    ("shallow_target", include_str!("../specs/scenarios/shallow_target.toml")),
    ("loop_15ms", include_str!("../specs/scenarios/loop_15ms.toml")),
    ("nominal_image", include_str!("../specs/scenarios/nominal_image.toml")),
    ("needle_41g_image", include_str!("../specs/scenarios/needle_41g_image.toml")),
    ("microcannula_image", include_str!("../specs/scenarios/microcannula_image.toml")),
];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PerceptionMode {
    /// Simulator ground truth plus a seeded error model, behind the estimator trait.
    Surrogate,
    /// Rendered OCT volumes through the perception pipeline.
    Image,
}

impl PerceptionMode {
    pub fn name(self) -> &'static str {
        match self {
            PerceptionMode::Surrogate => "surrogate",
            PerceptionMode::Image => "image",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InsertionSettings {
    pub step_um: f64,
    pub dwell_s: f64,
    pub standoff_um: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OctSettings {
    pub a_scans: usize,
    pub b_scans: usize,
    pub depth_px: usize,
    pub processing_latency_s: f64,
    /// The OCT engine's A-scan rate (Hz): a volume takes `a_scans × b_scans` A-scans. The
    /// built-in scenarios state it; a file without it gets the simulated engine's
    /// (`devices::oct::A_SCAN_RATE_HZ`, the thesis's 27 kHz).
    #[serde(default = "simulated_a_scan_rate")]
    pub a_scan_rate_hz: f64,
}

fn simulated_a_scan_rate() -> f64 {
    devices::oct::A_SCAN_RATE_HZ
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Timeouts {
    pub approach_s: f64,
    pub trocar_registration_s: f64,
    pub rcm_s: f64,
    pub calibration_s: f64,
    pub approval_s: f64,
    pub insertion_s: f64,
    pub hold_s: f64,
    pub retract_s: f64,
}

/// Error model of the surrogate estimator (defaults in code; overridable per scenario).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurrogateSettings {
    #[serde(default = "default_depth_sigma")]
    pub depth_sigma_um: f64,
    #[serde(default = "default_tip_sigma")]
    pub tip_sigma_um: f64,
}

fn default_depth_sigma() -> f64 {
    2.0
}
fn default_tip_sigma() -> f64 {
    3.0
}

/// The hand-eye calibration phase (SPEC §6): which micro-trajectory and which solver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationSettings {
    /// 1: 10 × 20 µm in X, then Z, then Y; 2: 5 × 20 µm in X, Z, Y, twice.
    #[serde(default = "default_trajectory")]
    pub trajectory: u8,
    /// "svdt", "qt" or "qkt".
    #[serde(default = "default_method")]
    pub method: perception::handeye::Method,
}

fn default_trajectory() -> u8 {
    1
}
fn default_method() -> perception::handeye::Method {
    perception::handeye::Method::Svdt
}

impl Default for CalibrationSettings {
    fn default() -> Self {
        Self { trajectory: default_trajectory(), method: default_method() }
    }
}

impl Default for SurrogateSettings {
    fn default() -> Self {
        Self { depth_sigma_um: default_depth_sigma(), tip_sigma_um: default_tip_sigma() }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    pub description: String,
    pub needle: String,
    pub target_depth_um: f64,
    pub depth_tolerance_um: f64,
    pub retina_thickness_um: f64,
    pub perception: PerceptionMode,
    /// How the image pipeline places a flexible needle's tip in the tissue: `encoder` (the
    /// default: the straight prediction) or `detector` (moved by the bend the learned detector's
    /// boxes measure).
    #[serde(default)]
    pub flexible_tip: crate::image_estimator::FlexibleTip,
    /// Overrides `control.rate_hz` of the limits file. The timing deadlines stay as the limits
    /// set them; the motion budget must still hold at this rate (two command intervals of motion
    /// count against it), else the run is refused.
    #[serde(default)]
    pub control_rate_hz: Option<f64>,
    /// Replaces the limits file's `[motion_budget]` (m) for this scenario: a slower loop moves the
    /// robot further between commands, and says so here rather than loosening anything quietly.
    #[serde(default)]
    pub motion_budget: Option<safety::limits::MotionBudget>,
    /// Error of the simulated robot mount against the nominal `T_WR` (m), which the controller
    /// does not know.
    #[serde(default)]
    pub mount_error_m: Option<[f64; 3]>,
    pub insertion: InsertionSettings,
    pub oct: OctSettings,
    pub timeouts: Timeouts,
    #[serde(default)]
    pub surrogate: SurrogateSettings,
    #[serde(default)]
    pub calibration: CalibrationSettings,
}

impl Scenario {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let s: Scenario = load_toml(path)?;
        s.validate(path)?;
        Ok(s)
    }

    pub fn from_toml_str(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let s: Scenario = parse_toml(path, text)?;
        s.validate(path)?;
        Ok(s)
    }

    /// A built-in scenario by name.
    pub fn builtin(name: &str) -> Option<(Self, &'static str)> {
        BUILTIN_SCENARIOS.iter().find(|(n, _)| *n == name).map(|(n, text)| {
            let path = PathBuf::from(format!("specs/scenarios/{n}.toml"));
            (Self::from_toml_str(&path, text).expect("embedded scenarios are valid (checked by tests)"), *text)
        })
    }

    /// The target depth below the ILM (m).
    pub fn target_depth(&self) -> f64 {
        self.target_depth_um * 1e-6
    }

    /// The limits a scenario runs under: its control rate and motion budget, if it sets them. The
    /// timing deadlines are seconds from the budget, so a slower loop does not stretch them; a loop
    /// period longer than a deadline, or a budget the rate breaks, is refused (naming the scenario).
    /// The per-packet plausible encoder step scales with the period: it is the motors' physical
    /// speed times the packet interval.
    pub fn limits_for(&self, mut limits: safety::Limits, robot: &devices::RobotParams) -> Result<safety::Limits, safety::WatchdogError> {
        let origin = std::path::PathBuf::from(format!("scenario {}", self.name));
        let v = devices::config::Validator::new(&origin);
        if let Some(budget) = self.motion_budget {
            limits.motion_budget = budget;
        }
        if let Some(rate) = self.control_rate_hz {
            let period = 1.0 / rate;
            let s = &limits.safety;
            for (key, deadline) in
                [("safety.loop_deadline", s.loop_deadline), ("safety.state_deadline", s.state_deadline), ("safety.heartbeat_timeout", s.heartbeat_timeout)]
            {
                v.require(
                    period <= deadline,
                    "control_rate_hz",
                    rate,
                    format!(
                        "its period {:.2} ms is longer than {key} ({:.2} ms in the limits): every cycle would trip SR-TIMING",
                        period * 1e3,
                        deadline * 1e3
                    ),
                )?;
            }
            limits.safety.plausible_step = limits.safety.plausible_step.max(1.5 * robot.motors.max_speed * period);
            limits.control.rate_hz = rate;
        }
        if let Some(broken) = safety::budget::first_broken(&limits) {
            v.require(
                false,
                "motion_budget",
                broken.budget,
                format!(
                    "at {:.1} Hz the robot moves {:.2} um unsupervised in {:?} (stale interval {:.1} ms plus two command intervals at {:.3} mm/s), over the budget of {:.2} um: state a larger [motion_budget] in the scenario or a faster control_rate_hz",
                    limits.control.rate_hz,
                    broken.uncontrolled_motion * 1e6,
                    broken.mode,
                    safety::budget::stale_interval(&limits) * 1e3,
                    broken.tolerated_speed * 1e3,
                    broken.budget * 1e6
                ),
            )?;
        }
        Ok(limits)
    }

    /// Structural checks that need no other file. The depth-against-RPE check needs the
    /// limits, see [`Scenario::validate_against`].
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let v = Validator::new(path);
        v.require(perception::NeedleModel::builtin(&self.needle).is_some(), "needle", &self.needle, "must be one of 30g, microcannula, 41g")?;
        v.range("retina_thickness_um", self.retina_thickness_um, 150.0, 400.0, "um")?;
        v.positive("target_depth_um", self.target_depth_um, 400.0, "um")?;
        v.positive("depth_tolerance_um", self.depth_tolerance_um, 50.0, "um")?;
        if let Some(rate) = self.control_rate_hz {
            v.range("control_rate_hz", rate, 50.0, 2000.0, "Hz")?;
        }
        if let Some(e) = self.mount_error_m {
            for (i, x) in e.iter().enumerate() {
                v.range(&format!("mount_error_m[{i}]"), *x, -1e-3, 1e-3, "m")?;
            }
        }
        let i = &self.insertion;
        v.positive("insertion.step_um", i.step_um, 30.0, "um (SR-BLIND allows at most 30 um beyond a fresh estimate)")?;
        v.range("insertion.dwell_s", i.dwell_s, 0.0, 600.0, "s")?;
        v.range("insertion.standoff_um", i.standoff_um, 100.0, 1000.0, "um (>= 100 um above the ILM outside insertion)")?;
        let o = &self.oct;
        v.range("oct.a_scans", o.a_scans as f64, 16.0, 1024.0, "")?;
        v.range("oct.b_scans", o.b_scans as f64, 4.0, 256.0, "")?;
        v.range("oct.depth_px", o.depth_px as f64, 64.0, 2048.0, "")?;
        v.range("oct.processing_latency_s", o.processing_latency_s, 0.0, 5.0, "s")?;
        v.range("oct.a_scan_rate_hz", o.a_scan_rate_hz, 1e3, 1e6, "Hz")?;
        if self.perception == PerceptionMode::Image {
            // The steep needle (62° at the workflow pose) shows only ~7 A-scans across its top at
            // the quarter size (128 × 32): too few for its cross-sections and the tip-end
            // silhouette; the pipeline is measured from the half size up (BENCHMARKS.md).
            let why = "(perception = \"image\" needs at least the half-resolution volume, 256 A-scans x 64 B-scans)";
            v.range("oct.a_scans", o.a_scans as f64, 256.0, 1024.0, why)?;
            v.range("oct.b_scans", o.b_scans as f64, 64.0, 256.0, why)?;
        }
        let t = &self.timeouts;
        for (key, value) in [
            ("timeouts.approach_s", t.approach_s),
            ("timeouts.trocar_registration_s", t.trocar_registration_s),
            ("timeouts.rcm_s", t.rcm_s),
            ("timeouts.calibration_s", t.calibration_s),
            ("timeouts.approval_s", t.approval_s),
            ("timeouts.insertion_s", t.insertion_s),
            ("timeouts.hold_s", t.hold_s),
            ("timeouts.retract_s", t.retract_s),
        ] {
            v.positive(key, value, 3600.0, "s")?;
        }
        v.range("surrogate.depth_sigma_um", self.surrogate.depth_sigma_um, 0.0, 50.0, "um")?;
        v.range("surrogate.tip_sigma_um", self.surrogate.tip_sigma_um, 0.0, 50.0, "um")?;
        v.require(matches!(self.calibration.trajectory, 1 | 2), "calibration.trajectory", self.calibration.trajectory, "must be 1 or 2")?;
        Ok(())
    }

    /// SR-CONFIG across files: the deepest allowed tip (target + tolerance) must stay the
    /// watchdog's RPE margin above the thinnest the retina can be (thickness − its variation).
    pub fn validate_against(&self, path: &Path, limits: &safety::Limits, eye: &devices::EyeParams) -> Result<(), ConfigError> {
        let v = Validator::new(path);
        // Again here: a configuration fault sets the target after the file's own validation.
        v.positive("target_depth_um", self.target_depth_um, 400.0, "um")?;
        let thinnest_um = self.retina_thickness_um - eye.retina.thickness_variation * 1e6;
        let deepest_allowed_um = thinnest_um - limits.safety.rpe_margin * 1e6;
        let deepest_um = self.target_depth_um + self.depth_tolerance_um;
        v.require(
            deepest_um <= deepest_allowed_um,
            "target_depth_um",
            self.target_depth_um,
            format!(
                "target + tolerance = {deepest_um:.1} um reaches below the RPE margin: the retina may be as thin as {thinnest_um:.1} um and the tip must stay {:.1} um above the RPE, so at most {:.1} um",
                limits.safety.rpe_margin * 1e6,
                deepest_allowed_um - self.depth_tolerance_um
            ),
        )?;
        v.require(
            self.depth_tolerance_um * 1e-6 <= limits.safety.depth_tolerance + 1e-12,
            "depth_tolerance_um",
            self.depth_tolerance_um,
            format!("must not exceed the watchdog's safety.depth_tolerance ({:.1} um)", limits.safety.depth_tolerance * 1e6),
        )?;
        Ok(())
    }

    /// The eye parameters this scenario implies (retina thickness override).
    pub fn eye_params(&self, base: &devices::EyeParams) -> devices::EyeParams {
        let mut eye = base.clone();
        eye.retina.thickness = self.retina_thickness_um * 1e-6;
        eye
    }
}
