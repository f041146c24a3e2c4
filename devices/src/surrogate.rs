//! The surrogate estimator: the simulator's ground truth plus a seeded error model, for
//! campaigns too large to render every volume. It needs the truth by definition, so it lives on
//! the simulator's side and reads the [`SimulatedScene`] of each scan; it honours the same
//! rejections the image pipeline gives (blank, saturated, noisy volumes), so fault handling is
//! exercised either way.

use crate::oct::OctFault;
use crate::oct_device::{PerceptionFaults, SimulatedScene};
use nalgebra::{Isometry3, Point3, Vector3};
use perception::{EstimatorKind, PerceptionResult, Rejection, RetinaMotion};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Where a wrong needle model misplaces the tip along the axis: the model mismatch (m).
const WRONG_MODEL_TIP_SHIFT: f64 = 150e-6;

/// Ground truth plus seeded Gaussian errors.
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
    /// Errors of `depth_sigma` and `tip_sigma` (m, per axis; a negative σ counts as 0).
    pub fn new(seed: u64, depth_sigma: f64, tip_sigma: f64) -> Self {
        let normal = |sigma: f64| Normal::new(0.0, if sigma.is_finite() { sigma.max(0.0) } else { 0.0 }).expect("a finite σ ≥ 0 makes a normal distribution");
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5355_5252_4f47_4154),
            depth_noise: normal(depth_sigma),
            tip_noise: normal(tip_sigma),
            retina_rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5245_5449_4e41_5f4d),
            retina_reference: None,
        }
    }

    /// The retina's rigid motion in O since the first volume: the true motion of the retinal
    /// point under the first tip, and the twist about O's z, with the tip's error model as the
    /// registration's error.
    fn retina_motion(&mut self, scene: &SimulatedScene) -> RetinaMotion {
        let (reference_seq, reference_pose, point_eye) = *self.retina_reference.get_or_insert_with(|| {
            let radial = scene.tip_eye.normalize();
            (scene.sequence, scene.oct_in_eye, scene.tip_eye - radial * scene.depth)
        });
        let then = reference_pose.inverse_transform_point(&Point3::from(point_eye)).coords;
        let now = scene.oct_in_eye.inverse_transform_point(&Point3::from(point_eye)).coords;
        let relative = scene.oct_in_eye.rotation.inverse() * reference_pose.rotation;
        let sigma = self.tip_noise.std_dev();
        let mut jitter = || self.tip_noise.sample(&mut self.retina_rng);
        let noise = Vector3::new(jitter(), jitter(), 0.0);
        RetinaMotion { reference_seq, translation: now - then + noise, twist: relative.scaled_axis().z, centre: then, uncertainty: sigma }
    }

    /// The estimate of the scan whose world is `scene`, with the injected perception `faults`,
    /// delivered at `produced_at`.
    pub fn estimate(&mut self, scene: &SimulatedScene, faults: &PerceptionFaults, produced_at: f64) -> PerceptionResult {
        let reject = |reason| PerceptionResult::rejected(scene.sequence, scene.acquired_at, produced_at, reason, EstimatorKind::Surrogate);
        let noise_sigma = match scene.fault {
            OctFault::Blank => return reject(Rejection::Blank),
            OctFault::Saturated => return reject(Rejection::Saturated),
            // The thesis's needle-tip errors grow past σ ≈ 24 (Fig. 4.11); the surrogate refuses
            // beyond it, conservatively: the image pipeline holds to an added σ of 32 and its
            // TooNoisy gate refuses from about 36 (`perception::QualityGates::min_contrast_to_noise`).
            OctFault::NoiseBurst { sigma, .. } if sigma > 24.0 => return reject(Rejection::TooNoisy),
            OctFault::NoiseBurst { sigma, .. } => Some(sigma),
            OctFault::None | OctFault::NeedleAbsent => None,
        };
        let noise_scale = noise_sigma.map_or(1.0, |sigma| 1.0 + sigma / 8.0);
        let mut jitter = || self.tip_noise.sample(&mut self.rng) * noise_scale;
        let mut tip_w = scene.tip_w + Vector3::new(jitter(), jitter(), jitter());
        let mut depth = scene.depth + self.depth_noise.sample(&mut self.rng) * noise_scale - faults.depth_bias;
        // A depth reported shallower comes from a tip localized too far back along the needle.
        let cos_incidence = scene.axis_eye.normalize().dot(&(-scene.tip_w).normalize()).abs().max(0.3);
        tip_w -= scene.axis_w * (faults.depth_bias / cos_incidence);
        if faults.wrong_needle {
            tip_w -= scene.axis_w * WRONG_MODEL_TIP_SHIFT;
            depth -= WRONG_MODEL_TIP_SHIFT * 0.94;
        }
        let retina_motion = self.retina_motion(scene);
        let o = scene.t_wo.inverse();
        let tip_o = o.transform_point(&Point3::from(tip_w)).coords;
        let axis_o = o.transform_vector(&scene.axis_w);
        PerceptionResult {
            volume_seq: scene.sequence,
            acquired_at: scene.acquired_at,
            produced_at,
            tip: Some(tip_o),
            axis: Some(axis_o),
            roll: Some(0.0),
            depth: Some(depth),
            rpe_margin: Some(scene.rpe_margin + (scene.depth - depth)),
            // O's z runs along depth, so the ILM under the tip lies `depth` above it.
            ilm_z_at_tip: Some(tip_o.z - depth),
            confidence: 0.95,
            rejected: None,
            source: EstimatorKind::Surrogate,
            retina_motion: Some(retina_motion),
        }
    }
}
