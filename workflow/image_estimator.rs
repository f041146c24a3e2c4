//! The image pipeline (SPEC §5): an OCT device (`devices::OctDevice`: the simulator, a replay of
//! recorded scans, or real hardware) delivers each acquisition, the perception fault stage
//! wraps the estimator, and the image estimator localizes the needle in the volume
//! (`perception::localize`) with what the workflow knows ([`WorkflowKnowledge`]). Nothing that
//! reaches the estimator carries ground truth.
//!
//! Why not only `localize`: a straight needle in the tissue has no visible feature at a known
//! distance from its tip, so one volume cannot determine the tip (`TipUndetermined`, SPEC §5.6).
//! The workflow then knows more than the volume: the tip it last saw above the retina and the
//! slider travel since (encoders). That encoder prediction (`WorkflowKnowledge::predicted_tip_o`,
//! computed by the engine from the controller's kinematics) is cross-checked against the
//! needle axis the volume does show, and its depth is measured in the volume: the ILM z under the
//! predicted tip from the reconstructed retinal surface (§5.4.3, Eq. 5.8, 5.9). Such results carry
//! a lower confidence; they are made only along an axial track (`WorkflowKnowledge::encoder`: the
//! needle moving along its own axis only, in the RCM phase's closing in on the stand-off and in
//! the insertion), never where the tip also pivots. Along such a track the confident tips above
//! the retina are also averaged ([`TipTrack`]): one half-resolution volume places a steep
//! needle's tip along its axis only to a lateral column's worth of its tip-end sections, and the
//! encoder prediction carries the error of the tip it starts from to the end of the insertion. A
//! confident tip farther off the track than its gate (`[image_estimator] track_gate`) is rejected, or, at the ILM, where the
//! dimpled retina merges with the tip, taken as undetermined and fused.
//! A flexible needle (the 41G) bends in the tissue, so its straight prediction is off by the
//! bend: with [`FlexibleTip::Detector`] (opt-in) the learned ROI detector boxes the needle in each B-scan
//! (`perception::deformed`, thesis Ch. 6) and the boxes' departure from the straight needle's
//! measures the bend (`perception::bend`), which moves the fused tip; a bend the boxes do not
//! measure is a rejection, never the straight guess.
//! A microcannula in the tissue uses Eq. 5.7 with a needle calibration the
//! estimator makes itself from its first confident volumes above the retina (Ch. 5, averaged over
//! 5 volumes). Whatever the pipeline cannot support is returned as its rejection — never a guess.
//!
//! Scan pattern: each acquisition's voxels lie in its scan-pattern frame S
//! (`ScanMetadata::pattern_in_o`, planned by `crate::control_core::scan_plan`); the estimator works in S and
//! reports every result in frame O. Depth (z) is the same in S and O.
//!
//! Depth is measured from the undeformed ILM, as the target is: while the needle presses on the
//! ILM before puncture, the dimple under it is not the retina's position. A fused estimate takes
//! the ILM under the predicted tip from the last volume above the retina, moved by the retina's
//! offset since then as measured away from the tip and its shadow
//! (`perception::fusion::retina_offset`), so eye
//! motion still shows in it (SR-CONSIST) while the dimple does not.
//!
//! Every volume's ILM is also registered against a reference ILM (`crate::image_retina`,
//! `perception::retina_motion`) for `PerceptionResult::retina_motion`, SR-CONSIST's eye-rotation
//! check: from the volume's surface alone, with the needle's footprint (the tips the volume and
//! the encoders give) left out.

use crate::estimator::{AcquisitionInputs, AcquisitionPictures, Estimator, PictureRequest, ScanOrder, WorkflowKnowledge};
use crate::image_retina::RetinaTracker;
use crate::oct_images::{oct_images, Overlay};
use devices::oct::{OctScanner, SCAN_RANGE_3MM};
use devices::oct_device::{Acquisition, OctDevice, PerceptionFaults};
use nalgebra::{Isometry3, Point3, Vector3};
use perception::fusion::{self, FusedTip};
use perception::retina_motion::RegistrationOptions;
use perception::surface::SurfaceGrid;
use perception::{localize, EstimatorKind, Localization, LocalizeOptions, NeedleCalibration, NeedleKind, NeedleModel, PerceptionResult, Rejection, Volume};
use std::sync::Arc;

