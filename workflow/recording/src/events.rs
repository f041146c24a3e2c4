//! What the recorder receives (SPEC §10). The control thread sends only `Copy` values with
//! `&'static str` labels through a bounded channel, so recording never allocates or blocks there;
//! perception workers and the supervisor may send owned data.

use serde::Serialize;

/// One control cycle: robot state and command, tip pose, and the safety-relevant values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CycleRecord {
    pub cycle: u64,
    /// Run clock (s).
    pub t: f64,
    pub phase: &'static str,
    pub mode: &'static str,
    /// Encoder readings a1, a2, b1, b2, s (m).
    pub encoders: [f64; 5],
    /// Setpoints after the safety gate (m).
    pub setpoint: [f64; 5],
    /// Measured tip and base in the world/eye frame W (m), and the unit axis.
    pub tip_w: [f64; 3],
    pub base_w: [f64; 3],
    pub axis_w: [f64; 3],
    /// Watchdog's per-cycle values (SI).
    pub d_rcm: f64,
    pub lambda: f64,
    pub tip_speed: f64,
    pub angular_speed: f64,
    pub slider_speed: f64,
    /// Predicted depth below the ILM from the last estimate plus slider advance (m); NaN if none.
    pub predicted_depth: f64,
    /// Margin to the nearest depth bound (m); NaN if none.
    pub depth_margin: f64,
    /// Simulator ground truth: tip depth below the ILM and margin to the RPE (m), NaN on hardware.
    pub true_depth: f64,
    pub true_rpe_margin: f64,
    /// Simulator ground truth: tip in the eye frame and the needle's distance from the RCM (m).
    pub true_tip_w: [f64; 3],
    /// The true tip in the room (the eye's frame before any eye motion): what the robot moved.
    pub true_tip_room: [f64; 3],
    pub true_d_rcm: f64,
    pub gate_held: bool,
    pub tripped: bool,
}

/// A workflow transition.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TransitionRecord {
    pub t: f64,
    pub from: String,
    pub to: String,
    pub reason: String,
}

/// A latched safety trip.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TripRecord {
    pub t: f64,
    pub cycle: u64,
    pub requirement: safety::RequirementId,
    pub measured: f64,
    pub limit: f64,
    pub message: safety::InlineText,
}

/// A fault injection becoming active.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaultRecord {
    pub t: f64,
    pub id: String,
    pub params: String,
}

/// A point cloud in frame W (m): the needle or the retina surface from perception.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PointCloudRecord {
    pub t: f64,
    pub name: String,
    pub points: Vec<[f32; 3]>,
}

impl RecordEvent {
    /// Whether the event holds a whole volume (megabytes: the recorder bounds how many queue).
    pub fn carries_volume(&self) -> bool {
        matches!(self, RecordEvent::Oct { pictures, .. } if pictures.volume.is_some())
    }
}

/// The static scene and the run's bounds, sent once at the start (frame W, metres).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SceneRecord {
    pub globe_radius: f64,
    pub ilm_radius: f64,
    pub target: [f64; 3],
    pub trocar: [f64; 3],
    /// A patch of the ILM around the target as a grid of points.
    pub retina_patch: Vec<[f32; 3]>,
    pub needle_diameter: f64,
    pub needle_length: f64,
    /// The bounds every `/safety/status` message carries so a plot can draw each value against
    /// its bound: ε of Eq. 2.13 for d_rcm, and the target depth below the ILM.
    pub rcm_tolerance: f64,
    pub target_depth: f64,
}

/// Run metadata (written as MCAP metadata records).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunMetadata {
    pub scenario_name: String,
    pub scenario_toml: String,
    pub limits_toml: String,
    pub robot_toml: String,
    pub seed: u64,
    pub commit: String,
    pub perception: String,
}

/// Everything that can be recorded.
#[derive(Debug, Clone, PartialEq)]
// Unboxed, so that recording never allocates: a trip's inline message makes it the largest.
#[allow(clippy::large_enum_variant)]
pub enum RecordEvent {
    Cycle(CycleRecord),
    Transition(TransitionRecord),
    Trip(TripRecord),
    Fault(FaultRecord),
    /// A perception estimate (serialised `perception::PerceptionResult`, frame O and W).
    Perception {
        t: f64,
        result: perception::PerceptionResult,
        tip_w: Option<[f64; 3]>,
    },
    PointCloud(PointCloudRecord),
    /// What perception saw of one acquisition (its pictures and, when asked, the volume),
    /// recorded when its estimate is. Boxed where it was made, so the control thread only moves it.
    Oct {
        t: f64,
        pictures: Box<crate::AcquisitionPictures>,
    },
    /// The RCM point was registered (frame W).
    RcmRegistered {
        t: f64,
        point_w: [f64; 3],
    },
    /// The final summary JSON, written last.
    Summary {
        json: String,
    },
}
