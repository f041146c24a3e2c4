//! The engine's perception schedule (SPEC §5, §8): OCT acquisitions requested at the control
//! clock, the scene of each published to the simulated world's feed at the end of its scan (for
//! the simulated OCT or the surrogate, never for the estimator), the scan order with what the
//! workflow knows, and estimates released to the watchdog, the recording and the supervisor when
//! they are due.

use super::*;
use crate::control_core::orchestra::{PerceptionDone, PerceptionJob};
use crate::estimator::{AcquisitionPictures, PictureRequest, ScanOrder, WorkflowKnowledge};
use devices::oct::OctFault;
use devices::oct_device::{PerceptionFaults, ScanRequest, SimulatedScene};

/// The engine's perception schedule: the link to the perception worker, the acquisitions in
/// flight, the estimates released and what the phases ask of the next scans.
pub struct PerceptionSchedule<'s> {
    /// The perception worker behind channels (the estimator never runs on the control thread).
    pub link: PerceptionLink<'s>,
    pub(super) pending: VecDeque<PendingResult>,
    pub(super) volume_seq: u64,
    pub last_estimate: Option<PerceptionResult>,
    /// Slider position when the last usable estimate's volume was acquired.
    pub slider_at_last_estimate: f64,
    /// Estimates released so far.
    pub estimates_released: u64,
    /// While a phase waits for the next estimate: that estimate, once released
    /// (`capture_next_estimate`).
    pub(super) captured_estimate: Option<PerceptionResult>,
    pub(super) capture_next_estimate: bool,
    pub(super) last_volume_request: f64,
    /// Request a volume this often (s) whenever none is outstanding; 0: only on request.
    pub stream_volumes_every: f64,
    /// Set by the phases while the needle moves only along its own axis (the RCM phase's
    /// closing in on the stand-off, the insertion and its hold): the acquisitions then carry an
    /// [`EncoderTrack`] for the image estimator's averaging and fusion (SPEC §5.6).
    pub axial_track: bool,
    /// Injected calibration outliers still to place: (offset m, count); the phases clear it
    /// when the calibration ends (volumes acquired later get none).
    pub calibration_outliers_left: Option<(f64, usize)>,
    /// The same count for volumes acquired before the phases cleared it and released since.
    pub(super) calibration_outliers_to_place: Option<(f64, usize)>,
    /// The scan pattern every acquisition asks for (`crate::control_core::scan_plan`).
    pub scan_pattern: devices::ScanPattern,
    /// Where the simulated world publishes each scan's scene for the simulated OCT or the
    /// surrogate (ground truth: never read by the image estimator); `None` with a device that
    /// images the world itself.
    pub scene_feed: Option<devices::oct_device::SceneFeed>,
}

impl<'s> PerceptionSchedule<'s> {
    /// No scan yet: acquisitions through `link` with `scan_pattern`, the slider at `slider`.
    pub(super) fn new(link: PerceptionLink<'s>, scan_pattern: devices::ScanPattern, slider: f64) -> Self {
        Self {
            link,
            pending: VecDeque::with_capacity(PENDING_ACQUISITIONS),
            volume_seq: 0,
            last_estimate: None,
            slider_at_last_estimate: slider,
            estimates_released: 0,
            captured_estimate: None,
            capture_next_estimate: false,
            last_volume_request: f64::NEG_INFINITY,
            stream_volumes_every: 0.0,
            axial_track: false,
            calibration_outliers_left: None,
            calibration_outliers_to_place: None,
            scan_pattern,
            scene_feed: None,
        }
    }
}