pub use perception::tip_track::TipTrack;

/// Why an image estimator could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum ImageEstimatorError {
    #[error("needle `{0}` is not a built-in needle model (30g, microcannula, 41g)")]
    UnknownNeedle(String),
    #[error("OCT scanner: {0}")]
    Scanner(#[from] devices::oct::OctError),
    #[error("learned ROI detector: {0}")]
    Detector(#[from] perception::detector::DetectorError),
}

/// How the image estimator places a flexible needle's tip in the tissue. The straight encoder
/// prediction is the default: on the 41G image runs the shipped detector's boxes under the
/// retina measure a bend several times the simulated one (BENCHMARKS.md), so the detector's
/// bend is opt-in until a detector resolves it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FlexibleTip {
    /// The encoder prediction moved by the bend the learned detector's boxes measure.
    Detector,
    /// The straight encoder prediction alone (it ignores the bend).
    #[default]
    Encoder,
}

/// Stands in for an image estimator that could not be set up: every volume is rejected with the
/// reason, so the run holds and aborts safely instead of moving on estimates it does not have.
pub struct RejectingEstimator {
    reason: std::sync::Arc<str>,
}

impl RejectingEstimator {
    pub fn new(reason: impl Into<String>) -> Self {
        Self { reason: reason.into().into() }
    }
}

impl Estimator for RejectingEstimator {
    fn kind(&self) -> EstimatorKind {
        EstimatorKind::Image
    }

    fn estimate(&mut self, order: &ScanOrder) -> PerceptionResult {
        let request = &order.request;
        PerceptionResult::rejected(request.sequence, request.ended_at, order.due, Rejection::EstimatorUnavailable(self.reason.clone()), EstimatorKind::Image)
    }
}

/// Which needle model the estimator fits: the mounted one, or (the `perception.wrong_needle`
/// fault) another.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FittedModel {
    Mounted,
    Wrong,
}

/// The image pipeline: the OCT device's acquisition of each scan, through the perception fault
/// stage into the image estimator.
pub struct ImagePipeline {
    oct: Box<dyn OctDevice>,
    estimator: ImageEstimator,
    /// The injected faults of the last scan, recorded with its pictures.
    last_faults: PerceptionFaults,
}

impl ImagePipeline {
    pub fn new(oct: Box<dyn OctDevice>, estimator: ImageEstimator) -> Self {
        Self { oct, estimator, last_faults: PerceptionFaults::default() }
    }
}

impl Estimator for ImagePipeline {
    fn kind(&self) -> EstimatorKind {
        EstimatorKind::Image
    }

    fn estimate(&mut self, order: &ScanOrder) -> PerceptionResult {
        let request = &order.request;
        self.last_faults = order.faults;
        let acquisition = match self.oct.acquire(request) {
            Ok(acquisition) => acquisition,
            Err(e) => {
                return PerceptionResult::rejected(
                    request.sequence,
                    request.ended_at,
                    order.due,
                    Rejection::NoAcquisition(e.to_string().into()),
                    EstimatorKind::Image,
                )
            }
        };
        // The fault stage: the wrong model fitted, the depth reported too shallow.
        let fitted = if order.faults.wrong_needle { FittedModel::Wrong } else { FittedModel::Mounted };
        let mut result = self.estimator.estimate(acquisition, &order.knowledge, fitted, order.due);
        if result.rejected.is_none() {
            if let Some(depth) = result.depth.as_mut() {
                *depth -= order.faults.depth_bias;
            }
        }
        result
    }

    fn pictures(&mut self, request: &PictureRequest) -> Option<AcquisitionPictures> {
        let mut pictures = self.estimator.pictures(request)?;
        pictures.inputs.faults = self.last_faults;
        Some(pictures)
    }
}

