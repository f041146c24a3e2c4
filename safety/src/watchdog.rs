//! The independent watchdog (SPEC §8): owns one monitor per requirement, evaluates them every
//! cycle from the raw robot state, the commands that reached the robot, the perception results
//! and the supervisor's context, and latches the first trip until an operator acknowledges it.
//!
//! `tick` does not allocate in the steady state: every buffer is sized at construction; only a
//! trip (its message and the trip list) and `on_perception` (queueing a result) allocate.

use crate::context::SafetyContext;
use crate::gate::GateHandle;
use crate::limits::Limits;
use crate::monitors::{
    validate_against_robot, AccelMonitor, BlindMonitor, CalMonitor, ConfigViolation, ConsistMonitor, DepthEstimateRecord, DepthMonitor, ModeMonitor,
    PlausMonitor, RcmMonitor, SpeedMonitor, TimingMonitor, TrackMonitor,
};
use crate::motion::{HistoryPoint, KinematicHistory, KinematicSample, MotionTracker};
use crate::requirement::{RequirementId, RequirementSet, Trip, TripSummary, Verdict};
use crate::stopping::StoppingModel;
use devices::kinematics::{RobotGeometry, SLIDER};
use devices::{ConfigError, MotorCommand, RobotParams, RobotState};
use perception::PerceptionResult;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Perception results queued between two ticks before the oldest is dropped.
pub const PERCEPTION_QUEUE: usize = 16;

/// Why a watchdog could not be built: always the limits (bad input). The message holds the
/// cause's, so the cause is not also its `source` (an error chain would print it twice).
#[derive(Debug, thiserror::Error)]
pub enum WatchdogError {
    #[error("watchdog limits invalid: {0}")]
    Limits(ConfigError),
    #[error("watchdog limits inconsistent with the robot (SR-CONFIG): {0}")]
    Inconsistent(ConfigViolation),
}

impl From<ConfigError> for WatchdogError {
    fn from(error: ConfigError) -> Self {
        WatchdogError::Limits(error)
    }
}

impl From<ConfigViolation> for WatchdogError {
    fn from(error: ConfigViolation) -> Self {
        WatchdogError::Inconsistent(error)
    }
}

/// Why an acknowledgement was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AcknowledgeError {
    #[error("an acknowledgement needs the operator's name")]
    NoOperator,
    #[error("the watchdog is not tripped")]
    NotTripped,
}

/// An operator's acknowledgement of a latched trip, kept for the record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Acknowledgement {
    pub operator: String,
    pub trip: TripSummary,
    /// Cycle and time of the last tick before the acknowledgement.
    pub cycle: u64,
    pub time: f64,
}

/// Everything the watchdog computed in one cycle, for the recorder (SPEC §10), plus the latch.
/// `Copy`: recording it never allocates. Speeds and accelerations are the raw windowed
/// estimates; the monitors decide on their quantisation-safe lower bounds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct WatchdogStatus {
    pub cycle: u64,
    pub time: f64,
    /// d_rcm (Eq. 2.12), m; `None` before the RCM point is registered.
    pub d_rcm: Option<f64>,
    pub tip_speed: f64,
    pub angular_speed: f64,
    /// Signed, m/s (positive = advancing).
    pub slider_speed: f64,
    pub max_motor_speed: f64,
    pub tip_accel: f64,
    pub angular_accel: f64,
    pub max_motor_accel: f64,
    pub predicted_depth: Option<f64>,
    /// Distance of the predicted depth to the nearest depth limit (m, negative beyond it).
    pub depth_margin: Option<f64>,
    /// Predicted height of the tip above the RPE (m).
    pub rpe_margin: Option<f64>,
    pub height_above_ilm: Option<f64>,
    /// Slider advance beyond the last depth estimate (m), in insertion.
    pub blind_advance: Option<f64>,
    /// Largest |setpoint − encoder| over the motors (m).
    pub tracking_error: f64,
    /// Age of the robot state (s).
    pub state_age: f64,
    /// Last OCT-vs-kinematic tip discrepancy (m).
    pub consistency_error: Option<f64>,
    /// The trocar's displacement from the RCM point inferred from the retina's motion (m).
    #[serde(default)]
    pub trocar_displacement: Option<f64>,
    pub warnings: RequirementSet,
    /// Requirements that tripped in this cycle.
    pub new_trips: RequirementSet,
    pub tripped: bool,
    /// The first trip since the last acknowledgement.
    pub latched: Option<TripSummary>,
}

