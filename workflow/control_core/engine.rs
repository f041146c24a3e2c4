//! The lockstep engine: one deterministic simulated clock driving the simulated devices, the
//! watchdog, the safety gate, the controller and the perception schedule, cycle by cycle.
//!
//! One cycle (SPEC §0 data flow): the robot reports its encoders → the watchdog ticks on them
//! (a trip holds the gate at once) → due perception results reach the watchdog and the
//! supervisor → the controller computes a command from the planner's input → the gate passes or
//! holds it → the robot receives what the gate returns → the recorder gets the cycle's values.
//! Nothing flows from the controller into the watchdog.

use crate::campaign::faults::{ActiveFaults, FaultTimeline};
use crate::control_core::control::{ControlInput, ControlTelemetry, Controller, ControllerConfig};
use crate::control_core::orchestra::{ControlClock, LogEvent, LogPort, OperatorCommand, PerceptionLink, RobotLink, SafetyLink, SimulatedClock, Timing};
use crate::control_core::supervisor::{Event, State, Supervisor};
use crate::control_core::tuning::WorkflowTuning;
use crate::estimator::{EncoderTrack, PictureRequest};
use crate::recording::events::{CycleRecord, RecordEvent, TransitionRecord, TripRecord};
use crate::scenario::Scenario;
use devices::{EyeModel, MotionMode, MotorCommand, MotorVector, NeedlePose, RobotGeometry, RobotParams, RobotState};
use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use perception::PerceptionResult;
use safety::{GateHandle, InlineText, Limits, RequirementId, SafetyContext, SafetyGate, Watchdog, WatchdogStatus};
use sha2::{Digest, Sha256};
use statig::blocking::{IntoStateMachineExt, StateMachine};
use std::collections::VecDeque;

mod operator_io;
pub use operator_io::OperatorConsole;
mod perception_schedule;
pub use perception_schedule::PerceptionSchedule;
mod phase_context;
mod transition_records;
mod trips;
mod world;
pub use world::SimulatedTruth;

/// Where recorded values go. The control loop calls it every cycle: implementations must not
/// block (the MCAP recorder's handle uses a bounded queue and counts drops).
pub trait RecordSink {
    fn record(&self, event: RecordEvent);
    /// What of each acquisition to record beside its estimate (the target depth is the
    /// engine's to fill in): nothing by default.
    fn pictures(&self) -> PictureRequest {
        PictureRequest::default()
    }
}

/// Discards everything (campaign runs that need no file).
pub struct NullSink;

impl RecordSink for NullSink {
    fn record(&self, _event: RecordEvent) {}
}

/// Capacity of the queue of outstanding acquisitions, made with the engine so that queueing one
/// does not allocate in the cycle (a phase has at most a few outstanding).
const PENDING_ACQUISITIONS: usize = 32;

/// Trips a run keeps room for (each requirement trips at most once per acknowledgement).
const TRIPS: usize = 64;

/// A perception job: acquiring until `acquired_at`, then with the perception worker until `due`.
/// `outliers_armed`: the calibration-outlier fault was in force when the acquisition ended.
#[derive(Debug, Clone, Copy)]
enum PendingResult {
    Acquiring { volume_seq: u64, started_at: f64, acquired_at: f64, latency: f64 },
    InFlight { volume_seq: u64, due: f64, outliers_armed: bool },
}

/// Peak values over the run, read from the simulator's ground truth and the encoders (never
/// from the watchdog's own flags), for summaries and fault-injection verdicts.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Peaks {
    pub d_rcm: f64,
    pub tip_speed: f64,
    pub depth: f64,
    pub min_rpe_margin: f64,
    pub slider_speed: f64,
    pub angular_speed: f64,
}

/// How the hand-eye calibration phase ran.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CalibrationRecord {
    pub method: perception::handeye::Method,
    pub trajectory: u8,
    /// Captures made: one per trajectory point and one back at the start.
    pub captures: usize,
    /// Volumes requested for them: one per capture, more where perception refused a volume
    /// and the capture took another (`[calibration] capture_attempts`).
    pub volumes: usize,
    /// Captures that got a tip localized (not rejected).
    pub localized: usize,
    pub simulated_s: f64,
    pub wall_s: f64,
    /// Largest change of the ILM height under the tip over the captures (µm): eye motion.
    pub retina_drift_um: f64,
}