/// Localizes the needle in each acquisition (see the module docs).
pub struct ImageEstimator {
    needle: NeedleModel,
    /// A different model for the `perception.wrong_needle` fault.
    wrong_needle: NeedleModel,
    options: LocalizeOptions,
    /// The last confident tip estimate above the retina (frame O): the anchor of the encoder
    /// prediction. No prediction is fused before there is one.
    anchor: Option<Vector3<f64>>,
    /// Microcannula: volumes above the retina collected for the calibration, how many it
    /// averages (thesis Ch. 5: 5), and the result.
    calibration_volumes: Vec<Volume>,
    calibration_volumes_needed: usize,
    calibration: Option<NeedleCalibration>,
    /// The retinal surface of the anchor volume (above the retina, undeformed), frame S.
    reference_ilm: Option<Arc<SurfaceGrid>>,
    /// The confident tips above the retina of the current axial track (frame O).
    track: TipTrack,
    /// The retina's motion: each ILM registered against a reference ILM (`image_retina`).
    retina: RetinaTracker,
    /// The last volume and what was found in it, for the recording's pictures.
    last_seen: Option<SeenVolume>,
    /// A flexible needle placed by [`FlexibleTip::Detector`]: the learned ROI detector that
    /// measures its bend (`None` otherwise); and the bevel's roll last measured above the retina.
    detector: Option<perception::detector::LearnedDetector>,
    anchor_roll: Option<f64>,
    /// A debugging aid: with `SUBRETINAL_DUMP_VOLUMES=DIR` (read once, at construction) every
    /// rejected volume (frame S) is written as DIR/volume_SEQ.nii for `perception_debug`.
    dump_rejected: Option<std::path::PathBuf>,
}

/// One acquisition as perception saw it (frame S): the volume, the result's tip and depth, and
/// the surfaces the segmentation found.
struct SeenVolume {
    volume_seq: u64,
    inputs: AcquisitionInputs,
    volume: Volume,
    tip: Option<Vector3<f64>>,
    depth: Option<f64>,
    ilm: Option<Arc<SurfaceGrid>>,
    rpe: Option<Arc<SurfaceGrid>>,
}

impl ImageEstimator {
    /// `needle`: the scenario's needle name; `dims`: the scenario's `[oct]` a_scans × b_scans ×
    /// depth_px over the 3 × 3 × 2 mm field of `T_WO`.
    pub fn new(needle: &str, dims: [usize; 3]) -> Result<Self, ImageEstimatorError> {
        let model = NeedleModel::builtin(needle).ok_or_else(|| ImageEstimatorError::UnknownNeedle(needle.to_string()))?;
        let tuning = crate::control_core::tuning::WorkflowTuning::builtin().image_estimator;
        let wrong = if model.kind == NeedleKind::Microcannula { "30g" } else { "microcannula" };
        let wrong_needle = NeedleModel::builtin(wrong).ok_or_else(|| ImageEstimatorError::UnknownNeedle(wrong.to_string()))?;
        // Validate the dimensions once, so a bad scenario fails at construction, not per volume.
        OctScanner::new(dims, SCAN_RANGE_3MM, Isometry3::identity())?;
        Ok(Self {
            needle: model,
            wrong_needle,
            options: LocalizeOptions::default(),
            anchor: None,
            calibration_volumes: Vec::new(),
            calibration: None,
            reference_ilm: None,
            track: TipTrack::new(tuning.track_volumes, tuning.track_gate),
            calibration_volumes_needed: tuning.calibration_volumes,
            // The ILM is detected to whole voxels: its heights' quantum is the axial voxel size.
            retina: RetinaTracker::new(
                RegistrationOptions { height_resolution: SCAN_RANGE_3MM[2] / dims[2].max(1) as f64, ..RegistrationOptions::default() },
                tuning.retina_reference_coverage,
            ),
            last_seen: None,
            detector: None,
            anchor_roll: None,
            dump_rejected: std::env::var_os("SUBRETINAL_DUMP_VOLUMES").map(std::path::PathBuf::from),
        })
    }

    /// Place a flexible needle's tip in the tissue as `mode` says.
    /// (Loads the learned detector for [`FlexibleTip::Detector`] and a flexible needle.)
    pub fn with_flexible_tip(mut self, mode: FlexibleTip) -> Result<Self, ImageEstimatorError> {
        let measures_bend = mode == FlexibleTip::Detector && self.needle.kind == NeedleKind::Flexible;
        self.detector = if measures_bend { Some(perception::detector::LearnedDetector::builtin()?) } else { None };
        Ok(self)
    }

    /// The microcannula calibration made so far (Ch. 5).
    pub fn calibration(&self) -> Option<&NeedleCalibration> {
        self.calibration.as_ref()
    }
}