/// The watchdog: its own limits, geometry and monitors.
#[derive(Debug)]
pub struct Watchdog {
    limits: Limits,
    geometry: RobotGeometry,
    pub rcm: RcmMonitor,
    pub speed: SpeedMonitor,
    pub accel: AccelMonitor,
    pub depth: DepthMonitor,
    pub blind: BlindMonitor,
    pub track: TrackMonitor,
    pub plaus: PlausMonitor,
    pub timing: TimingMonitor,
    pub consist: ConsistMonitor,
    pub cal: CalMonitor,
    pub mode: ModeMonitor,
    motion: MotionTracker,
    history: KinematicHistory,
    pending: Vec<PerceptionResult>,
    depth_estimate: Option<DepthEstimateRecord>,
    consistency_error: Option<f64>,
    trocar_displacement: Option<f64>,
    latched: Option<Trip>,
    tripped_since_ack: RequirementSet,
    trips: Vec<Trip>,
    acknowledgements: Vec<Acknowledgement>,
    gate: Option<GateHandle>,
    seen_rejections: u64,
    last_status: WatchdogStatus,
}

impl Watchdog {
    /// Build a watchdog on its own validated copy of the limits, checked against the robot.
    pub fn new(limits: Limits, robot: &RobotParams) -> Result<Self, WatchdogError> {
        limits.validate(Path::new("<watchdog limits>"))?;
        validate_against_robot(&limits, robot)?;
        let geometry = RobotGeometry::from_params(robot);
        let rate = limits.control.rate_hz;
        let f = &limits.safety;
        let motion = MotionTracker::new(&geometry, robot.motors.encoder_resolution, rate, f.speed_window, f.accel_window);
        // Packets may come at most at the control rate; twice that for margin.
        let history = KinematicHistory::new(f.consistency_history, 2.0 * rate);
        let stopping = StoppingModel::new(&limits, robot);
        Ok(Self {
            rcm: RcmMonitor::new(&limits, stopping),
            speed: SpeedMonitor::new(&limits, robot),
            accel: AccelMonitor::new(&limits, robot),
            depth: DepthMonitor::new(&limits, stopping),
            blind: BlindMonitor::new(&limits),
            track: TrackMonitor::new(&limits),
            plaus: PlausMonitor::new(&limits, robot),
            timing: TimingMonitor::new(&limits),
            consist: ConsistMonitor::new(&limits),
            cal: CalMonitor::new(&limits),
            mode: ModeMonitor::new(&limits),
            motion,
            history,
            pending: Vec::with_capacity(PERCEPTION_QUEUE),
            depth_estimate: None,
            consistency_error: None,
            trocar_displacement: None,
            latched: None,
            tripped_since_ack: RequirementSet::EMPTY,
            trips: Vec::with_capacity(32),
            acknowledgements: Vec::new(),
            gate: None,
            seen_rejections: 0,
            last_status: WatchdogStatus::default(),
            limits,
            geometry,
        })
    }

