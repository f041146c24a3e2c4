//! The phases of SPEC §7 as typestate. Each phase returns a proof value that only it can
//! construct (private fields, no `Clone`), and the next phase consumes that proof by value, so an
//! out-of-order or repeated procedure does not compile. The proofs carry what later phases need
//! (the registration travels from the trocar to the retraction), and what they prove reaches
//! the watchdog's context only through the engine methods that take them
//! ([`Engine::enter_eye`], [`Engine::adopt_hand_eye`], [`Engine::arm_insertion`]):
//!
//! ```no_run
//! use subretinal::control_core::engine::Engine;
//! use subretinal::control_core::phases::{self, PhaseResult, Retracted};
//!
//! fn procedure(engine: &mut Engine) -> PhaseResult<Retracted> {
//!     let alignment = phases::approach(engine)?;
//!     let registration = phases::register_trocar(engine, alignment)?;
//!     let above = phases::rcm_to_target(engine, registration)?;
//!     let calibration = phases::calibrate(engine, above)?;
//!     let approval = phases::approve_insertion(engine, calibration, &mut |_: &Engine| true)?;
//!     let reached = phases::insert(engine, approval)?;
//!     let complete = phases::hold(engine, reached)?;
//!     phases::retract(engine, complete)
//! }
//! ```
//!
//! There is no way to make a calibration proof without running the calibration phase:
//!
//! ```compile_fail
//! let calibration = subretinal::control_core::phases::HandEyeCalibration { residual_mean: 0.0, residual_max: 0.0, t_ro: Default::default() };
//! ```
//!
//! A proof is spent by the phase that takes it: the same stand-off cannot be calibrated twice.
//!
//! ```compile_fail,E0382
//! fn twice(engine: &mut subretinal::control_core::engine::Engine, above: subretinal::control_core::phases::AboveTarget) {
//!     let first = subretinal::control_core::phases::calibrate(engine, above);
//!     let second = subretinal::control_core::phases::calibrate(engine, above);
//! }
//! ```
//!
//! The retraction takes the completed injection, not an earlier proof:
//!
//! ```compile_fail,E0308
//! fn retract_early(engine: &mut subretinal::control_core::engine::Engine, above: subretinal::control_core::phases::AboveTarget) {
//!     let retracted = subretinal::control_core::phases::retract(engine, above);
//! }
//! ```
//!
//! At run time the statig supervisor owns the transitions: every phase reports to it and stops as
//! soon as the supervisor leaves the phase (safety trip, timeout, operator abort).

use crate::control_core::control::ControlInput;
use crate::control_core::engine::CalibrationRecord;
use crate::control_core::engine::Engine;
use crate::control_core::orchestra::OperatorCommand;
use crate::control_core::planner::{plan_advance, plan_pivot_towards, plan_pose, Arrival, PlannerLimits, PoseGoal};
use crate::control_core::supervisor::{Event, Phase, State};
use devices::kinematics::SLIDER;
use devices::MotionMode;
use nalgebra::Vector3;
use perception::micro_trajectory::micro_trajectory;

mod abort;
mod calibration;
mod proofs;

pub use abort::{acknowledge_question, handle_abort};
pub use calibration::calibrate;
pub use proofs::{AboveTarget, HandEyeCalibration, InjectionComplete, InsertionApproval, RcmRegistration, Retracted, TargetReached, TrocarAlignment};

/// Why a phase stopped early.
#[derive(Debug, Clone, PartialEq)]
pub struct Interrupted {
    /// The supervisor state that took over.
    pub state: &'static str,
    pub reason: String,
}

pub type PhaseResult<T> = Result<T, Interrupted>;

/// Grant `mode` for a phase; a mode the supervisor's state does not permit interrupts it (the
/// engine holds the robot and trips SR-MODE).
fn grant(engine: &mut Engine, mode: MotionMode) -> PhaseResult<()> {
    engine.set_mode(mode).map_err(|refused| Interrupted { state: engine.state().name(), reason: refused.to_string() })
}

/// What a planner returns each cycle.
pub enum Plan {
    Input(ControlInput),
    Done,
}

fn input(m: [f64; 5]) -> Plan {
    Plan::Input(ControlInput { m, slider_speed: 0.0 })
}

fn interrupted(engine: &Engine, reason: &str) -> Interrupted {
    Interrupted { state: engine.state().name(), reason: reason.into() }
}

