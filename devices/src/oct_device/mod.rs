//! The OCT engine as a device: a scan request in, an acquisition out (a [`Volume`] and the scan's
//! metadata), behind one trait for the simulator and for recorded or real scans.
//!
//! Implementations: [`SimulatedOct`] renders the simulated world (`crate::oct::render`) as it
//! stands at the end of each scan, which the simulator publishes through a [`SceneFeed`];
//! [`ReplayOct`] plays back scans made before, in order (a folder of NIfTI volumes with their
//! sidecars, or the volumes of a recording), so recorded or real scans meet the same pipeline.
//!
//! An [`Acquisition`] never carries ground truth: its constructor takes the volume's
//! `meta.ground_truth` out, and it is the only way to make one. What the simulator knows travels
//! apart, on the referee path (the recorder, the bounds referee) and in the [`SimulatedScene`]s
//! the simulated devices consume.
//!
//! The trait is blocking, not async: an acquisition takes tens of milliseconds of rendering or
//! reading, so it runs on the perception worker (a blocking thread), never on the runtime's
//! core threads or the control thread.

mod replay;
mod simulated;

pub use replay::{is_nifti, scan_sidecar_path, ReplayOct};
pub use simulated::{scene_feed, SceneFeed, SceneReceiver, SimulatedOct, SimulatedScene, MOUNTED_NEEDLE_ROLL};

use nalgebra::{Isometry3, Vector3};
use perception::tip_track::EncoderTrack;
use perception::{Distortion, GroundTruth, Volume};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Where and how finely to scan: the voxel grid and the field, in the scan-pattern frame S.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScanPattern {
    /// A-scans per B-scan × B-scans × depth samples.
    pub dims: [usize; 3],
    /// The field along the same axes (m).
    pub scan_range: [f64; 3],
    /// Frame S in the OCT frame O: the pattern turned about O's depth axis so that the B-scan
    /// index runs along the needle (thesis §3.3.1, §4.3.2). Depth is shared by S and O.
    pub pattern_in_o: Isometry3<f64>,
}

/// One scan the workflow asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanRequest {
    /// The workflow's running number of the volume.
    pub sequence: u64,
    pub pattern: ScanPattern,
    /// Start and end of the scan on the run clock (s).
    pub started_at: f64,
    pub ended_at: f64,
}

/// What the OCT engine reports of a scan it made.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScanMetadata {
    pub sequence: u64,
    /// Start and end of the scan on the run clock (s).
    pub started_at: f64,
    pub ended_at: f64,
    pub scan_range: [f64; 3],
    /// Frame S of the volume's voxels in frame O (identity for a volume scanned in O).
    pub pattern_in_o: Isometry3<f64>,
    /// The galvanometer distortion of Eq. 4.1 present in the raw volume, if known.
    pub distortion: Option<Distortion>,
}

/// A volume as the OCT delivered it, with its scan metadata and no ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Acquisition {
    volume: Volume,
    pub scan: ScanMetadata,
}

impl Acquisition {
    /// The acquisition of `volume`, with the ground truth a renderer or a dataset's sidecar put
    /// in it returned apart (for the referee, never for an estimator).
    pub fn new(mut volume: Volume, scan: ScanMetadata) -> (Self, Option<GroundTruth>) {
        let truth = volume.meta.ground_truth.take();
        (Self { volume, scan }, truth)
    }

    pub fn volume(&self) -> &Volume {
        &self.volume
    }

    pub fn into_volume(self) -> Volume {
        self.volume
    }
}

/// Why an OCT device gave no acquisition.
#[derive(Debug, thiserror::Error)]
pub enum OctDeviceError {
    #[error("OCT simulator: {0}")]
    Simulator(#[from] crate::oct::OctError),
    #[error("OCT simulator: the simulated world published no scene for volume {sequence}")]
    NoScene { sequence: u64 },
    #[error("OCT replay: no more recorded volumes (played {played})")]
    Exhausted { played: usize },
    #[error("OCT replay: {file}: {message}")]
    Replay { file: PathBuf, message: String },
}

/// An OCT engine: simulated, replayed or real.
pub trait OctDevice: Send {
    /// Make (or play back) the scan `request` asks for.
    fn acquire(&mut self, request: &ScanRequest) -> Result<Acquisition, OctDeviceError>;
}

/// Perception faults injected between the OCT device and the estimator's output (the fault
/// stage): the estimator fits the wrong needle model, or its depth is reported too shallow.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PerceptionFaults {
    /// Subtracted from every usable depth (m).
    pub depth_bias: f64,
    /// Fit a needle model other than the one mounted.
    pub wrong_needle: bool,
}

/// What the workflow knows at a scan, besides the volume: the scan's placement, the encoder
/// prediction of the tip and the axial track. A recording keeps it with each volume so the
/// pipeline can run on the volume again.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WorkflowKnowledge {
    /// Frame O in W (`T_WO`): where the workflow placed the scan (the workflow's scan plan).
    pub t_wo: Isometry3<f64>,
    /// What the workflow believes the tip to be now, in O: the last usable estimate's tip plus
    /// the slider advance since then along the needle axis of the controller's kinematics
    /// (SPEC §5.6: the encoder prediction fused with the image). `None` before any estimate.
    pub predicted_tip_o: Option<Vector3<f64>>,
    /// Where the controller has the tip along the needle axis at the acquisition, while the
    /// needle moves only along that axis (the RCM phase's closing in on the stand-off, the
    /// insertion and its hold: `None` in every other phase, where the tip also pivots). The image
    /// estimator averages its tips over the volumes of one such track and fuses only within one
    /// (SPEC §5.6).
    pub encoder: Option<EncoderTrack>,
}

/// What of an acquisition the pipeline took besides the volume, as a recording keeps it beside
/// each volume: the scan's metadata, the workflow's knowledge, the injected perception faults,
/// and when the result was due. No ground truth.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AcquisitionInputs {
    pub scan: ScanMetadata,
    pub knowledge: WorkflowKnowledge,
    pub faults: PerceptionFaults,
    /// When the result was due (s, run clock).
    pub produced_at: f64,
}