/// A trip as the engine saw it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TripEntry {
    pub requirement: RequirementId,
    pub cycle: u64,
    pub t: f64,
    pub measured: f64,
    pub limit: f64,
    pub message: InlineText,
}

/// A motion mode the supervisor's state does not permit (the robot is held instead).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("motion mode {mode:?} refused: the supervisor's state {state} does not permit it")]
pub struct ModeRefused {
    pub mode: MotionMode,
    pub state: &'static str,
}

/// The engine. Its fields are the world (simulator), the control side and the safety side.
pub struct Engine<'s> {
    pub scenario: Scenario,
    pub limits: Limits,
    /// The phases' tuning (`specs/workflow.toml`), read once.
    tuning: WorkflowTuning,
    pub robot_params: RobotParams,
    pub geometry: RobotGeometry,
    // — the simulated world —
    /// The robot: the simulator in-line, or the robot adapter task behind channels.
    pub robot: RobotLink,
    pub eye: EyeModel,
    /// The OCT volume frame in W: where the workflow placed the scan.
    pub t_wo: Isometry3<f64>,
    // — the control side —
    pub controller: Controller,
    pub nominal_mount: Isometry3<f64>,
    // — the safety side —
    /// The watchdog: in-line, or on its own thread (`--realtime`).
    pub watchdog: SafetyLink,
    gate: SafetyGate,
    pub gate_handle: GateHandle,
    /// Set from the phases' proofs only (`phase_context`); read through [`Engine::safety_context`].
    context: SafetyContext,
    last_sent: Option<MotorCommand>,
    pub watchdog_alive: bool,
    // — supervision —
    supervisor: StateMachine<Supervisor>,
    last_state: State,
    // — perception —
    /// The perception schedule: the worker's link, the acquisitions in flight and the estimates
    /// released (`perception_schedule`).
    pub perception: PerceptionSchedule<'s>,
    // — clock and bookkeeping —
    pub time: f64,
    pub cycle: u64,
    pub period: f64,
    sink: &'s dyn RecordSink,
    digest: Sha256,
    pub trips: Vec<TripEntry>,
    pub transitions: Vec<TransitionRecord>,
    transition_records: transition_records::TransitionRecords,
    pub faults: FaultTimeline,
    pub active_faults: ActiveFaults,
    pub last_status: Option<WatchdogStatus>,
    pub gate_holds: u64,
    /// Cycles skipped by an injected control-loop stall.
    stall_until: f64,
    /// How the calibration phase ran (method, trajectory, volumes, times).
    pub calibration_record: Option<CalibrationRecord>,
    /// Hand-eye residual (mean, max, accepted) of the calibration phase.
    pub calibration_report: Option<(f64, f64, bool)>,
    /// The depth estimate the insertion ended on (m).
    pub final_estimated_depth: Option<f64>,
    pub estopped: bool,
    /// Simulated lockstep time, or the wall clock of `run --realtime`.
    pub clock: Box<dyn ControlClock + 's>,
    /// Heartbeat and state ages per cycle of a real-time run (`None` in lockstep).
    pub meter: Option<Box<crate::control_core::realtime::RunMeter>>,
    /// Where transitions, trips and faults are logged (queued off the control thread when the
    /// orchestra runs).
    pub log: LogPort,
    /// The operator's side: the console, its answers and aborts (`operator_io`).
    pub operator: OperatorConsole,
    /// The simulated world's truth beside the cycle (`world`): never read by the controller, the
    /// watchdog or perception.
    pub world: SimulatedTruth,
    /// Heap allocations the control thread made inside [`Engine::step`] so far. Counted only
    /// where [`crate::alloc_count::CountingAllocator`] is the global allocator (the binary, the
    /// allocation test); 0 elsewhere.
    pub cycle_allocations: u64,
    /// The first cycle that allocated, and the supervisor's state then.
    pub first_allocating_cycle: Option<(u64, &'static str)>,
}

/// The robot's mount in the room as the controller believes it (the robot file's) and as it is
/// (off by the scenario's `mount_error_m`).
fn mounts(scenario: &Scenario, robot_params: &RobotParams) -> (Isometry3<f64>, Isometry3<f64>) {
    let nominal = robot_params.mount_pose();
    let error = scenario.mount_error_m.unwrap_or([0.0; 3]);
    (nominal, Isometry3::from_parts(Translation3::from(Vector3::from(error)), UnitQuaternion::identity()) * nominal)
}