impl Engine<'_> {
    /// Run `plan` cycle by cycle while the supervisor stays in `expect`; a phase over `timeout`
    /// seconds reports a timeout.
    pub fn drive(&mut self, expect: State, start: f64, timeout: f64, mut plan: impl FnMut(&mut Engine) -> Plan) -> PhaseResult<()> {
        loop {
            if self.state() != expect {
                return Err(interrupted(self, "the supervisor left the phase"));
            }
            if self.time - start > timeout {
                self.dispatch(Event::Timeout, "phase timeout");
                return Err(interrupted(self, "phase timeout"));
            }
            match plan(self) {
                Plan::Done => return Ok(()),
                Plan::Input(i) => {
                    self.step(&i);
                }
            }
        }
    }

    /// Move the tip by `distance` (signed, m) along axis `component` of the needle frame at the
    /// start of the move (0: X, 1: Y, 2: Z along the needle), under the current mode.
    fn step_tip_along(&mut self, expect: State, start: f64, timeout: f64, component: usize, distance: f64, limits: &PlannerLimits) -> PhaseResult<()> {
        let (sign, length) = (distance.signum(), distance.abs());
        let origin = self.reference_pose();
        let direction = crate::control_core::control::needle_frame(&origin.axis)[component] * sign;
        let arrival = self.tuning().planner.tip_step_arrival;
        self.drive(expect, start, timeout, |e| {
            let remaining = length - (e.reference_pose().tip - origin.tip).dot(&direction);
            if remaining.abs() < arrival {
                Plan::Done
            } else {
                let mut m = [0.0; 5];
                m[component] = sign * limits.translation_speed_towards(remaining);
                input(m)
            }
        })
    }

    /// Hold still for `seconds`.
    pub fn settle(&mut self, expect: State, seconds: f64) -> PhaseResult<()> {
        let end = self.time + seconds;
        let start = self.time;
        let timeout = seconds + self.tuning().drive.settle_timeout_margin;
        self.drive(expect, start, timeout, |e| if e.time >= end { Plan::Done } else { input([0.0; 5]) })
    }

    /// Wait (holding still) for the outstanding volume's estimate.
    fn wait_for_estimate(&mut self, expect: State, start: f64, timeout: f64) -> PhaseResult<Option<perception::PerceptionResult>> {
        let before = self.perception.estimates_released;
        self.capture_next_estimate();
        let waited =
            self.drive(
                expect,
                start,
                timeout,
                |e| if e.perception.estimates_released > before || !e.perception_pending() { Plan::Done } else { input([0.0; 5]) },
            );
        let estimate = self.take_captured_estimate();
        waited.map(|()| estimate)
    }

    /// The planner's bounds outside the eye (specs/limits.toml) and its gains.
    fn free_limits(&self) -> PlannerLimits {
        let tuning = &self.tuning().planner;
        PlannerLimits {
            translation_speed: self.limits.speed.tip_outside,
            translation_accel: self.limits.accel.translation,
            rotation_speed: self.limits.rotation_speed(),
            rotation_accel: self.limits.rotation_accel(),
            position_gain: tuning.position_gain,
            angle_gain: tuning.angle_gain,
            brake_margin: tuning.brake_margin,
        }
    }

    /// The planner's bounds inside the eye.
    fn inside_limits(&self) -> PlannerLimits {
        PlannerLimits { translation_speed: self.limits.speed.tip_inside, ..self.free_limits() }
    }

    /// The planner's bounds for a slider move at `speed` (m/s).
    fn slider_limits(&self, speed: f64) -> PlannerLimits {
        PlannerLimits { translation_speed: speed, ..self.free_limits() }
    }

    /// Move along the needle by `distance` (RCM or free mode, whichever is granted).
    fn advance_along_needle(&mut self, expect: State, start: f64, timeout: f64, distance: f64, limits: PlannerLimits) -> PhaseResult<()> {
        let origin = self.reference_pose().tip;
        let arrival = self.tuning().planner.needle_advance_arrival;
        self.drive(expect, start, timeout, move |e| {
            let pose = e.reference_pose();
            let remaining = distance - (pose.tip - origin).dot(&pose.axis);
            if remaining.abs() < arrival {
                Plan::Done
            } else {
                input(plan_advance(remaining, &limits))
            }
        })
    }

    fn cos_incidence(&self) -> f64 {
        self.reference_pose().axis.dot(&self.retina_normal_r()).abs().max(self.tuning().planner.min_cos_incidence)
    }
}

