//! Perception as the engine sees it: a scan order in (the OCT scan request, what the workflow
//! knows at that scan, the injected perception faults), an estimate out. Two implementations:
//! the image pipeline (an OCT device, the perception fault stage and the image estimator,
//! `crate::image_estimator`) and the simulator's surrogate (ground truth plus a seeded error
//! model, `devices::surrogate`, fed by the simulated world's scenes). The run summary always
//! says which one produced the estimates.
//!
//! No type here carries ground truth: what reaches the image estimator is the acquisition
//! (`devices::Acquisition`, truth taken out when it is made) and the [`WorkflowKnowledge`].

use devices::oct_device::{PerceptionFaults, ScanMetadata, ScanRequest, SceneReceiver};
use devices::SurrogateEstimator;
use nalgebra::{Isometry3, Vector3};
use perception::{EstimatorKind, PerceptionResult};

/// What the workflow knows at a scan, besides the volume: the scan's placement, the encoder
/// prediction of the tip and the axial track. A recording keeps it with each volume so the
/// pipeline can run on the volume again.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WorkflowKnowledge {
    /// Frame O in W (`T_WO`): where the workflow placed the scan (`crate::engine::oct_frame`).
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

/// One scan for perception.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanOrder {
    pub request: ScanRequest,
    pub knowledge: WorkflowKnowledge,
    /// The fault stage's injected perception faults for this scan.
    pub faults: PerceptionFaults,
    /// When the result is due (s, run clock: end of scan + the modelled processing latency).
    pub due: f64,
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

/// One point of an axial track (SPEC §5.6).
pub use perception::tip_track::EncoderTrack;

/// A perception estimator.
pub trait Estimator: Send {
    fn kind(&self) -> EstimatorKind;
    /// The estimate of one scan, delivered at `order.due`.
    fn estimate(&mut self, order: &ScanOrder) -> PerceptionResult;
    /// What the last scan `estimate` saw, as `request` asks, for the recording; `None` from an
    /// estimator without images (the surrogate) or before any acquisition.
    fn pictures(&mut self, _request: &PictureRequest) -> Option<AcquisitionPictures> {
        None
    }
}

/// What the recording keeps of an acquisition beside its estimate.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PictureRequest {
    /// The B-scan through the tip and the en-face view, with the estimate drawn on them.
    pub images: bool,
    /// The whole volume (`run --record-volumes`).
    pub volume: bool,
    /// The depth below the ILM the insertion aims for (m), drawn on the B-scan.
    pub target_depth: Option<f64>,
}

impl PictureRequest {
    pub fn any(&self) -> bool {
        self.images || self.volume
    }
}

/// What an imaging estimator kept of one acquisition (see [`PictureRequest`]).
#[derive(Debug, Clone, PartialEq)]
pub struct AcquisitionPictures {
    pub volume_seq: u64,
    pub inputs: AcquisitionInputs,
    pub images: Vec<crate::oct_images::OctImage>,
    pub volume: Option<perception::Volume>,
}

/// The simulator's surrogate as an estimator: each scan's scene from the simulated world's feed,
/// the injected perception faults from the order.
pub struct SimulatedSurrogate {
    surrogate: SurrogateEstimator,
    scenes: SceneReceiver,
}

impl SimulatedSurrogate {
    pub fn new(surrogate: SurrogateEstimator, scenes: SceneReceiver) -> Self {
        Self { surrogate, scenes }
    }
}

impl Estimator for SimulatedSurrogate {
    fn kind(&self) -> EstimatorKind {
        EstimatorKind::Surrogate
    }

    fn estimate(&mut self, order: &ScanOrder) -> PerceptionResult {
        let request = &order.request;
        match self.scenes.scene_for(request.sequence) {
            Some(scene) => self.surrogate.estimate(&scene, &order.faults, order.due),
            None => PerceptionResult::rejected(
                request.sequence,
                request.ended_at,
                order.due,
                perception::Rejection::NoAcquisition(devices::OctDeviceError::NoScene { sequence: request.sequence }.to_string()),
                EstimatorKind::Surrogate,
            ),
        }
    }
}