impl Engine<'_> {
    /// Start an OCT acquisition now. The volume is complete after `a_scans × b_scans` A-scans
    /// at the scenario's A-scan rate (`[oct] a_scan_rate_hz`); its estimate is due after the
    /// processing latency.
    pub fn request_volume(&mut self) -> u64 {
        self.perception.volume_seq += 1;
        self.perception.last_volume_request = self.time;
        if self.active_faults.oct_dropout {
            // The volume never arrives.
            return self.perception.volume_seq;
        }
        let o = &self.scenario.oct;
        let acquisition = (o.a_scans * o.b_scans) as f64 / o.a_scan_rate_hz;
        let latency = o.processing_latency_s + self.active_faults.oct_late;
        self.perception.pending.push_back(PendingResult::Acquiring {
            volume_seq: self.perception.volume_seq,
            started_at: self.time,
            acquired_at: self.time + acquisition,
            latency,
        });
        self.perception.volume_seq
    }

    /// Whether a requested volume's result is still outstanding.
    pub fn perception_pending(&self) -> bool {
        !self.perception.pending.is_empty()
    }

    /// The simulated world at the end of a scan (ground truth, for the simulated devices).
    pub(super) fn scene(&self, sequence: u64, acquired_at: f64) -> SimulatedScene {
        let f = &self.active_faults;
        let fault = if f.oct_blank {
            OctFault::Blank
        } else if f.oct_saturate {
            OctFault::Saturated
        } else if f.oct_noise > 0.0 {
            OctFault::noise_burst(f.oct_noise.clamp(0.0, 128.0))
        } else {
            OctFault::None
        };
        let needle = self.true_needle();
        let real_tip_eye = needle.tip;
        // The OCT is fixed to the microscope (the room), the eye may have moved in it.
        let (_, axis_w) = self.true_pose_in_room();
        SimulatedScene {
            sequence,
            acquired_at,
            tip_eye: needle.state.tip,
            axis_eye: needle.state.axis,
            bend: needle.state.bend,
            punctured: needle.state.punctured == Some(true),
            oct_in_eye: self.world.eye_motion.inverse() * self.t_wo,
            tip_w: self.world.eye_motion.transform_point(&Point3::from(real_tip_eye)).coords,
            axis_w,
            t_wo: self.t_wo,
            depth: self.eye.depth_below_ilm(&real_tip_eye),
            rpe_margin: self.eye.margin_to_rpe(&real_tip_eye),
            fault,
        }
    }

    /// What the workflow knows at the end of a scan: the scan's placement, the encoder
    /// prediction and the axial track. Never the simulator's truth.
    pub(super) fn knowledge(&self) -> WorkflowKnowledge {
        WorkflowKnowledge { t_wo: self.t_wo, predicted_tip_o: self.predicted_tip_o(), encoder: self.encoder_track() }
    }

    /// The fault stage's perception faults active now.
    fn perception_faults(&self) -> PerceptionFaults {
        PerceptionFaults { depth_bias: self.active_faults.depth_bias, wrong_needle: self.active_faults.wrong_needle }
    }

    /// Where the controller has the tip along its axis, and that axis in O, while the needle
    /// moves only along its axis (`axial_track`).
    pub(super) fn encoder_track(&self) -> Option<EncoderTrack> {
        let pose = self.reference_pose();
        self.perception.axial_track.then(|| EncoderTrack { along: pose.tip.dot(&pose.axis), axis_o: self.believed_axis_o() })
    }

    /// The needle axis the controller believes (its reference pose in R), in O through the
    /// hand-eye `T_RO` once it is calibrated, else through the nominal mount and `T_WO`.
    pub(super) fn believed_axis_o(&self) -> Vector3<f64> {
        let axis_r = self.reference_pose().axis;
        match self.context.hand_eye.as_ref() {
            Some(hand_eye) => hand_eye.t_ro.inverse_transform_vector(&axis_r),
            None => self.t_wo.inverse_transform_vector(&self.nominal_mount.transform_vector(&axis_r)),
        }
    }

    /// The encoder prediction of the tip in O (SPEC §5.6): the last usable estimate's tip
    /// advanced by the slider travel since that estimate along the needle axis the controller
    /// believes (its reference pose in R), mapped into O through the hand-eye `T_RO` once it is
    /// calibrated, else through the nominal mount and `T_WO` — never through the simulator's truth.
    pub(super) fn predicted_tip_o(&self) -> Option<Vector3<f64>> {
        let tip = self.perception.last_estimate.as_ref()?.tip?;
        let advance = self.commanded_slider() - self.perception.slider_at_last_estimate;
        Some(tip + self.believed_axis_o() * advance)
    }

    /// The true needle tip and axis in the room frame (W at the start of the run).
    pub fn true_pose_in_room(&self) -> (Vector3<f64>, Vector3<f64>) {
        let pose = self.geometry.forward(&self.robot.true_positions());
        (self.world.true_mount.transform_point(&Point3::from(pose.tip)).coords, self.world.true_mount.transform_vector(&pose.axis))
    }

    /// What the recording keeps of each acquisition, with the scenario's target depth.
    fn picture_request(&self) -> PictureRequest {
        PictureRequest { target_depth: Some(self.scenario.target_depth()), ..self.sink.pictures() }
    }

    pub(super) fn progress_perception(&mut self) {
        // Completed acquisitions go to the perception worker.
        for index in 0..self.perception.pending.len() {
            if let PendingResult::Acquiring { volume_seq, started_at, acquired_at, latency } = self.perception.pending[index] {
                if acquired_at <= self.time + 1e-12 {
                    if let Some(feed) = &self.perception.scene_feed {
                        // A full feed leaves the scan without a scene: its device refuses it.
                        feed.publish(self.scene(volume_seq, acquired_at));
                    }
                    let request = self.picture_request();
                    let due = acquired_at + latency;
                    let order = ScanOrder {
                        request: ScanRequest { sequence: volume_seq, pattern: self.perception.scan_pattern, started_at, ended_at: acquired_at },
                        knowledge: self.knowledge(),
                        faults: self.perception_faults(),
                        due,
                    };
                    if let PerceptionLink::Remote(remote) = &self.perception.link {
                        remote.send(PerceptionJob { order, pictures: request });
                    }
                    let outliers_armed = self.perception.calibration_outliers_left.is_some();
                    self.perception.pending[index] = PendingResult::InFlight { volume_seq, due, outliers_armed };
                }
            }
        }
        while let Some(PendingResult::InFlight { volume_seq, due, outliers_armed }) = self.perception.pending.front().copied() {
            if due > self.time + 1e-12 {
                break;
            }
            let PerceptionLink::Remote(remote) = &mut self.perception.link else {
                // A stopped link answers nothing: the volume is lost.
                self.perception.pending.pop_front();
                continue;
            };
            let arrived = match self.clock.timing() {
                // Modelled perception time: wait for the worker (a lost job gives up after a
                // minute and counts as a dropout).
                Timing::Simulated => Some(remote.wait_for(volume_seq, std::time::Duration::from_secs(60))),
                // Real perception time: take it when it is there.
                Timing::WallClock => remote.take(volume_seq).map(Some),
            };
            match arrived {
                None => break,
                Some(None) => {
                    self.perception.pending.pop_front();
                }
                Some(Some(PerceptionDone { mut result, pictures, .. })) => {
                    if outliers_armed {
                        self.place_calibration_outlier(volume_seq, &mut result);
                    }
                    self.perception.pending.pop_front();
                    self.release_estimate(result, pictures);
                }
            }
        }
        if self.perception.stream_volumes_every > 0.0
            && self.perception.pending.is_empty()
            && self.time - self.perception.last_volume_request >= self.perception.stream_volumes_every
        {
            self.request_volume();
        }
    }

    /// An injected calibration outlier on every third volume's tip while any are left to place
    /// (`calibration.outliers`), for a volume acquired while the fault was in force. The count
    /// goes down in volume order, as the estimates are released.
    fn place_calibration_outlier(&mut self, volume_seq: u64, result: &mut PerceptionResult) {
        let (Some((offset, left)), Some(tip)) = (self.perception.calibration_outliers_to_place.as_mut(), result.tip.as_mut()) else { return };
        if *left > 0 && volume_seq.is_multiple_of(3) {
            tip.x += *offset;
            *left -= 1;
            if let Some(public) = self.perception.calibration_outliers_left.as_mut() {
                public.1 = *left;
            }
        }
    }

    /// A finished estimate reaches the watchdog, the recording and the supervisor; its
    /// acquisition's pictures reach the recording.
    pub(super) fn release_estimate(&mut self, result: PerceptionResult, pictures: Option<Box<AcquisitionPictures>>) {
        if self.watchdog_alive {
            self.watchdog.on_perception(&result);
        }
        let usable = result.rejected.is_none();
        if usable {
            self.perception.slider_at_last_estimate = self.commanded_slider();
        }
        let tip_w = result.tip.map(|t| {
            let w = self.t_wo.transform_point(&Point3::from(t)).coords;
            [w.x, w.y, w.z]
        });
        self.sink.record(RecordEvent::Perception { t: self.time, result: result.clone(), tip_w });
        if let Some(pictures) = pictures {
            self.sink.record(RecordEvent::Oct { t: self.time, pictures });
        }
        if usable {
            self.perception.last_estimate = Some(result.clone());
        }
        self.perception.estimates_released += 1;
        if self.perception.capture_next_estimate {
            self.perception.captured_estimate = Some(result);
            self.perception.capture_next_estimate = false;
        }
    }

    /// Keep the next estimate released (and only that one) for [`Engine::take_captured_estimate`].
    pub(crate) fn capture_next_estimate(&mut self) {
        self.perception.captured_estimate = None;
        self.perception.capture_next_estimate = true;
    }

    /// The estimate kept since `capture_next_estimate`, if one was released.
    pub(crate) fn take_captured_estimate(&mut self) -> Option<PerceptionResult> {
        self.perception.capture_next_estimate = false;
        self.perception.captured_estimate.take()
    }
}
