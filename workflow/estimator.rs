//! Depth and needle estimators behind one trait: the image pipeline on rendered volumes, or a
//! surrogate (simulator ground truth plus a seeded error model) for large campaigns. The run
//! summary always says which one produced the estimates.

use nalgebra::{Isometry3, Point3, Vector3};
use perception::{EstimatorKind, PerceptionResult, Rejection, RetinaMotion};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// What the simulator knows at the end of an acquisition: the truth an estimator works from
/// (the surrogate) or renders (the image pipeline), in frame W.
#[derive(Debug, Clone, PartialEq)]
pub struct AcquisitionTruth {
    pub volume_seq: u64,
    pub acquired_at: f64,
    pub tip_w: Vector3<f64>,
    pub axis_w: Vector3<f64>,
    /// Signed depth below the undeformed ILM (m).
    pub depth: f64,
    pub rpe_margin: f64,
    /// Frame O in W (`T_WO`).
    pub t_wo: Isometry3<f64>,
    /// Injected OCT faults for this volume.
    pub corruption: VolumeCorruption,
    /// Injected perception faults.
    pub depth_bias: f64,
    pub wrong_needle: bool,
    /// The needle axis in the eye frame.
    pub axis_eye: Vector3<f64>,
    /// The true tip in the eye frame (what the image estimator renders; the eye may have moved
    /// in the room, see `oct_in_eye`).
    pub tip_eye: Vector3<f64>,
    /// Frame O in the eye frame: `T_WO` carried along by any eye motion (the OCT is fixed to the
    /// microscope, the eye moves under it).
    pub oct_in_eye: Isometry3<f64>,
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

/// What of an acquisition an estimator takes besides the volume: everything the workflow knows
/// (the frame, the encoder track and prediction, the injected perception faults), no ground
/// truth. A recording keeps it with each volume so the pipeline can run on the volume again.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AcquisitionInputs {
    pub volume_seq: u64,
    pub acquired_at: f64,
    /// When the result was due (s, run clock).
    pub produced_at: f64,
    pub t_wo: Isometry3<f64>,
    pub predicted_tip_o: Option<Vector3<f64>>,
    pub encoder: Option<EncoderTrack>,
    pub depth_bias: f64,
    pub wrong_needle: bool,
}

impl AcquisitionTruth {
    /// This acquisition's estimator inputs.
    pub fn inputs(&self, produced_at: f64) -> AcquisitionInputs {
        AcquisitionInputs {
            volume_seq: self.volume_seq,
            acquired_at: self.acquired_at,
            produced_at,
            t_wo: self.t_wo,
            predicted_tip_o: self.predicted_tip_o,
            encoder: self.encoder,
            depth_bias: self.depth_bias,
            wrong_needle: self.wrong_needle,
        }
    }

    /// An acquisition known only by its inputs (a recorded volume): the simulator's truth is
    /// unknown, NaN, and the eye at rest in the OCT.
    pub fn from_inputs(inputs: &AcquisitionInputs) -> Self {
        let unknown = Vector3::repeat(f64::NAN);
        AcquisitionTruth {
            volume_seq: inputs.volume_seq,
            acquired_at: inputs.acquired_at,
            tip_w: unknown,
            axis_w: unknown,
            depth: f64::NAN,
            rpe_margin: f64::NAN,
            t_wo: inputs.t_wo,
            corruption: VolumeCorruption::None,
            depth_bias: inputs.depth_bias,
            wrong_needle: inputs.wrong_needle,
            axis_eye: unknown,
            tip_eye: unknown,
            oct_in_eye: inputs.t_wo,
            predicted_tip_o: inputs.predicted_tip_o,
            encoder: inputs.encoder,
        }
    }
}

/// One point of an axial track (SPEC §5.6): the controller's tip position along its axis (m,
/// from its reference kinematics, so the slider or an RCM advance along the needle) and that axis
/// (unit, base → tip) in frame O, mapped as `predicted_tip_o` is. A tip seen at `along_i` lies at
/// `tip_i + axis_o · (along − along_i)` at `along`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EncoderTrack {
    pub along: f64,
    pub axis_o: Vector3<f64>,
}

/// OCT-level faults that spoil a volume.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum VolumeCorruption {
    #[default]
    None,
    Blank,
    Saturated,
    /// Gaussian noise burst of this σ (grey levels).
    Noise(f64),
}

