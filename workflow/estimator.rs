//! Perception as the engine sees it: a scan order in (the OCT scan request, what the workflow
//! knows at that scan, the injected perception faults), an estimate out. Two implementations:
//! the image pipeline (an OCT device, the perception fault stage and the image estimator,
//! `crate::image_estimator`) and the simulator's surrogate (ground truth plus a seeded error
//! model, `devices::surrogate`, fed by the simulated world's scenes). The run summary always
//! says which one produced the estimates.
//!
//! No type here carries ground truth: what reaches the image estimator is the acquisition
//! (`devices::Acquisition`, truth taken out when it is made) and the [`WorkflowKnowledge`].

pub use devices::oct_device::{AcquisitionInputs, WorkflowKnowledge};
use devices::oct_device::{PerceptionFaults, ScanRequest, SceneReceiver};
use devices::SurrogateEstimator;
use perception::{EstimatorKind, PerceptionResult};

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
pub use recording::AcquisitionPictures;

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
                perception::Rejection::NoAcquisition(devices::OctDeviceError::NoScene { sequence: request.sequence }.to_string().into()),
                EstimatorKind::Surrogate,
            ),
        }
    }
}
