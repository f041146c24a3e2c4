//! The engine's simulated world and its referee, cycle by cycle: the recorded cycle with the
//! ground truth beside it (peaks, the true d_rcm, depth and RPE margin), and the faults put into
//! force when their trigger comes.

use super::*;
use crate::campaign::faults::DueFault;
use devices::oct::{NeedleBend, NeedleState};
use devices::oct_device::MOUNTED_NEEDLE_ROLL;

/// The simulated world's truth that the engine keeps beside the cycle: the true mount, the eye's
/// motion, the true tip of the last cycle, the peaks and the final depth the referee judges by,
/// and the injected faults' windows. Nothing here reaches the controller, the watchdog or
/// perception.
pub struct SimulatedTruth {
    /// The true robot mount in W (the controller only knows `nominal_mount`).
    pub(super) true_mount: Isometry3<f64>,
    /// The eye's displacement (fault `eye.translate` / `eye.rotate`), applied to W-points.
    pub(super) eye_motion: Isometry3<f64>,
    /// Eye motion still to apply: (motion per second as translation + axis-angle, seconds left).
    pub(super) eye_ramp: Option<(Vector3<f64>, Vector3<f64>, f64)>,
    /// The true tip, axis and slider of the last cycle, for the true speeds of this one.
    pub(super) last_true_tip: Option<Vector3<f64>>,
    pub(super) last_true_axis: Option<Vector3<f64>>,
    pub(super) last_true_slider: Option<f64>,
    /// Where the RCM point really is in the eye frame (the trocar), set at registration.
    pub(super) registered_rcm_eye: Option<Vector3<f64>>,
    /// One-shot master spike: until this time.
    pub(super) master_spike_until: f64,
    /// When the link fault's chaos window ends (a run over the robot link with a chaos proxy).
    pub(super) link_chaos_until: Option<f64>,
    /// Ground-truth depth when the insertion ended (m).
    pub final_true_depth: Option<f64>,
    /// The run's true peaks (d_rcm, tip speed, depth, RPE margin).
    pub peaks: Peaks,
    /// A flexible needle and how it bends in this eye's retina (SPEC §3: the 41G bends in
    /// tissue); `None` for a straight needle.
    pub(super) flexible: Option<(perception::NeedleModel, NeedleBend)>,
    /// Whether the tip has punctured the ILM (the membrane stays open once it has).
    pub(super) punctured: bool,
}

impl SimulatedTruth {
    /// The world at the start of a run, the robot mounted at `true_mount`, with the mounted
    /// `needle` in `eye`: a flexible one bends toward its bevel's sharp point (opposite the bevel
    /// face, the side the tissue's push on the face drives it), by the eye's curvature.
    pub(super) fn new(true_mount: Isometry3<f64>, needle: &str, eye: &EyeModel) -> Self {
        let flexible = perception::NeedleModel::builtin(needle)
            .filter(|m| m.kind == perception::NeedleKind::Flexible)
            .map(|model| (model, NeedleBend { curvature: eye.flexible_needle_curvature(), direction: MOUNTED_NEEDLE_ROLL + std::f64::consts::PI }));
        Self {
            true_mount,
            eye_motion: Isometry3::identity(),
            eye_ramp: None,
            last_true_tip: None,
            last_true_axis: None,
            last_true_slider: None,
            registered_rcm_eye: None,
            master_spike_until: f64::NEG_INFINITY,
            link_chaos_until: None,
            final_true_depth: None,
            peaks: Peaks { min_rpe_margin: f64::INFINITY, ..Peaks::default() },
            flexible,
            punctured: false,
        }
    }
}

/// The simulated needle now, in the eye frame: the kinematic shaft (its state with the bend and
/// the puncture), its base, and its real tip.
pub(super) struct TrueNeedle {
    pub(super) state: NeedleState,
    pub(super) base: Vector3<f64>,
    pub(super) tip: Vector3<f64>,
}