    /// Let the watchdog drive a gate: it trips the gate on a trip, beats its heartbeat every tick,
    /// and treats commands the gate rejected as violations of their requirement.
    pub fn attach_gate(&mut self, handle: GateHandle) {
        self.seen_rejections = handle.rejections().0;
        self.gate = Some(handle);
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    pub fn geometry(&self) -> &RobotGeometry {
        &self.geometry
    }

    pub fn is_tripped(&self) -> bool {
        self.latched.is_some()
    }

    /// The first trip since the last acknowledgement.
    pub fn latched_trip(&self) -> Option<&Trip> {
        self.latched.as_ref()
    }

    /// Every trip recorded (each requirement at most once per latch), oldest first.
    pub fn trips(&self) -> &[Trip] {
        &self.trips
    }

    pub fn acknowledgements(&self) -> &[Acknowledgement] {
        &self.acknowledgements
    }

    pub fn last_status(&self) -> &WatchdogStatus {
        &self.last_status
    }

    /// The depth estimate SR-DEPTH and SR-BLIND currently predict from.
    pub fn depth_estimate(&self) -> Option<&DepthEstimateRecord> {
        self.depth_estimate.as_ref()
    }

    /// Queue a perception result; it is evaluated (latency, consistency, depth) at the next tick,
    /// where the context (T_RO) and the kinematic history are at hand.
    pub fn on_perception(&mut self, result: &PerceptionResult) {
        if self.pending.len() >= PERCEPTION_QUEUE {
            self.pending.remove(0);
        }
        self.pending.push(result.clone());
    }

    /// Record a violation found outside `tick` (e.g. an SR-CONFIG check at load) as a trip.
    pub fn raise(&mut self, trip: Trip) {
        let mut status = self.last_status;
        self.record_trip(trip, &mut status);
        self.last_status = status;
    }

    /// Operator acknowledgement: clears the latch (and the gate's trip). A violation that
    /// persists trips again on the next tick.
    pub fn acknowledge(&mut self, operator: &str) -> Result<Acknowledgement, AcknowledgeError> {
        let operator = operator.trim();
        if operator.is_empty() {
            return Err(AcknowledgeError::NoOperator);
        }
        let gate_tripped = self.gate.as_ref().is_some_and(GateHandle::is_tripped);
        let trip = match (self.latched.take(), gate_tripped) {
            (Some(trip), _) => trip,
            // The gate latched while this watchdog had not ticked since (stale heartbeat).
            (None, true) => Trip {
                requirement: RequirementId::Timing,
                cycle: self.last_status.cycle,
                time: self.last_status.time,
                measured: f64::NAN,
                limit: self.limits.safety.heartbeat_timeout,
                message: "safety gate latched on a stale watchdog heartbeat".into(),
            },
            (None, false) => return Err(AcknowledgeError::NotTripped),
        };
        self.tripped_since_ack = RequirementSet::EMPTY;
        self.speed.reset();
        self.accel.reset();
        self.track.reset();
        self.blind.reset();
        if let Some(gate) = &self.gate {
            self.seen_rejections = gate.rejections().0;
            gate.clear_trip();
        }
        let ack = Acknowledgement { operator: operator.to_string(), trip: trip.summary(), cycle: self.last_status.cycle, time: self.last_status.time };
        self.acknowledgements.push(ack.clone());
        self.last_status.tripped = false;
        self.last_status.latched = None;
        Ok(ack)
    }

    /// Evaluate every monitor for one cycle. `last_command` is the command that went to the
    /// robot (the gate's output, pass or hold), `time` the watchdog's clock (same clock as the
    /// robot stamps and the gate's `now`).
    pub fn tick(&mut self, cycle: u64, time: f64, state: &RobotState, last_command: Option<&MotorCommand>, context: &SafetyContext) -> WatchdogStatus {
        let mut status = WatchdogStatus { cycle, time, ..WatchdogStatus::default() };

        // SR-PLAUS first: implausible encoders must not feed the kinematic monitors.
        let plaus = self.plaus.check(state, last_command);
        self.apply(RequirementId::Plaus, plaus.verdict, &mut status);

        let timing = self.timing.check(time, state, plaus.new_packet, last_command, context.perception_required);
        status.state_age = timing.state_age;
        self.apply(RequirementId::Timing, timing.verdict, &mut status);

        let fresh_sample = plaus.usable && plaus.new_packet;
        if fresh_sample {
            let sample = KinematicSample::new(&self.geometry, state.time, state.encoders);
            self.motion.push(sample);
            self.history.push(HistoryPoint { time: sample.time, tip: sample.tip, slider: sample.motors[SLIDER] });
        }

        self.process_perception(time, context, &mut status);
        status.consistency_error = self.consistency_error;
        status.trocar_displacement = self.trocar_displacement;

        if let Some(sample) = self.motion.latest() {
            let (d_rcm, verdict) = self.rcm.check(&sample, context.rcm_point.as_ref());
            status.d_rcm = d_rcm;
            self.apply(RequirementId::Rcm, verdict, &mut status);

            let est = *self.motion.estimate();
            status.tip_speed = est.tip_speed;
            status.angular_speed = est.angular_speed;
            status.slider_speed = est.slider_speed;
            status.max_motor_speed = est.max_motor_speed;
            status.tip_accel = est.tip_accel;
            status.angular_accel = est.angular_accel;
            status.max_motor_accel = est.max_motor_accel;
            if fresh_sample {
                let verdict = self.speed.check(&est, context);
                self.apply(RequirementId::Speed, verdict, &mut status);
                let verdict = self.accel.check(&est, context);
                self.apply(RequirementId::Accel, verdict, &mut status);
            }

            let depth = self.depth.check(&sample, self.depth_estimate.as_ref(), context);
            status.predicted_depth = depth.predicted_depth;
            status.depth_margin = depth.depth_margin;
            status.rpe_margin = depth.rpe_margin;
            status.height_above_ilm = depth.height_above_ilm;
            self.apply(RequirementId::Depth, depth.verdict, &mut status);

            let (advance, verdict) = self.blind.check(time, sample.motors[SLIDER], self.depth_estimate.as_ref(), context);
            status.blind_advance = advance;
            self.apply(RequirementId::Blind, verdict, &mut status);
        }

        if plaus.usable {
            let (tracking_error, verdict) = self.track.check(last_command, &state.encoders);
            status.tracking_error = tracking_error;
            self.apply(RequirementId::Track, verdict, &mut status);
        }

        let verdict = self.cal.check(context);
        self.apply(RequirementId::Cal, verdict, &mut status);
        let verdict = self.mode.check(last_command, context);
        self.apply(RequirementId::Mode, verdict, &mut status);

        if let Some(gate) = self.gate.clone() {
            // The gate latched on its own (stale heartbeat: this watchdog stalled).
            if let (Some(requirement), None) = (gate.tripped_by(), &self.latched) {
                let verdict =
                    Verdict::violation(1.0, 0.0, crate::inline_text!("safety gate latched a hold ({requirement}): the watchdog heartbeat went stale"));
                self.apply(requirement, verdict, &mut status);
            }
            let (count, requirement) = gate.rejections();
            if count > self.seen_rejections {
                let rejected = count - self.seen_rejections;
                self.seen_rejections = count;
                let requirement = requirement.unwrap_or(RequirementId::Mode);
                let verdict = Verdict::violation(rejected as f64, 0.0, crate::inline_text!("safety gate rejected {rejected} command(s) ({requirement})"));
                self.apply(requirement, verdict, &mut status);
            }
        }

        status.tripped = self.latched.is_some();
        status.latched = self.latched.as_ref().map(Trip::summary);
        if let Some(gate) = &self.gate {
            if let Some(trip) = &self.latched {
                gate.trip(trip.requirement);
            }
            gate.heartbeat(time);
        }
        self.last_status = status;
        status
    }

    fn process_perception(&mut self, time: f64, context: &SafetyContext, status: &mut WatchdogStatus) {
        let mut index = 0;
        while index < self.pending.len() {
            let result = &self.pending[index];
            index += 1;
            let (volume_seq, acquired_at, produced_at) = (result.volume_seq, result.acquired_at, result.produced_at);
            let usable = result.rejected.is_none();
            let timing = self.timing.on_perception(acquired_at, produced_at, time, usable);
            let tip = result.tip.filter(|_| usable);
            let depth = result.depth.filter(|_| usable);
            let (rpe_margin, ilm_z_at_tip) = (result.rpe_margin, result.ilm_z_at_tip);
            let retina_motion = result.retina_motion;
            let model = self.consist.check_model(result.rejected.as_ref());
            self.apply(RequirementId::Timing, timing, status);
            self.apply(RequirementId::Consist, model, status);
            if let Some(motion) = retina_motion {
                let (displacement, verdict) = self.consist.check_eye_rotation(&motion, context);
                if displacement.is_some() {
                    self.trocar_displacement = displacement;
                }
                self.apply(RequirementId::Consist, verdict, status);
            }

            if let Some(tip) = tip {
                let (error, verdict) = self.consist.check(&tip, acquired_at, context.hand_eye.as_ref(), &self.history);
                if error.is_some() {
                    self.consistency_error = error;
                }
                self.apply(RequirementId::Consist, verdict, status);
            }
            if let (Some(ilm_z), Some(tip), Some(depth)) = (ilm_z_at_tip.filter(|_| usable), tip, depth) {
                let verdict = self.consist.check_depth_agreement(depth, &tip, ilm_z, self.limits.safety.depth_agreement_tolerance);
                self.apply(RequirementId::Consist, verdict, status);
            }
            if let (Some(ilm_z), Some(tip)) = (ilm_z_at_tip.filter(|_| usable), tip) {
                let (_, verdict) = self.consist.check_retina(ilm_z, &tip, context.hand_eye.as_ref(), context.retina_normal.as_ref());
                self.apply(RequirementId::Consist, verdict, status);
            }
            if let Some(depth) = depth.filter(|d| d.is_finite()) {
                let newer = self.depth_estimate.map(|e| acquired_at >= e.acquired_at).unwrap_or(true);
                if newer {
                    if let Some(point) = self.history.at(acquired_at, self.limits.safety.state_deadline) {
                        self.depth_estimate = Some(DepthEstimateRecord {
                            volume_seq,
                            acquired_at,
                            produced_at,
                            depth,
                            rpe_margin: rpe_margin.filter(|m| m.is_finite()),
                            ilm_z_at_tip: ilm_z_at_tip.filter(|z| z.is_finite()),
                            slider_at_acquisition: point.slider,
                            tip_at_acquisition: point.tip,
                        });
                    }
                }
            }
        }
        self.pending.clear();
    }

    fn apply(&mut self, requirement: RequirementId, verdict: Verdict, status: &mut WatchdogStatus) {
        match verdict {
            Verdict::Nominal => {}
            Verdict::Warning => status.warnings.insert(requirement),
            Verdict::Violation(_) => {
                status.warnings.insert(requirement);
                if self.tripped_since_ack.contains(requirement) {
                    return;
                }
                if let Some(trip) = verdict.into_trip(requirement, status.cycle, status.time) {
                    self.record_trip(trip, status);
                }
            }
        }
    }

    fn record_trip(&mut self, trip: Trip, status: &mut WatchdogStatus) {
        let requirement = trip.requirement;
        if self.tripped_since_ack.contains(requirement) {
            return;
        }
        self.tripped_since_ack.insert(requirement);
        status.new_trips.insert(requirement);
        // Trip the gate at once, so the command of this very cycle is held.
        if let Some(gate) = &self.gate {
            gate.trip(requirement);
        }
        if self.latched.is_none() {
            self.latched = Some(trip);
        }
        self.trips.push(trip);
        status.tripped = true;
        status.latched = self.latched.as_ref().map(Trip::summary);
    }
}
