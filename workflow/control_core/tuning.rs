//! `specs/workflow.toml`: the tuning of the phases and their planners (tolerances, gains, settle
//! times, step sizes, distances), parsed and validated once per process and held by the engine.
//! A value that would make a phase unsafe or never finish (a non-positive gain, settle time or
//! tolerance) is refused at load with the file, the key and the allowed range (SR-CONFIG).

use devices::config::{load_toml, parse_toml, ConfigError, Validator};
use serde::Deserialize;
use std::path::Path;
use std::sync::OnceLock;

/// The embedded defaults.
pub const DEFAULT_WORKFLOW_TOML: &str = include_str!("../../specs/workflow.toml");

/// Where the embedded defaults come from, for error messages.
const DEFAULT_WORKFLOW_PATH: &str = "specs/workflow.toml";

/// `[planner]`: how the planners turn a remaining error into a master input.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerTuning {
    /// 1/s: translation speed per metre of remaining error (tip and slider), the proportional
    /// part of the approach speed near the goal.
    pub position_gain: f64,
    /// 1/s: angular speed per radian of remaining error.
    pub angle_gain: f64,
    /// Fraction of the braking speed √(2·a·|e|) planned with, so that the rate limiter can still
    /// stop within the remaining error.
    pub brake_margin: f64,
    /// m: a tip step along a needle-frame axis is done within this.
    pub tip_step_arrival: f64,
    /// m: an advance along the needle is done within this.
    pub needle_advance_arrival: f64,
    /// m: a slider move (insertion step, retraction) is done within this.
    pub slider_arrival: f64,
    /// Floor of |cos| between the needle and the retina normal: a depth error divided by it
    /// never asks for an unbounded advance at grazing incidence.
    pub min_cos_incidence: f64,
}

/// `[scan]`: where the OCT's field is placed on the target.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanTuning {
    /// Fraction of the OCT's depth range above the ILM at the target where the scan places it
    /// (`engine::oct_frame`): deep enough that the steep needle shows over about 1 mm above
    /// the ILM, shallow enough that the RPE and the insertion target stay in the range.
    pub ilm_depth_fraction: f64,
}

/// `[image_estimator]`: how the image estimator combines volumes (SPEC §5.6, thesis Ch. 5).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageEstimatorTuning {
    /// Confident tips above the retina averaged along one axial track (the latest this many).
    pub track_volumes: usize,
    /// m: largest distance of a confident tip from the track before the image and the encoders
    /// disagree (twice the largest single-volume error along the axis at half resolution).
    pub track_gate: f64,
    /// Volumes above the retina averaged into the microcannula's needle calibration.
    pub calibration_volumes: usize,
    /// Fewest measured cells (fraction of the grid) for an ILM to become the retina's reference.
    pub retina_reference_coverage: f64,
}

/// `[drive]`: the phases' cycle loop.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriveTuning {
    /// s: a hold of T seconds times out after T plus this (a hold that cannot finish is a fault).
    pub settle_timeout_margin: f64,
}

/// `[approach]`: free motion from home to the trocar entrance.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ApproachTuning {
    /// m: the first goal lies this far outside the trocar on its axis, so that the needle enters
    /// along the axis.
    pub pre_entry_distance: f64,
    /// m: a pose goal is reached within this, laterally and along the axis.
    pub arrival_position: f64,
    /// rad: a pose goal is reached within this angle of the axis.
    pub arrival_angle: f64,
    /// s: hold at the entrance before the registration.
    pub settle: f64,
}

/// `[trocar_registration]`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrocarRegistrationTuning {
    /// s: hold still before the tip becomes the RCM point (λ = 1).
    pub hold: f64,
}

/// `[rcm]`: through the trocar, the pivot to the target and the closing in on the stand-off.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RcmTuning {
    /// m: advance through the trocar before pivoting.
    pub trocar_passage: f64,
    /// rad: the needle aims at the target within this.
    pub pivot_arrival_angle: f64,
    /// s: hold after the pivot.
    pub pivot_settle: f64,
    /// m: the nominal advance stops this much short of the stand-off; the estimates close in.
    pub short_of_standoff: f64,
    /// Estimates at most to close in on the stand-off.
    pub close_in_attempts: usize,
    /// s: hold before each closing-in volume.
    pub close_in_settle: f64,
    /// m: at the stand-off within this, by the estimate.
    pub standoff_tolerance: f64,
    /// m: largest move along the needle per closing-in estimate.
    pub close_in_step_max: f64,
    /// m: a confirmed height this much below the stand-off still passes; less aborts.
    pub standoff_shortfall: f64,
}