impl ImageEstimator {
    /// What the last acquisition showed, as `request` asks (the inputs' faults left default:
    /// the pipeline's fault stage knows them).
    pub fn pictures(&mut self, request: &PictureRequest) -> Option<AcquisitionPictures> {
        let seen = self.last_seen.take()?;
        let images = if request.images {
            let overlay = Overlay { tip: seen.tip, ilm: seen.ilm.as_deref(), rpe: seen.rpe.as_deref(), target_depth: request.target_depth, depth: seen.depth };
            match oct_images(&seen.volume, &overlay) {
                Ok(images) => images.into(),
                Err(e) => {
                    tracing::warn!(volume_seq = seen.volume_seq, "no pictures of the volume: {e}");
                    Vec::new()
                }
            }
        } else {
            Vec::new()
        };
        Some(AcquisitionPictures { volume_seq: seen.volume_seq, inputs: seen.inputs, images, volume: request.volume.then_some(seen.volume) })
    }

    /// The estimate of one acquisition (frame O), with what the workflow knows at its scan,
    /// fitting the `fitted` needle model; delivered at `produced_at`.
    pub fn estimate(&mut self, acquisition: Acquisition, knowledge: &WorkflowKnowledge, fitted: FittedModel, produced_at: f64) -> PerceptionResult {
        let scan = acquisition.scan;
        let stamp = ScanStamp { volume_seq: scan.sequence, acquired_at: scan.ended_at, produced_at };
        let reject = |reason| PerceptionResult::rejected(stamp.volume_seq, stamp.acquired_at, produced_at, reason, EstimatorKind::Image);
        let pattern = scan.pattern_in_o;
        let volume = acquisition.into_volume();
        let (model, options, localization) = self.localize_volume(&volume, fitted, &stamp);
        let mut result = localization.result.clone();
        result.acquired_at = stamp.acquired_at;
        result.produced_at = produced_at;
        result.source = EstimatorKind::Image;
        let to_o = |p: &Vector3<f64>| pattern.transform_point(&Point3::from(*p)).coords;

        // Only an axial track lets the encoders predict the tip: elsewhere
        // the tip also pivots, and a tip the volume cannot determine stays rejected.
        if knowledge.encoder.is_none() {
            self.track.clear();
        }
        let mut innovation = None;
        match &result.rejected {
            None if !localization.in_tissue => {
                let seen_o = result.tip.map(|t| to_o(&t));
                let predicted = knowledge.encoder.and_then(|e| self.track.predict(&e));
                innovation = seen_o.zip(predicted).map(|(seen, p)| (seen - p).norm());
                let ilm = localization.ilm.clone();
                if innovation.is_some_and(|d| d > self.track.gate()) {
                    // The image and the encoders disagree. At the ILM that is the contact itself
                    // (the tip's sections merge with the dimpled retina, so the image places the
                    // tip wrongly): then the tip is undetermined in this volume and the track's
                    // prediction is fused, as in the tissue. Above it nothing decides which is
                    // right: rejected. Neither anchors anything.
                    let predicted_s = predicted.map(|p| pattern.inverse_transform_point(&Point3::from(p)).coords);
                    let line = localization.axis.as_ref().map(|a| &a.line);
                    let fused = predicted_s.ok_or(Rejection::TipUndetermined).and_then(|p| self.fuse(&volume, &localization, &model, &p, line));
                    let contact_zone = -(self.track.gate() + self.options.tissue_contact_margin);
                    result = match fused {
                        Ok(f) if f.depth() > contact_zone => self.fused_result(&stamp, &localization, f),
                        _ => {
                            reject(Rejection::OffEncoderTrack { distance: innovation.unwrap_or(f64::NAN), volumes: self.track.len(), gate: self.track.gate() })
                        }
                    };
                } else {
                    let track_start = self.track.is_empty();
                    if let (Some(encoder), Some(seen)) = (knowledge.encoder, seen_o) {
                        // Consistent: the result's tip is the track's mean (`[image_estimator] track_volumes`),
                        // its depth under the undeformed ILM as a fused one's (Eq. 5.8, 5.9): a
                        // needle tens of µm above the ILM already disturbs this volume's surface
                        // under its tip (measured: 8 µm on the 30G 31 µm above it), which then
                        // also stayed in every fused depth to the end.
                        self.track.push(seen, encoder.along);
                        let line = localization.axis.as_ref().map(|a| a.line);
                        if let (Some(mean_o), Some(tip_s), Some(ilm)) = (self.track.predict(&encoder), result.tip, ilm.as_deref()) {
                            let mean_s = pattern.inverse_transform_point(&Point3::from(mean_o)).coords;
                            let ilm_z = match (&line, track_start) {
                                (Some(line), false) => self.undeformed_ilm_z(ilm, &mean_s, line),
                                _ => ilm.z_at(mean_s.x, mean_s.y, self.options.surface.tangent_k),
                            };
                            if let Some(ilm_z) = ilm_z {
                                result.rpe_margin = result.rpe_margin.map(|m| m - (mean_s.z - tip_s.z));
                                result.tip = Some(mean_s);
                                result.depth = Some(mean_s.z - ilm_z);
                                result.ilm_z_at_tip = Some(ilm_z);
                            }
                        }
                    }
                    // A confident volume above the retina anchors later encoder predictions and,
                    // for a microcannula, feeds the Ch. 5 calibration. Along a track the ILM of
                    // its first volume (at the stand-off, farthest from the retina) stays the
                    // reference of the undeformed ILM.
                    self.anchor = result.tip.map(|t| to_o(&t));
                    self.anchor_roll = result.roll.or(self.anchor_roll);
                    if knowledge.encoder.is_none() || track_start {
                        self.reference_ilm = ilm;
                    }
                    if model.kind == NeedleKind::Microcannula && self.calibration.is_none() && fitted == FittedModel::Mounted {
                        self.calibration_volumes.push(volume.clone());
                        if self.calibration_volumes.len() >= self.calibration_volumes_needed {
                            self.calibration = perception::calibrate_needle(&self.calibration_volumes, &model, &options).ok();
                            self.calibration_volumes.clear();
                        }
                    }
                }
            }
            Some(Rejection::TipUndetermined) => {
                if let Some(fused) = self.fuse_undetermined(&volume, &localization, &model, knowledge, &pattern, &stamp) {
                    result = fused;
                }
            }
            _ => {}
        }
        let inputs = AcquisitionInputs { scan, knowledge: *knowledge, faults: PerceptionFaults::default(), produced_at };
        self.conclude(result, volume, &localization, inputs, innovation)
    }