/// Approach: free motion from home to the trocar entrance, the needle along the trocar axis.
pub fn approach(engine: &mut Engine) -> PhaseResult<TrocarAlignment> {
    let _phase = engine.enter_phase("approach");
    let start = engine.time;
    let timeout = engine.scenario.timeouts.approach_s;
    grant(engine, MotionMode::Free)?;
    let tuning = engine.tuning().approach;
    let goal = PoseGoal { tip: engine.world_to_robot(&engine.eye.trocar()), axis: engine.world_vector_to_robot(&engine.eye.trocar_axis()) };
    let pre_entry = PoseGoal { tip: goal.tip - goal.axis * tuning.pre_entry_distance, axis: goal.axis };
    let limits = engine.free_limits();
    let arrival = Arrival { position: tuning.arrival_position, angle: tuning.arrival_angle };
    for g in [pre_entry, goal] {
        engine.drive(State::Approach {}, start, timeout, |e| {
            let (m, done) = plan_pose(&e.reference_pose(), &g, &limits, &arrival);
            if done {
                Plan::Done
            } else {
                input(m)
            }
        })?;
    }
    engine.settle(State::Approach {}, tuning.settle)?;
    let tip_r = engine.reference_pose().tip;
    engine.dispatch(Event::PhaseDone(Phase::Approach), "at the trocar entrance");
    Ok(TrocarAlignment { tip_r })
}

/// Trocar registration: x_rcm := the tip at the entrance (λ = 1).
pub fn register_trocar(engine: &mut Engine, alignment: TrocarAlignment) -> PhaseResult<RcmRegistration> {
    let _phase = engine.enter_phase("trocar_registration");
    engine.hold();
    let start = engine.time;
    let end = start + engine.tuning().trocar_registration.hold;
    engine.drive(State::TrocarRegistration {}, start, engine.scenario.timeouts.trocar_registration_s, |e| {
        if e.time >= end {
            Plan::Done
        } else {
            input([0.0; 5])
        }
    })?;
    let point_r = engine.controller.register_rcm_at_tip();
    debug_assert!((point_r - alignment.tip_r).norm() < 1e-9);
    let registration = RcmRegistration { point_r };
    engine.enter_eye(&registration);
    engine.dispatch(Event::RcmRegistered, "RCM registered");
    engine.dispatch(Event::PhaseDone(Phase::TrocarRegistration), "registered");
    Ok(registration)
}

/// RCM: advance through the trocar, pivot to aim at the target, advance to the stand-off above
/// the ILM, confirmed by an OCT estimate.
pub fn rcm_to_target(engine: &mut Engine, registration: RcmRegistration) -> PhaseResult<AboveTarget> {
    let _phase = engine.enter_phase("rcm");
    let start = engine.time;
    let timeout = engine.scenario.timeouts.rcm_s;
    let state = State::Rcm {};
    grant(engine, MotionMode::Rcm)?;
    let tuning = engine.tuning().rcm;
    let limits = engine.inside_limits();
    engine.advance_along_needle(state, start, timeout, tuning.trocar_passage, limits)?;
    let aim = engine.world_to_robot(&engine.eye.target_on_ilm());
    let rcm = registration.point_r;
    engine.drive(state, start, timeout, |e| {
        let (m, remaining) = plan_pivot_towards(&e.reference_pose(), &rcm, &aim, &limits);
        if remaining < tuning.pivot_arrival_angle {
            Plan::Done
        } else {
            input(m)
        }
    })?;
    engine.settle(state, tuning.pivot_settle)?;
    let standoff = engine.scenario.insertion.standoff_um * 1e-6;
    let pose = engine.reference_pose();
    let nominal_remaining = (aim - pose.tip).dot(&pose.axis) - standoff / engine.cos_incidence() - tuning.short_of_standoff;
    engine.advance_along_needle(state, start, timeout, nominal_remaining, limits)?;
    // The tip is in the OCT field now: perception is required from here on (SR-TIMING,
    // SR-CONSIST), and its estimates confirm the height above the ILM.
    engine.require_perception(true);
    // Close in on the stand-off with estimates: never closer than the stand-off by the estimate.
    let mut height = f64::NAN;
    // Moving along the needle only: the estimates average along the track (SPEC §5.6).
    engine.perception.axial_track = true;
    for _ in 0..tuning.close_in_attempts {
        engine.settle(state, tuning.close_in_settle)?;
        engine.request_volume();
        let Some(estimate) = engine.wait_for_estimate(state, start, timeout)? else { continue };
        let Some(depth) = estimate.depth.filter(|_| estimate.rejected.is_none()) else { continue };
        height = -depth;
        let error = height - standoff;
        if error.abs() < tuning.standoff_tolerance {
            break;
        }
        let along = (error / engine.cos_incidence()).clamp(-tuning.close_in_step_max, tuning.close_in_step_max);
        engine.advance_along_needle(state, start, timeout, along, limits)?;
    }
    engine.perception.axial_track = false;
    // No estimate leaves the height NaN: that is no confirmation either.
    if height.is_nan() || height < standoff - tuning.standoff_shortfall {
        engine.dispatch(Event::AbortRequested, "no confirmed stand-off above the ILM");
        return Err(interrupted(engine, "no confirmed stand-off above the ILM"));
    }
    engine.perception.stream_volumes_every = engine.tuning().monitoring.volume_period;
    engine.dispatch(Event::PhaseDone(Phase::Rcm), "above the target");
    Ok(AboveTarget { registration, height })
}