/// `[monitoring]`: perception while the needle waits.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MonitoringTuning {
    /// s: volumes are streamed this often while the tip waits above the retina (approval) or
    /// dwells in it (hold), so SR-CONSIST, SR-DEPTH and SR-TIMING keep seeing it.
    pub volume_period: f64,
}

/// `[calibration]`: the hand-eye calibration's micro-trajectory (thesis Ch. 4).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationTuning {
    /// m/s: tip speed of the micro-trajectory's steps.
    pub translation_speed: f64,
    /// s: hold before each capture, so the volume sees a still tip.
    pub capture_settle: f64,
    /// m: excursions of the trajectory below this are not travelled back.
    pub min_excursion: f64,
    /// Volumes at most per capture: a volume perception refuses (no tip, or one it cannot
    /// stand behind) is taken again at the same pose, so one bad volume does not cost the
    /// capture. A tip perception delivers is never taken again: its errors are SR-CAL's to judge.
    pub capture_attempts: u32,
}

/// `[approval]`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ApprovalTuning {
    /// s: hold before the watchdog is armed and the operator asked.
    pub settle: f64,
}

/// `[insertion]`: the slider-only steps to the target depth.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InsertionTuning {
    /// s: hold before asking again when a volume gave no usable depth (never advance blind).
    pub no_estimate_settle: f64,
    /// m: the target depth is reached within this.
    pub target_tolerance: f64,
    /// Or within this fraction of the scenario's depth tolerance, when the slider step that
    /// would remain is below `min_slider_step` (smaller than the robot resolves well).
    pub fine_tolerance_fraction: f64,
    /// m: see `fine_tolerance_fraction`.
    pub min_slider_step: f64,
    /// s: hold after each slider step before the next volume.
    pub step_settle: f64,
}

/// `[retract]`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RetractTuning {
    /// m: withdraw under RCM to this far inside the RCM point, then release the RCM.
    pub rcm_exit_short: f64,
    /// s: hold once the RCM is released.
    pub exit_settle: f64,
}

/// `[abort]`: the abort path (SPEC §7).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AbortTuning {
    /// s: hold first, whatever the fault.
    pub hold: f64,
    /// m: the slider retracts this far beyond where the insertion began.
    pub retract_beyond_entry: f64,
    /// Cycles held after the abort retraction.
    pub settle_cycles: u32,
    /// Cycles held at the end, so the recording shows the safe state.
    pub final_hold_cycles: u32,
}

/// `[procedure]`: how a run connects its devices.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcedureTuning {
    /// Scenes the simulated world may publish ahead of the simulated OCT (or the surrogate)
    /// taking them: more than the frames the orchestra's queues hold.
    pub scene_queue: usize,
    /// s: lockstep waits this long for the robot adapter's reply.
    pub lockstep_reply_timeout: f64,
    /// Fraction of the control period: in real time a later robot reply counts as lost.
    pub realtime_reply_fraction: f64,
}

/// Everything in `specs/workflow.toml`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkflowTuning {
    pub planner: PlannerTuning,
    pub drive: DriveTuning,
    pub scan: ScanTuning,
    pub image_estimator: ImageEstimatorTuning,
    pub approach: ApproachTuning,
    pub trocar_registration: TrocarRegistrationTuning,
    pub rcm: RcmTuning,
    pub monitoring: MonitoringTuning,
    pub calibration: CalibrationTuning,
    pub approval: ApprovalTuning,
    pub insertion: InsertionTuning,
    pub retract: RetractTuning,
    pub abort: AbortTuning,
    pub procedure: ProcedureTuning,
}