/// The OCT frame (SPEC §1), set up as the thesis sets the scanner (§3.3.1, §4.3.2: the B-scan
/// direction matched to the insertion direction): +z along depth (away from the microscope,
/// −W.z); +y the horizontal direction from the target toward the trocar, so that the needle
/// (base → tip) runs toward −O.y, each B-scan (a plane y = const) cuts its cross-section and the
/// visual tip is the needle's first B-scan at the low-y end; +x = y × z. The origin puts the
/// target at the centre of the field, the ILM there at `[scan] ilm_depth_fraction` of the depth
/// range (specs/workflow.toml, 0.6):
/// deep enough that the steep needle (≈ 62° below horizontal from the trocar to the posterior
/// pole) shows over about 1 mm of depth above the ILM, so that several B-scans cut it, shallow
/// enough that the RPE (≈ 250–400 µm under the ILM) and the insertion target stay in the range.
/// Falls back to +y = −W.y when the trocar is straight above the target.
pub fn oct_frame(eye: &EyeModel, scan_range: [f64; 3]) -> Isometry3<f64> {
    let ilm_depth_fraction = crate::control_core::tuning::WorkflowTuning::builtin().scan.ilm_depth_fraction;
    let target = eye.target_on_ilm();
    let z = -Vector3::z();
    let toward_trocar = eye.trocar() - target;
    let y = (toward_trocar - z * z.dot(&toward_trocar)).try_normalize(1e-9).unwrap_or(-Vector3::y());
    let x = y.cross(&z);
    let rotation = Rotation3::from_basis_unchecked(&[x, y, z]);
    let origin = target - x * (scan_range[0] / 2.0) - y * (scan_range[1] / 2.0) - z * (scan_range[2] * ilm_depth_fraction);
    Isometry3::from_parts(Translation3::from(origin), UnitQuaternion::from_rotation_matrix(&rotation))
}