impl Engine<'_> {
    /// The simulated needle now (see [`TrueNeedle`]): a flexible one's tip moved by its bend in
    /// the tissue (the same tip the simulated OCT renders), its puncture of the ILM decided by
    /// the same contact (latched by [`Self::record_cycle`]); a straight one's tip is the
    /// kinematic tip.
    pub(super) fn true_needle(&self) -> TrueNeedle {
        let (tip, base, axis) = self.true_pose_in_eye();
        let mut state = NeedleState::new(tip, axis, MOUNTED_NEEDLE_ROLL);
        let Some((model, bend)) = &self.world.flexible else { return TrueNeedle { state, base, tip } };
        state = state.with_bend(*bend);
        state.punctured = self.world.punctured.then_some(true);
        let Ok(contact) = devices::oct::needle_contact(&self.eye, &state) else { return TrueNeedle { state, base, tip } };
        state.punctured = Some(contact.punctured);
        let up_eye = (self.world.eye_motion.inverse() * self.t_wo).rotation * Vector3::new(0.0, 0.0, -1.0);
        let real_tip = devices::oct::bent_tip_in_tissue(model, &state, &up_eye, contact.length_in_tissue).unwrap_or(tip);
        TrueNeedle { state, base, tip: real_tip }
    }
}

impl Engine<'_> {
    pub(super) fn record_cycle(&mut self, state: &RobotState, telemetry: &ControlTelemetry) {
        let needle = self.true_needle();
        self.world.punctured |= needle.state.punctured == Some(true);
        let measured = self.geometry.forward(&state.encoders);
        let to_w = |p: &Vector3<f64>| self.nominal_mount.transform_point(&Point3::from(*p)).coords;
        let (shaft_tip, true_base, true_axis, true_tip) = (needle.state.tip, needle.base, needle.state.axis, needle.tip);
        let true_depth = self.eye.depth_below_ilm(&true_tip);
        let true_rpe = self.eye.margin_to_rpe(&true_tip);
        // Peaks from ground truth (what really happened to the eye).
        let true_slider = self.robot.true_positions()[devices::kinematics::SLIDER];
        if let (Some(last_tip), Some(last_axis), Some(last_slider)) = (self.world.last_true_tip, self.world.last_true_axis, self.world.last_true_slider) {
            self.world.peaks.tip_speed = self.world.peaks.tip_speed.max((true_tip - last_tip).norm() / self.period);
            self.world.peaks.angular_speed = self.world.peaks.angular_speed.max(true_axis.angle(&last_axis) / self.period);
            self.world.peaks.slider_speed = self.world.peaks.slider_speed.max((true_slider - last_slider).abs() / self.period);
        }
        self.world.last_true_tip = Some(true_tip);
        self.world.last_true_axis = Some(true_axis);
        self.world.last_true_slider = Some(true_slider);
        if self.eye.in_retina_region(&true_tip) {
            self.world.peaks.depth = self.world.peaks.depth.max(true_depth);
            self.world.peaks.min_rpe_margin = self.world.peaks.min_rpe_margin.min(true_rpe);
        }
        // The needle's true distance from the registered RCM point (the trocar moves with the
        // eye): the true pose and the trocar both in the eye frame.
        let true_d_rcm = match self.world.registered_rcm_eye {
            Some(rcm) => crate::control_core::control::rcm_deviation(&shaft_tip, &true_base, &rcm),
            None => 0.0,
        };
        self.world.peaks.d_rcm = self.world.peaks.d_rcm.max(true_d_rcm);
        let status = self.last_status;
        let nan = f64::NAN;
        let tip = to_w(&measured.tip);
        let base = to_w(&measured.base);
        let axis = self.nominal_mount.transform_vector(&measured.axis);
        let setpoint = self.last_sent.map(|c| c.setpoint).unwrap_or(MotorVector::zeros());
        self.sink.record(RecordEvent::Cycle(CycleRecord {
            cycle: self.cycle,
            t: self.time,
            phase: self.state().name(),
            mode: self.controller.mode().name(),
            encoders: [state.encoders[0], state.encoders[1], state.encoders[2], state.encoders[3], state.encoders[4]],
            setpoint: [setpoint[0], setpoint[1], setpoint[2], setpoint[3], setpoint[4]],
            tip_w: [tip.x, tip.y, tip.z],
            base_w: [base.x, base.y, base.z],
            axis_w: [axis.x, axis.y, axis.z],
            d_rcm: status.and_then(|s| s.d_rcm).unwrap_or(telemetry.d_rcm),
            lambda: telemetry.lambda,
            tip_speed: status.map(|s| s.tip_speed).unwrap_or(nan),
            angular_speed: status.map(|s| s.angular_speed).unwrap_or(nan),
            slider_speed: status.map(|s| s.slider_speed).unwrap_or(nan),
            predicted_depth: status.and_then(|s| s.predicted_depth).unwrap_or(nan),
            depth_margin: status.and_then(|s| s.depth_margin).unwrap_or(nan),
            true_depth,
            true_rpe_margin: true_rpe,
            true_tip_w: [true_tip.x, true_tip.y, true_tip.z],
            true_tip_room: {
                let room = self.world.eye_motion.transform_point(&Point3::from(true_tip)).coords;
                [room.x, room.y, room.z]
            },
            true_d_rcm,
            gate_held: self.last_sent.is_some_and(|c| c.mode == MotionMode::Hold) && self.controller.mode() != MotionMode::Hold,
            tripped: status.is_some_and(|s| s.tripped),
        }));
    }

    /// Activate faults whose trigger has come (time or phase).
    pub(super) fn apply_faults(&mut self) {
        let phase = self.state().name();
        while let Some(DueFault { spec: fault, record }) = self.faults.take_due(self.time, phase) {
            self.log.log(LogEvent::Fault { t: self.time, id: fault.id });
            self.sink.record(RecordEvent::Fault(record));
            let robot_time = match &self.robot {
                RobotLink::Inline(robot) => robot.time(),
                RobotLink::Remote(_) | RobotLink::Network(_) => self.time,
            };
            let effect = self.active_faults.activate(&fault, self.robot.faults_mut(), robot_time, &mut self.controller);
            self.robot.commit_faults();
            if effect.kill_watchdog {
                self.watchdog_alive = false;
            }
            if fault.id == crate::campaign::faults::FaultKind::CalibrationOutliers {
                self.perception.calibration_outliers_left = self.active_faults.calibration_outliers;
                self.perception.calibration_outliers_to_place = self.active_faults.calibration_outliers;
            }
            if let Some(stall) = effect.control_stall {
                match self.clock.timing() {
                    Timing::Simulated => self.stall_until = self.time + stall,
                    // On the wall clock the control thread really stops (a fault hook: the one
                    // place the cycle may block), and the clock finds the lost periods.
                    Timing::WallClock => std::thread::sleep(std::time::Duration::from_secs_f64(stall)),
                }
            }
            if let Some((translation, rotation, duration)) = effect.eye_motion {
                self.world.eye_ramp = Some((translation / duration, rotation / duration, duration));
            }
            if let crate::campaign::faults::FaultParams::MasterSpike(spike) = fault.params {
                self.world.master_spike_until = self.time + spike.duration_s;
            }
            if let Some(switches) = self.robot.link_fault_switches() {
                if let Some((action, rate, duration)) = effect.link_chaos {
                    switches.chaos.set(action, rate);
                    self.world.link_chaos_until = Some(self.time + duration);
                }
                if effect.kill_server {
                    switches.server_stop.store(true, std::sync::atomic::Ordering::SeqCst);
                }
            }
            self.faults.fired.push((fault, self.time));
        }
        if self.world.link_chaos_until.is_some_and(|until| self.time >= until) {
            if let Some(switches) = self.robot.link_fault_switches() {
                switches.chaos.clear();
            }
            self.world.link_chaos_until = None;
        }
        // Eye motion is a movement over time, not a jump: apply this cycle's share.
        if let Some((velocity, angular, left)) = self.world.eye_ramp {
            let dt = self.period.min(left);
            let step = Isometry3::from_parts(Translation3::from(velocity * dt), UnitQuaternion::from_scaled_axis(angular * dt));
            self.world.eye_motion = step * self.world.eye_motion;
            self.world.eye_ramp = if left - dt > 1e-12 { Some((velocity, angular, left - dt)) } else { None };
        }
    }
}