impl WorkflowTuning {
    /// The embedded `specs/workflow.toml`, parsed and validated on first use.
    pub fn builtin() -> &'static WorkflowTuning {
        static BUILTIN: OnceLock<WorkflowTuning> = OnceLock::new();
        BUILTIN.get_or_init(|| {
            Self::from_toml_str(Path::new(DEFAULT_WORKFLOW_PATH), DEFAULT_WORKFLOW_TOML).expect("the embedded specs/workflow.toml is valid (checked by tests)")
        })
    }

    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let tuning: WorkflowTuning = load_toml(path)?;
        tuning.validate(path)?;
        Ok(tuning)
    }

    pub fn from_toml_str(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let tuning: WorkflowTuning = parse_toml(path, text)?;
        tuning.validate(path)?;
        Ok(tuning)
    }

    /// Check every value against its range; the first failure is returned, naming its key.
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let v = Validator::new(path);
        self.validate_motion(&v)?;
        self.validate_phases(&v)?;
        self.validate_procedure(&v)
    }

    /// `[planner]`, `[drive]`, `[approach]`: gains, arrival tolerances and the approach.
    fn validate_motion(&self, v: &Validator<'_>) -> Result<(), ConfigError> {
        let p = &self.planner;
        v.positive("planner.position_gain", p.position_gain, 1000.0, "1/s")?;
        v.positive("planner.angle_gain", p.angle_gain, 1000.0, "1/s")?;
        v.positive("planner.brake_margin", p.brake_margin, 1.0, "")?;
        v.positive("planner.tip_step_arrival", p.tip_step_arrival, 10e-6, "m")?;
        v.positive("planner.needle_advance_arrival", p.needle_advance_arrival, 10e-6, "m")?;
        v.positive("planner.slider_arrival", p.slider_arrival, 10e-6, "m")?;
        v.positive("planner.min_cos_incidence", p.min_cos_incidence, 1.0, "")?;
        v.positive("drive.settle_timeout_margin", self.drive.settle_timeout_margin, 60.0, "s")?;
        v.range("scan.ilm_depth_fraction", self.scan.ilm_depth_fraction, 0.05, 0.95, "")?;
        let e = &self.image_estimator;
        v.range("image_estimator.track_volumes", e.track_volumes as f64, 1.0, 64.0, "")?;
        v.positive("image_estimator.track_gate", e.track_gate, 1e-3, "m")?;
        v.range("image_estimator.calibration_volumes", e.calibration_volumes as f64, 1.0, 50.0, "")?;
        v.positive("image_estimator.retina_reference_coverage", e.retina_reference_coverage, 1.0, "")?;
        let a = &self.approach;
        v.positive("approach.pre_entry_distance", a.pre_entry_distance, 20e-3, "m")?;
        v.positive("approach.arrival_position", a.arrival_position, 10e-6, "m")?;
        v.positive("approach.arrival_angle", a.arrival_angle, 1e-2, "rad")?;
        v.range("approach.settle", a.settle, 0.0, 10.0, "s")?;
        v.range("trocar_registration.hold", self.trocar_registration.hold, 0.0, 10.0, "s")?;
        Ok(())
    }

    /// `[rcm]` to `[abort]`: the phases in the eye.
    fn validate_phases(&self, v: &Validator<'_>) -> Result<(), ConfigError> {
        let r = &self.rcm;
        v.positive("rcm.trocar_passage", r.trocar_passage, 20e-3, "m")?;
        v.positive("rcm.pivot_arrival_angle", r.pivot_arrival_angle, 1e-2, "rad")?;
        v.range("rcm.pivot_settle", r.pivot_settle, 0.0, 10.0, "s")?;
        v.range("rcm.short_of_standoff", r.short_of_standoff, 0.0, 2e-3, "m")?;
        v.range("rcm.close_in_attempts", r.close_in_attempts as f64, 1.0, 100.0, "")?;
        v.range("rcm.close_in_settle", r.close_in_settle, 0.0, 10.0, "s")?;
        v.positive("rcm.standoff_tolerance", r.standoff_tolerance, 100e-6, "m")?;
        v.positive("rcm.close_in_step_max", r.close_in_step_max, 1e-3, "m")?;
        v.range("rcm.standoff_shortfall", r.standoff_shortfall, 0.0, 100e-6, "m")?;
        v.positive("monitoring.volume_period", self.monitoring.volume_period, 10.0, "s")?;
        let c = &self.calibration;
        v.positive("calibration.translation_speed", c.translation_speed, 5e-3, "m/s")?;
        v.range("calibration.capture_settle", c.capture_settle, 0.0, 10.0, "s")?;
        v.positive("calibration.min_excursion", c.min_excursion, 10e-6, "m")?;
        v.range("calibration.capture_attempts", c.capture_attempts as f64, 1.0, 10.0, "")?;
        v.range("approval.settle", self.approval.settle, 0.0, 10.0, "s")?;
        let i = &self.insertion;
        // A zero settle without an estimate would ask for volumes as fast as the loop runs.
        v.positive("insertion.no_estimate_settle", i.no_estimate_settle, 10.0, "s")?;
        v.positive("insertion.target_tolerance", i.target_tolerance, 50e-6, "m")?;
        v.range("insertion.fine_tolerance_fraction", i.fine_tolerance_fraction, 0.0, 1.0, "")?;
        v.range("insertion.min_slider_step", i.min_slider_step, 0.0, 50e-6, "m")?;
        v.range("insertion.step_settle", i.step_settle, 0.0, 10.0, "s")?;
        let t = &self.retract;
        v.range("retract.rcm_exit_short", t.rcm_exit_short, 0.0, 1e-3, "m")?;
        v.range("retract.exit_settle", t.exit_settle, 0.0, 10.0, "s")?;
        let a = &self.abort;
        v.range("abort.hold", a.hold, 0.0, 10.0, "s")?;
        v.range("abort.retract_beyond_entry", a.retract_beyond_entry, 0.0, 1e-3, "m")?;
        v.range("abort.settle_cycles", a.settle_cycles as f64, 0.0, 100_000.0, "cycles")?;
        v.range("abort.final_hold_cycles", a.final_hold_cycles as f64, 0.0, 100_000.0, "cycles")?;
        Ok(())
    }

    /// `[procedure]`: queues and the robot adapter's reply timeouts.
    fn validate_procedure(&self, v: &Validator<'_>) -> Result<(), ConfigError> {
        let p = &self.procedure;
        v.range("procedure.scene_queue", p.scene_queue as f64, 1.0, 4096.0, "scenes")?;
        v.positive("procedure.lockstep_reply_timeout", p.lockstep_reply_timeout, 600.0, "s")?;
        v.positive("procedure.realtime_reply_fraction", p.realtime_reply_fraction, 1.0, "")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_tuning_is_valid() {
        let tuning = WorkflowTuning::from_toml_str(Path::new(DEFAULT_WORKFLOW_PATH), DEFAULT_WORKFLOW_TOML).expect("valid");
        assert_eq!(&tuning, WorkflowTuning::builtin());
        assert_eq!(tuning.planner.position_gain, 20.0);
        assert_eq!(tuning.insertion.target_tolerance, 2.0e-6);
    }

    #[test]
    fn a_non_positive_gain_or_timeout_is_refused_naming_file_key_and_range() {
        for (from, to, key) in [
            ("position_gain = 20.0", "position_gain = 0.0", "planner.position_gain"),
            ("angle_gain = 20.0", "angle_gain = -1.0", "planner.angle_gain"),
            ("lockstep_reply_timeout = 10.0", "lockstep_reply_timeout = 0.0", "procedure.lockstep_reply_timeout"),
            ("no_estimate_settle = 0.2", "no_estimate_settle = 0.0", "insertion.no_estimate_settle"),
        ] {
            assert!(DEFAULT_WORKFLOW_TOML.contains(from), "{from}");
            let text = DEFAULT_WORKFLOW_TOML.replace(from, to);
            let error = WorkflowTuning::from_toml_str(Path::new("tuned.toml"), &text).expect_err(key);
            assert_eq!(error.key(), Some(key));
            let message = error.to_string();
            assert!(message.starts_with("tuned.toml: ") && message.contains("must be in (0, "), "{message}");
        }
    }

    #[test]
    fn an_unknown_key_is_refused() {
        let text = DEFAULT_WORKFLOW_TOML.replace("[drive]", "[drive]\nsettle_margin = 1.0");
        let error = WorkflowTuning::from_toml_str(Path::new("tuned.toml"), &text).expect_err("unknown key");
        assert!(error.to_string().contains("settle_margin"), "{error}");
    }
}