impl<'s> Engine<'s> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        scenario: Scenario,
        limits: Limits,
        robot_params: RobotParams,
        eye: EyeModel,
        robot: RobotLink,
        perception: PerceptionLink<'s>,
        faults: FaultTimeline,
        sink: &'s dyn RecordSink,
    ) -> Result<Self, safety::WatchdogError> {
        let limits = scenario.limits_for(limits, &robot_params)?;
        let geometry = RobotGeometry::from_params(&robot_params);
        let (nominal_mount, true_mount) = mounts(&scenario, &robot_params);
        let config = ControllerConfig::from_limits(&limits);
        let home = robot_params.home_motors();
        let mut watchdog = Watchdog::new(limits.clone(), &robot_params)?;
        let (gate, gate_handle) = safety::safety_gate(&limits, &robot_params);
        watchdog.attach_gate(gate_handle.clone());
        gate_handle.grant(MotionMode::Hold, false);
        let supervisor = Supervisor::default().state_machine();
        let last_state = *supervisor.state();
        let t_wo = oct_frame(&eye, devices::oct::SCAN_RANGE_3MM);
        let o = &scenario.oct;
        let scan_pattern = crate::control_core::scan_plan::planned_scan(&eye, &t_wo, [o.a_scans, o.b_scans, o.depth_px]);
        let world = SimulatedTruth::new(true_mount, &scenario.needle, &eye);
        Ok(Self {
            period: config.period,
            robot,
            controller: Controller::new(geometry, config, home),
            scenario,
            limits,
            tuning: *WorkflowTuning::builtin(),
            geometry,
            eye,
            t_wo,
            nominal_mount,
            watchdog: SafetyLink::Inline(Box::new(watchdog)),
            gate,
            gate_handle,
            context: SafetyContext::new(MotionMode::Hold, "approach"),
            last_sent: None,
            watchdog_alive: true,
            supervisor,
            last_state,
            time: 0.0,
            cycle: 0,
            sink,
            digest: Sha256::new(),
            trips: Vec::with_capacity(TRIPS),
            transitions: Vec::with_capacity(transition_records::TRANSITIONS),
            transition_records: transition_records::TransitionRecords::new(),
            faults,
            active_faults: ActiveFaults::default(),
            last_status: None,
            gate_holds: 0,
            stall_until: f64::NEG_INFINITY,
            calibration_report: None,
            calibration_record: None,
            final_estimated_depth: None,
            estopped: false,
            clock: Box::new(SimulatedClock),
            meter: None,
            log: LogPort::Inline,
            perception: PerceptionSchedule::new(perception, scan_pattern, home[devices::kinematics::SLIDER]),
            operator: OperatorConsole::default(),
            world,
            cycle_allocations: 0,
            first_allocating_cycle: None,
            robot_params,
        })
    }

    /// Start the procedure: the supervisor leaves idle for the approach.
    pub fn start(&mut self) {
        self.dispatch(Event::Start, "procedure started");
    }

    pub fn state(&self) -> State {
        *self.supervisor.state()
    }

    /// Dispatch an event to the supervisor and record any transition it causes.
    pub fn dispatch(&mut self, event: Event, reason: &str) {
        self.supervisor.handle(&event);
        let state = *self.supervisor.state();
        if state != self.last_state {
            self.context.phase = state.name();
            let (from, to) = (self.last_state.name(), state.name());
            self.log.log(LogEvent::Transition { t: self.time, from, to, reason: reason.into() });
            self.sink.record(RecordEvent::Transition(self.transition_records.record(self.time, from, to, reason)));
            let record = self.transition_records.record(self.time, from, to, reason);
            self.transitions.push(record);
            self.last_state = state;
        }
    }

    /// Hold the robot: the one mode every supervisor state permits.
    pub fn hold(&mut self) {
        self.grant_unchecked(MotionMode::Hold);
    }

    /// The controller and the gate both take `mode` (SR-MODE); callers check it first.
    fn grant_unchecked(&mut self, mode: MotionMode) {
        self.controller.set_mode(mode);
        self.context.granted_mode = mode;
        self.gate_handle.grant(mode, self.context.in_eye);
    }

    /// Grant `mode` to the controller and the gate together (SR-MODE), if the supervisor's state
    /// permits it. A mode it does not permit is refused in every build: the robot is held
    /// instead, SR-MODE trips, and the refusal is returned.
    pub fn set_mode(&mut self, mode: MotionMode) -> Result<(), ModeRefused> {
        let state = self.state();
        let granted = if state.permitted_modes().contains(&mode) { mode } else { MotionMode::Hold };
        self.grant_unchecked(granted);
        if granted == mode {
            return Ok(());
        }
        let refused = ModeRefused { mode, state: state.name() };
        self.raise_trip(RequirementId::Mode, 1.0, 0.0, &safety::inline_text!("{refused}"));
        Err(refused)
    }

    /// The controller's belief of the needle pose (frame R) from its reference.
    pub fn reference_pose(&self) -> NeedlePose {
        self.geometry.forward(&self.controller.reference())
    }

    /// The needle pose (frame R) of the setpoint last sent through the gate.
    pub fn commanded_pose(&self) -> NeedlePose {
        self.geometry.forward(&self.last_sent.map(|c| c.setpoint).unwrap_or_else(|| self.controller.reference()))
    }

    /// Nominal (belief) transform of a W point into R.
    pub fn world_to_robot(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.nominal_mount.inverse_transform_point(&Point3::from(*p)).coords
    }

    pub fn world_vector_to_robot(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.nominal_mount.inverse_transform_vector(v)
    }

    /// The true needle pose in the (possibly moved) eye's frame, from the true motor positions.
    pub fn true_pose_in_eye(&self) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let pose = self.geometry.forward(&self.robot.true_positions());
        let to_eye = self.world.eye_motion.inverse() * self.world.true_mount;
        let tip = to_eye.transform_point(&Point3::from(pose.tip)).coords;
        let base = to_eye.transform_point(&Point3::from(pose.base)).coords;
        (tip, base, to_eye.transform_vector(&pose.axis))
    }

    /// The slider setpoint last sent through the gate.
    fn commanded_slider(&self) -> f64 {
        self.last_sent.map(|c| c.setpoint[devices::kinematics::SLIDER]).unwrap_or(self.controller.reference()[devices::kinematics::SLIDER])
    }

    /// One control cycle with the planner's `input`.
    pub fn step(&mut self, input: &ControlInput) -> ControlTelemetry {
        let allocations_before = crate::alloc_count::thread_allocations();
        let (cycle, state_before) = (self.cycle, self.state().name());
        let periods = self.clock.wait_for_cycle();
        if periods > 1 {
            // The wall clock ran on through lost cycles (this thread stalled): the robot and the
            // eye moved on meanwhile, and the watchdog must see the gap (SR-TIMING).
            let lost = (periods - 1) as f64 * self.period;
            self.robot.advance(lost);
            self.time += lost;
            if let Some(meter) = self.meter.as_mut() {
                meter.lost(periods - 1);
            }
        }
        self.poll_operator();
        self.apply_faults();
        let state = self.robot.sample_state();
        let state = self.active_faults.corrupt_state(state);
        if self.watchdog_alive {
            if let Some((status, tripped)) = self.watchdog.tick(self.cycle, self.time, &state, self.last_sent.as_ref(), &self.context) {
                if tripped {
                    self.on_new_trips();
                }
                self.last_status = Some(status);
            }
        }
        self.progress_perception();
        if let Some(meter) = self.meter.as_mut() {
            let heartbeat_age = self.gate_handle.heartbeat_time().map_or(f64::NAN, |beat| self.time - beat);
            meter.record(heartbeat_age, self.time - state.time);
        }

        // An injected control-loop stall: the controller does not run, the last command stays.
        let stalled = self.time < self.stall_until;
        let mut telemetry = ControlTelemetry::default();
        if !stalled {
            let mut shaped = *input;
            if self.time < self.world.master_spike_until {
                shaped.m[0] += self.active_faults.master_spike;
            }
            let (mut command, t) = self.controller.cycle_after(self.time, periods, &state, &shaped);
            telemetry = t;
            self.active_faults.corrupt_command(&mut command);
            let decision = self.gate.filter(command, self.time, &state.encoders);
            if let Some(safety::HoldReason::HeartbeatStale { age, timeout }) = decision.hold_reason() {
                if !self.trips.iter().any(|t| t.requirement == RequirementId::Timing && t.message.contains("heartbeat")) {
                    let message =
                        safety::inline_text!("watchdog heartbeat {:.1} ms old (timeout {:.1} ms): the gate holds (fail-safe)", age * 1e3, timeout * 1e3);
                    self.log_trip(TripEntry { requirement: RequirementId::Timing, cycle: self.cycle, t: self.time, measured: age, limit: timeout, message });
                    self.emergency_stop();
                    self.dispatch(Event::SafetyTrip { motion_allowed: false }, "watchdog heartbeat stale");
                }
            }
            if !decision.passed() {
                self.gate_holds += 1;
                // The controller's reference follows what the robot was actually told.
                self.controller.resync(&decision.command().setpoint);
            }
            let sent = *decision.command();
            self.robot.apply_command(&sent);
            for v in sent.setpoint.iter() {
                self.digest.update(v.to_le_bytes());
            }
            self.last_sent = Some(sent);
        }
        self.record_cycle(&state, &telemetry);
        self.robot.advance(self.period);
        self.time += self.period;
        self.cycle += 1;
        let allocated = crate::alloc_count::thread_allocations() - allocations_before;
        if allocated > 0 {
            self.cycle_allocations += allocated;
            self.first_allocating_cycle.get_or_insert((cycle, state_before));
        }
        telemetry
    }

    /// Enter a phase: a tracing span when the engine logs in-line; a queued log event (no span
    /// on the control thread) when a logger thread or task emits its events.
    pub fn enter_phase(&self, name: &'static str) -> Option<tracing::span::EnteredSpan> {
        if self.log.is_inline() {
            Some(tracing::info_span!("phase", name).entered())
        } else {
            self.log.log(LogEvent::PhaseEntered { t: self.time, name });
            None
        }
    }

    /// Log that the insertion was approved.
    pub fn log_approval(&self) {
        self.log.log(LogEvent::InsertionApproved { t: self.time });
    }

    /// Hex SHA-256 of every setpoint sent to the robot so far.
    pub fn digest(&self) -> String {
        format!("{:x}", self.digest.clone().finalize())
    }

    /// Ground-truth tip depth below the ILM now (m).
    pub fn true_depth(&self) -> f64 {
        self.eye.depth_below_ilm(&self.true_needle().tip)
    }

    /// Operator acknowledgement of a latched trip.
    pub fn acknowledge(&mut self, operator: &str) -> bool {
        let ok = self.watchdog.acknowledge(operator);
        if ok {
            self.dispatch(Event::OperatorAcknowledge, "operator acknowledged");
        }
        ok
    }
}