    /// The retina's motion (SR-CONSIST) from this volume's ILM with the needle left out, the
    /// volume kept for the recording's pictures, and the result in frame O.
    fn conclude(
        &mut self,
        mut result: PerceptionResult,
        volume: Volume,
        localization: &Localization,
        inputs: AcquisitionInputs,
        innovation: Option<f64>,
    ) -> PerceptionResult {
        let (pattern, volume_seq) = (inputs.scan.pattern_in_o, inputs.scan.sequence);
        let predicted_s = inputs.knowledge.predicted_tip_o.map(|p| pattern.inverse_transform_point(&Point3::from(p)).coords);
        let footprints = RetinaTracker::footprints(localization, &result, predicted_s.as_ref());
        result.retina_motion = self.retina.measure(volume_seq, localization, &footprints, &pattern);
        self.last_seen =
            Some(SeenVolume { volume_seq, inputs, volume, tip: result.tip, depth: result.depth, ilm: localization.ilm.clone(), rpe: localization.rpe.clone() });
        self.finish(result, volume_seq, &pattern, localization, innovation)
    }
}

impl ImageEstimator {
    /// Localize the needle model `fitted` names in `volume` (dumping a rejected volume where
    /// `SUBRETINAL_DUMP_VOLUMES` asks), with the options used.
    fn localize_volume(&self, volume: &Volume, fitted: FittedModel, stamp: &ScanStamp) -> (NeedleModel, LocalizeOptions, Localization) {
        let model = match fitted {
            FittedModel::Mounted => self.needle.clone(),
            FittedModel::Wrong => self.wrong_needle.clone(),
        };
        let options = LocalizeOptions { volume_seq: stamp.volume_seq, ..self.options.clone() };
        let localization = localize(volume, &model, self.calibration.as_ref(), &options);
        if let (Some(_), Some(dir)) = (&localization.result.rejected, &self.dump_rejected) {
            let path = dir.join(format!("volume_{:04}.nii", stamp.volume_seq));
            if let Err(e) = perception::io::write_nifti(&path, volume) {
                tracing::warn!(path = %path.display(), "could not dump the volume: {e}");
            }
        }
        (model, options, localization)
    }