/// The question the operator answers before the insertion.
pub fn approval_question(engine: &Engine) -> String {
    format!(
        "t = {:.2} s: needle {:.0} um above the ILM, calibrated. Approve the insertion to {:.0} um?",
        engine.time,
        engine.perception.last_estimate.as_ref().and_then(|e| e.depth).map(|d| -d * 1e6).unwrap_or(f64::NAN),
        engine.scenario.target_depth_um
    )
}

/// The approval gate of conditional autonomy: auto-approve in simulation or ask `approver`.
pub fn approve_insertion(engine: &mut Engine, calibration: HandEyeCalibration, approver: &mut dyn FnMut(&Engine) -> bool) -> PhaseResult<InsertionApproval> {
    let _phase = engine.enter_phase("awaiting_approval");
    engine.hold();
    engine.settle(State::AwaitingApproval {}, engine.tuning().approval.settle)?;
    let heartbeat_fresh = engine.gate_handle.heartbeat_time().is_some_and(|t| engine.time - t <= engine.limits.safety.heartbeat_timeout + engine.period);
    if engine.watchdog_alive && heartbeat_fresh {
        engine.dispatch(Event::WatchdogArmed, "watchdog armed");
    }
    let approved = if engine.operator.answers {
        let timeout = engine.scenario.timeouts.approval_s;
        let question = format!("{} [y/n within {timeout:.0} s]", approval_question(engine));
        engine.wait_for_operator(&[OperatorCommand::Approve, OperatorCommand::Reject], timeout, question) == Some(OperatorCommand::Approve)
    } else {
        approver(engine)
    };
    if approved {
        engine.log_approval();
        engine.dispatch(Event::OperatorApprove, "insertion approved");
    } else {
        engine.dispatch(Event::OperatorReject, "insertion rejected by the operator");
        return Err(interrupted(engine, "insertion rejected by the operator"));
    }
    if engine.state() != (State::Insertion {}) {
        return Err(interrupted(engine, "insertion not permitted (registration, calibration or watchdog missing)"));
    }
    Ok(InsertionApproval { calibration, approved_at: engine.time })
}