/// A perception estimator.
pub trait Estimator: Send {
    fn kind(&self) -> EstimatorKind;
    /// Estimate from one acquisition; `produced_at` is when the result is delivered.
    fn estimate(&mut self, truth: &AcquisitionTruth, produced_at: f64) -> PerceptionResult;
    /// What the last acquisition `estimate` saw, as `request` asks, for the recording; `None`
    /// from an estimator without images (the surrogate) or before any acquisition.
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

/// Ground truth plus seeded Gaussian errors. It honours the same rejections the image pipeline
/// gives (blank, saturated, noisy volumes) so fault handling is exercised either way.
pub struct SurrogateEstimator {
    rng: ChaCha8Rng,
    depth_noise: Normal<f64>,
    tip_noise: Normal<f64>,
    /// The retina's registration error: its own generator, so the tip and depth draws stay
    /// those of a run without it.
    retina_rng: ChaCha8Rng,
    /// The first volume's sequence number, frame O in the eye then, and the retinal point under
    /// its tip (eye frame): the reference the retina's motion is measured against.
    retina_reference: Option<(u64, Isometry3<f64>, Vector3<f64>)>,
}

impl SurrogateEstimator {
    pub fn new(seed: u64, depth_sigma: f64, tip_sigma: f64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5355_5252_4f47_4154),
            depth_noise: Normal::new(0.0, depth_sigma.max(0.0)).expect("finite sigma"),
            tip_noise: Normal::new(0.0, tip_sigma.max(0.0)).expect("finite sigma"),
            retina_rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5245_5449_4e41_5f4d),
            retina_reference: None,
        }
    }

    /// The retina's rigid motion in O since the first volume: the true motion of the retinal
    /// point under the first tip, and the twist about O's z, with the tip's error model as the
    /// registration's error.
    fn retina_motion(&mut self, truth: &AcquisitionTruth) -> RetinaMotion {
        let (reference_seq, reference_pose, point_eye) = *self.retina_reference.get_or_insert_with(|| {
            let radial = truth.tip_eye.normalize();
            (truth.volume_seq, truth.oct_in_eye, truth.tip_eye - radial * truth.depth)
        });
        let then = reference_pose.inverse_transform_point(&Point3::from(point_eye)).coords;
        let now = truth.oct_in_eye.inverse_transform_point(&Point3::from(point_eye)).coords;
        let relative = truth.oct_in_eye.rotation.inverse() * reference_pose.rotation;
        let sigma = self.tip_noise.std_dev();
        let mut jitter = || self.tip_noise.sample(&mut self.retina_rng);
        let noise = Vector3::new(jitter(), jitter(), 0.0);
        RetinaMotion { reference_seq, translation: now - then + noise, twist: relative.scaled_axis().z, centre: then, uncertainty: sigma }
    }
}

impl Estimator for SurrogateEstimator {
    fn kind(&self) -> EstimatorKind {
        EstimatorKind::Surrogate
    }

    fn estimate(&mut self, truth: &AcquisitionTruth, produced_at: f64) -> PerceptionResult {
        let reject = |reason| PerceptionResult::rejected(truth.volume_seq, truth.acquired_at, produced_at, reason, EstimatorKind::Surrogate);
        match truth.corruption {
            VolumeCorruption::Blank => return reject(Rejection::Blank),
            VolumeCorruption::Saturated => return reject(Rejection::Saturated),
            // The thesis's needle-tip errors grow past σ ≈ 24 (Fig. 4.11); the surrogate refuses
            // beyond it, conservatively: this pipeline holds to an added σ of 32 and its TooNoisy
            // gate refuses from about 34 (`perception::QualityGates::max_noise_sigma`).
            VolumeCorruption::Noise(sigma) if sigma > 24.0 => return reject(Rejection::TooNoisy),
            _ => {}
        }
        let noise_scale = match truth.corruption {
            VolumeCorruption::Noise(sigma) => 1.0 + sigma / 8.0,
            _ => 1.0,
        };
        let mut jitter = || self.tip_noise.sample(&mut self.rng) * noise_scale;
        let mut tip_w = truth.tip_w + Vector3::new(jitter(), jitter(), jitter());
        let mut depth = truth.depth + self.depth_noise.sample(&mut self.rng) * noise_scale - truth.depth_bias;
        // A depth reported shallower comes from a tip localized too far back along the needle.
        let cos_incidence = truth.axis_eye.normalize().dot(&(-truth.tip_w).normalize()).abs().max(0.3);
        tip_w -= truth.axis_w * (truth.depth_bias / cos_incidence);
        if truth.wrong_needle {
            // A wrong needle model misplaces the tip along the axis by the model mismatch.
            tip_w -= truth.axis_w * 150e-6;
            depth -= 150e-6 * 0.94;
        }
        let retina_motion = self.retina_motion(truth);
        let o = truth.t_wo.inverse();
        let tip_o = o.transform_point(&Point3::from(tip_w)).coords;
        let axis_o = o.transform_vector(&truth.axis_w);
        PerceptionResult {
            volume_seq: truth.volume_seq,
            acquired_at: truth.acquired_at,
            produced_at,
            tip: Some(tip_o),
            axis: Some(axis_o),
            roll: Some(0.0),
            depth: Some(depth),
            rpe_margin: Some(truth.rpe_margin + (truth.depth - depth)),
            // O's z runs along depth, so the ILM under the tip lies `depth` above it.
            ilm_z_at_tip: Some(tip_o.z - depth),
            confidence: 0.95,
            rejected: None,
            source: EstimatorKind::Surrogate,
            retina_motion: Some(retina_motion),
        }
    }
}