    /// A tip the volume cannot determine (SPEC §5.6): the track's or the encoders' prediction
    /// fused with the volume (`fuse`), or its rejection; `None` without a prediction.
    fn fuse_undetermined(
        &self,
        volume: &Volume,
        localization: &Localization,
        model: &NeedleModel,
        knowledge: &WorkflowKnowledge,
        pattern: &Isometry3<f64>,
        stamp: &ScanStamp,
    ) -> Option<PerceptionResult> {
        let predicted_o = knowledge.encoder.and_then(|e| self.track.predict(&e).or(knowledge.predicted_tip_o.filter(|_| self.anchor.is_some())))?;
        let predicted_s = pattern.inverse_transform_point(&Point3::from(predicted_o)).coords;
        let line = localization.axis.as_ref().map(|a| &a.line);
        Some(match self.fuse(volume, localization, model, &predicted_s, line) {
            Ok(f) => self.fused_result(stamp, localization, f),
            Err(reason) => PerceptionResult::rejected(stamp.volume_seq, stamp.acquired_at, stamp.produced_at, reason, EstimatorKind::Image),
        })
    }
}

impl ImageEstimator {
    /// The undeformed ILM's z under `tip` (frame S), against the anchor volume's surface
    /// ([`perception::fusion::undeformed_ilm_z`]).
    fn undeformed_ilm_z(&self, ilm: &SurfaceGrid, tip: &Vector3<f64>, line: &perception::geometry::Line3) -> Option<f64> {
        fusion::undeformed_ilm_z(ilm, self.reference_ilm.as_deref(), tip, line, self.options.surface.tangent_k)
    }

    /// SPEC §5.6 fusion of the encoder-predicted tip `predicted_s` with this volume
    /// ([`perception::fusion::fuse_prediction`]).
    fn fuse(
        &self,
        volume: &Volume,
        localization: &Localization,
        model: &NeedleModel,
        predicted_s: &Vector3<f64>,
        axis_line: Option<&perception::geometry::Line3>,
    ) -> Result<FusedTip, Rejection> {
        let fused = fusion::fuse_prediction(volume, localization, model, predicted_s, axis_line, self.reference_ilm.as_deref(), &self.options)?;
        match (&self.detector, axis_line) {
            (Some(detector), Some(line)) => self.bend_fused(volume, localization, model, detector, fused, line),
            _ => Ok(fused),
        }
    }

    /// A flexible needle's fused tip moved by the bend its detections measure
    /// (`perception::bend`), its depth under the undeformed ILM there.
    fn bend_fused(
        &self,
        volume: &Volume,
        localization: &Localization,
        model: &NeedleModel,
        detector: &perception::detector::LearnedDetector,
        fused: FusedTip,
        line: &perception::geometry::Line3,
    ) -> Result<FusedTip, Rejection> {
        use perception::bend::{bent_tip, BendError, BendOptions, StraightPrediction};
        use perception::deformed::{detect_deformed, DeformedOptions, RoiDetector};
        if fused.depth() <= 0.0 {
            // Not under the ILM: nothing of the needle is in the tissue to bend.
            return Ok(fused);
        }
        let unmeasured = |reason: String| Rejection::BendUnmeasured(reason.into());
        let roll = self.anchor_roll.ok_or_else(|| unmeasured("no bevel roll measured above the retina".into()))?;
        let deformed = detect_deformed(volume, model, &DeformedOptions::default(), RoiDetector::Learned(detector)).map_err(|e| unmeasured(e.to_string()))?;
        // The undeformed ILM as the fusion measured it under the prediction: the anchor surface
        // moved by the retina's offset since (or this volume's own surface without an anchor).
        let k = self.options.surface.tangent_k;
        let surface = self.reference_ilm.as_deref().or(localization.ilm.as_deref()).ok_or(Rejection::NoRetinalSurface)?;
        let offset = surface.z_at(fused.tip.x, fused.tip.y, k).map(|z| fused.ilm_z - z).ok_or(Rejection::NoRetinaUnderPrediction)?;
        let ilm_z = |x: f64, y: f64| surface.z_at(x, y, k).map(|z| z + offset);
        // Base → tip descends into the retina (z is depth).
        let axis = if line.direction.z >= 0.0 { line.direction } else { -line.direction };
        let prediction = StraightPrediction { tip: fused.tip, axis, roll };
        let bent = match bent_tip(volume, model, &deformed.detections, &prediction, ilm_z, &BendOptions::default()) {
            Ok(bent) => bent,
            Err(BendError::NotInTissue) => return Ok(fused),
            Err(e) => return Err(unmeasured(e.to_string())),
        };
        let ilm_z_tip = ilm_z(bent.tip.x, bent.tip.y).ok_or(Rejection::NoRetinaUnderPrediction)?;
        tracing::debug!(
            bend_um = ?[bent.bend.x * 1e6, bent.bend.y * 1e6, bent.bend.z * 1e6],
            measured_um = ?[bent.measured.x * 1e6, bent.measured.y * 1e6, bent.measured.z * 1e6],
            significance = bent.significance,
            length_in_tissue_um = bent.length_in_tissue * 1e6,
            boxes_under = bent.boxes_under,
            boxes_behind = bent.boxes_behind,
            residual_px = bent.residual_px,
            detector_ms = deformed.detector_ms,
            "flexible needle bend"
        );
        Ok(FusedTip { tip: bent.tip, ilm_z: ilm_z_tip, rpe_margin: fused.rpe_margin.map(|m| m - bent.bend.z), confidence: fused.confidence })
    }