/// Insertion: slider-only steps of at most `step_um`, an OCT depth estimate after each, until
/// the target depth ± tolerance.
pub fn insert(engine: &mut Engine, approval: InsertionApproval) -> PhaseResult<TargetReached> {
    let _phase = engine.enter_phase("insertion");
    let start = engine.time;
    let timeout = engine.scenario.timeouts.insertion_s;
    let state = State::Insertion {};
    let target = engine.scenario.target_depth_um * 1e-6;
    let step_max = engine.scenario.insertion.step_um * 1e-6;
    engine.arm_insertion(&approval, target);
    let registration = approval.calibration.registration;
    // Slider-only from here to the retraction: the estimates average and fuse along the track.
    engine.perception.axial_track = true;
    engine.perception.stream_volumes_every = 0.0;
    grant(engine, MotionMode::Insertion)?;
    let slider_at_entry = engine.controller.reference()[SLIDER];
    let cos = engine.cos_incidence();
    let slider = engine.slider_limits(engine.limits.speed.slider_insertion);
    let (tuning, arrival) = (engine.tuning().insertion, engine.tuning().planner.slider_arrival);
    let fine_tolerance = engine.scenario.depth_tolerance_um * 1e-6 * tuning.fine_tolerance_fraction;
    let mut in_tissue = false;
    loop {
        engine.request_volume();
        let estimate = engine.wait_for_estimate(state, start, timeout)?;
        let Some(depth) = estimate.as_ref().and_then(|e| e.depth.filter(|_| e.rejected.is_none())) else {
            // No usable estimate: never advance blind; hold and ask again (SR-BLIND, SR-TIMING).
            engine.settle(state, tuning.no_estimate_settle)?;
            continue;
        };
        if depth > 0.0 && !in_tissue {
            in_tissue = true;
            engine.dispatch(Event::NeedleInTissue(true), "tip below the ILM");
        }
        let error = target - depth;
        if error.abs() <= tuning.target_tolerance || (error.abs() <= fine_tolerance && error.abs() / cos < tuning.min_slider_step) {
            engine.dispatch(Event::PhaseDone(Phase::Insertion), "target depth reached");
            return Ok(TargetReached { registration, depth, slider_at_entry });
        }
        let advance = (error / cos).clamp(-step_max, step_max);
        let origin = engine.controller.reference()[SLIDER];
        engine.drive(state, start, timeout, move |e| {
            let remaining = advance - (e.controller.reference()[SLIDER] - origin);
            if remaining.abs() < arrival {
                Plan::Done
            } else {
                Plan::Input(ControlInput { m: [0.0; 5], slider_speed: slider.translation_speed_towards(remaining) })
            }
        })?;
        engine.settle(state, tuning.step_settle)?;
    }
}

/// Hold at the target for the injection dwell.
pub fn hold(engine: &mut Engine, reached: TargetReached) -> PhaseResult<InjectionComplete> {
    let _phase = engine.enter_phase("hold");
    engine.hold();
    // Keep watching the tip while it dwells (SR-CONSIST, SR-DEPTH, SR-TIMING).
    engine.perception.stream_volumes_every = engine.tuning().monitoring.volume_period;
    let start = engine.time;
    let end = start + engine.scenario.insertion.dwell_s;
    engine.drive(State::Hold {}, start, engine.scenario.timeouts.hold_s, |e| if e.time >= end { Plan::Done } else { input([0.0; 5]) })?;
    engine.dispatch(Event::PhaseDone(Phase::Hold), "injection dwell complete");
    Ok(InjectionComplete { registration: reached.registration, slider_at_entry: reached.slider_at_entry })
}

/// Retract: slider outward to where the insertion started, then out through the trocar under
/// RCM, then clear of the eye.
pub fn retract(engine: &mut Engine, complete: InjectionComplete) -> PhaseResult<Retracted> {
    let _phase = engine.enter_phase("retract");
    let start = engine.time;
    let timeout = engine.scenario.timeouts.retract_s;
    let state = State::Retract {};
    grant(engine, MotionMode::Retract)?;
    engine.disarm_insertion();
    engine.perception.axial_track = false;
    let tuning = engine.tuning().retract;
    let slider = engine.slider_limits(engine.limits.speed.retract);
    let arrival = engine.tuning().planner.slider_arrival;
    let InjectionComplete { registration, slider_at_entry: goal } = complete;
    engine.drive(state, start, timeout, move |e| {
        let remaining = goal - e.controller.reference()[SLIDER];
        if remaining > -arrival {
            Plan::Done
        } else {
            Plan::Input(ControlInput { m: [0.0; 5], slider_speed: slider.translation_speed_towards(remaining) })
        }
    })?;
    engine.dispatch(Event::NeedleInTissue(false), "tip above the ILM");
    engine.perception.stream_volumes_every = 0.0;
    engine.require_perception(false);
    grant(engine, MotionMode::Rcm)?;
    let limits = engine.inside_limits();
    let inside = (engine.reference_pose().tip - registration.point()).norm();
    engine.advance_along_needle(state, start, timeout, -(inside - tuning.rcm_exit_short), limits)?;
    // Out of the trocar: the RCM is released and free motion takes the needle clear.
    engine.leave_eye(registration);
    engine.hold();
    engine.settle(state, tuning.exit_settle)?;
    engine.dispatch(Event::PhaseDone(Phase::Retract), "needle out of the eye");
    Ok(Retracted(()))
}