    /// A fused result (frame S) of the scan `stamp` names.
    fn fused_result(&self, stamp: &ScanStamp, localization: &Localization, fused: FusedTip) -> PerceptionResult {
        fused.result(stamp.volume_seq, stamp.acquired_at, stamp.produced_at, localization.axis.as_ref().map(|a| a.line.direction))
    }

    /// Frame S → O, the debug trace.
    fn finish(
        &self,
        mut result: PerceptionResult,
        volume_seq: u64,
        pattern: &Isometry3<f64>,
        localization: &perception::Localization,
        innovation: Option<f64>,
    ) -> PerceptionResult {
        let to_o = |p: &Vector3<f64>| pattern.transform_point(&Point3::from(*p)).coords;
        // Frame S → frame O (z, and so depth and the ILM height, are shared).
        result.tip = result.tip.map(|t| to_o(&t));
        result.axis = result.axis.map(|a| pattern.rotation * a);
        // Each volume's estimate, for diagnosing runs (`--log-level debug`; the recording holds
        // the truth to compare with).
        let motion = result.retina_motion.as_ref();
        let fix = self.retina.last_fix.as_ref();
        let registered = fix.and_then(|f| f.as_ref().ok()).map(|f| (f.milliseconds, &f.registration));
        tracing::debug!(
            volume_seq,
            retina_um = ?motion.map(|m| [m.translation.x * 1e6, m.translation.y * 1e6, m.translation.z * 1e6]),
            retina_sigma_um = ?motion.map(|m| m.uncertainty * 1e6),
            retina_ms = ?registered.map(|(ms, _)| ms),
            retina_cells = ?registered.map(|(_, r)| r.cells),
            retina_iterations = ?registered.map(|(_, r)| r.iterations),
            retina_inflation = ?registered.map(|(_, r)| r.correlation_inflation),
            retina_residual_um = ?registered.map(|(_, r)| r.residual_sigma * 1e6),
            retina_refused = ?fix.and_then(|f| f.as_ref().err()),
            "retina motion"
        );
        tracing::debug!(
            volume_seq,
            depth_um = ?result.depth.map(|d| d * 1e6),
            volume_depth_um = ?localization.result.depth.map(|d| d * 1e6),
            volume_tip_s_um = ?localization.result.tip.map(|t| [t.x * 1e6, t.y * 1e6, t.z * 1e6]),
            volume_ilm_z_um = ?localization.result.ilm_z_at_tip.map(|z| z * 1e6),
            tip_z_um = ?result.tip.map(|t| t.z * 1e6),
            ilm_z_um = ?result.ilm_z_at_tip.map(|z| z * 1e6),
            in_tissue = localization.in_tissue,
            confidence = result.confidence,
            track = self.track.len(),
            innovation_um = ?innovation.map(|d| d * 1e6),
            rejected = ?result.rejected,
            "image estimate"
        );
        result
    }
}

/// Which scan a result is of, and when it is due.
#[derive(Debug, Clone, Copy)]
struct ScanStamp {
    volume_seq: u64,
    acquired_at: f64,
    produced_at: f64,
}
