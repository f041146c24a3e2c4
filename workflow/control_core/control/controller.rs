//! The control core: one cycle turns the latest encoder state and the shaped master input into
//! absolute motor setpoints, in the motion mode the supervisor granted (SPEC §4).
//!
//! The controller integrates its own reference trajectory `q_ref` (what it has commanded) and
//! solves Algorithm 1 from it; the measured encoders drive the RCM deviation d_rcm (Eq. 2.12) and
//! the online speed reduction (Eq. 2.13). Reading the reference rather than the lagging encoders
//! keeps each step on the RCM manifold; the low-level PID's tracking error is what d_rcm shows.
//!
//! Nothing here allocates: every value is a fixed-size nalgebra type.

use super::rate_limit::{InputLimits, RateLimiter};
use super::rcm::{rcm_deviation, rcm_error, rcm_fraction, RcmSolver, RcmStepStatus, RcmTolerances, TipMotion};
use devices::kinematics::SLIDER;
use devices::{MotionMode, MotorCommand, MotorVector, RobotGeometry, RobotState};
use nalgebra::{Rotation3, Unit, Vector3};
use safety::Limits;

/// One cycle's input to the controller: the master (operator or planner) speeds and, for
/// insertion and retract, the slider speed request.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControlInput {
    /// m1..m3 translational (m/s), m4..m5 rotational (rad/s). Translations are in the needle
    /// frame (see [`needle_frame`]): m1, m2 move the tip across the needle and m3 along it
    /// (positive: forward, toward the tip). In free mode m4, m5 turn the needle about R.x / R.y
    /// through the tip; in RCM mode they pivot it about R.x / R.y through the RCM point.
    pub m: [f64; 5],
    /// Slider speed request in insertion (positive: advance) and retract (negative: withdraw), m/s.
    pub slider_speed: f64,
}

/// What one cycle did, for the recorder and the summary (the watchdog never reads this).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControlTelemetry {
    /// d_rcm from the measured encoders (Eq. 2.12), m; 0 before registration.
    pub d_rcm: f64,
    /// e_rcm of the reference state (Eq. 2.9), m.
    pub reference_rcm_error: f64,
    /// λ of the reference state.
    pub lambda: f64,
    pub halvings: u32,
    pub iterations: u32,
    pub unreachable: bool,
    pub speed_reduced: bool,
    /// Shaped input actually applied (Eq. 2.10–2.11).
    pub applied: [f64; 5],
}

/// Controller settings derived from the limits file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerConfig {
    pub period: f64,
    pub free_limits: InputLimits,
    pub rcm_limits: InputLimits,
    pub slider_insertion_speed: f64,
    pub retract_speed: f64,
    pub slider_accel: f64,
    pub kappa: f64,
    pub rcm_tolerance: f64,
    /// Inside the eye, also bound the tip speed caused by a pivot (ω·r ≤ tip_inside). The
    /// thesis's pivot experiment runs without it.
    pub bound_pivot_tip_speed: bool,
    pub tip_inside_speed: f64,
    pub tolerances: RcmTolerances,
}

impl ControllerConfig {
    pub fn from_limits(limits: &Limits) -> Self {
        let c = &limits.control;
        let s = &limits.speed;
        let a = &limits.accel;
        Self {
            period: limits.period(),
            free_limits: InputLimits::new(s.tip_outside, limits.rotation_speed(), a.translation, limits.rotation_accel()),
            rcm_limits: InputLimits::new(s.tip_inside, limits.rotation_speed(), a.translation, limits.rotation_accel()),
            slider_insertion_speed: s.slider_insertion,
            retract_speed: s.retract,
            slider_accel: a.translation,
            kappa: c.kappa,
            rcm_tolerance: c.rcm_tolerance,
            bound_pivot_tip_speed: true,
            tip_inside_speed: s.tip_inside,
            tolerances: RcmTolerances { eps1: c.eps1, eps2: c.eps2, max_halving_depth: c.max_halving_depth, max_iterations: c.max_iterations },
        }
    }
}

/// The controller state.
#[derive(Debug, Clone)]
pub struct Controller {
    pub config: ControllerConfig,
    solver: RcmSolver,
    limiter: RateLimiter,
    q_ref: MotorVector,
    mode: MotionMode,
    rcm: Option<Vector3<f64>>,
    slider_speed: f64,
    seq: u64,
    /// Bug injection (fault `controller.rcm_off`): ignore the RCM constraint in RCM mode.
    pub rcm_constraint_disabled: bool,
}

impl Controller {
    pub fn new(geometry: RobotGeometry, config: ControllerConfig, start: MotorVector) -> Self {
        Self {
            solver: RcmSolver::new(geometry, config.tolerances),
            config,
            limiter: RateLimiter::default(),
            q_ref: start,
            mode: MotionMode::Hold,
            rcm: None,
            slider_speed: 0.0,
            seq: 0,
            rcm_constraint_disabled: false,
        }
    }

    pub fn geometry(&self) -> &RobotGeometry {
        &self.solver.geometry
    }

    pub fn mode(&self) -> MotionMode {
        self.mode
    }

    pub fn reference(&self) -> MotorVector {
        self.q_ref
    }

    pub fn rcm_point(&self) -> Option<Vector3<f64>> {
        self.rcm
    }

    /// Switch mode; the ramps restart from rest so no mode inherits another's speed.
    pub fn set_mode(&mut self, mode: MotionMode) {
        if mode != self.mode {
            self.limiter.reset();
            self.slider_speed = 0.0;
            self.mode = mode;
        }
    }

    /// Register the RCM point at the current reference tip (trocar registration, λ = 1).
    pub fn register_rcm_at_tip(&mut self) -> Vector3<f64> {
        let tip = self.solver.geometry.forward(&self.q_ref).tip;
        self.rcm = Some(tip);
        tip
    }

    /// Register the RCM point at fraction λ along the needle (λ = 1: the tip).
    pub fn register_rcm_at_fraction(&mut self, lambda: f64) -> Vector3<f64> {
        let p = self.solver.geometry.forward(&self.q_ref);
        let point = p.base + (p.tip - p.base) * lambda;
        self.rcm = Some(point);
        point
    }

    pub fn clear_rcm(&mut self) {
        self.rcm = None;
    }

    /// Restart the reference from the measured encoders (after a hold by the gate).
    pub fn resync(&mut self, encoders: &MotorVector) {
        if encoders.iter().all(|x| x.is_finite()) {
            self.q_ref = *encoders;
        }
        self.limiter.reset();
        self.slider_speed = 0.0;
    }

    /// One control cycle at `time`.
    pub fn cycle(&mut self, time: f64, state: &RobotState, input: &ControlInput) -> (MotorCommand, ControlTelemetry) {
        self.cycle_after(time, 1, state, input)
    }

    /// One control cycle at `time`, `periods` control periods after the previous one (more than
    /// one after a stall of the wall clock): the reference moves over the time that really
    /// passed, as the robot's own interpolation went on meanwhile.
    pub fn cycle_after(&mut self, time: f64, periods: u64, state: &RobotState, input: &ControlInput) -> (MotorCommand, ControlTelemetry) {
        let dt = if periods > 1 { periods as f64 * self.config.period } else { self.config.period };
        let g = self.solver.geometry;
        let mut telemetry = ControlTelemetry::default();
        let measured = g.forward(&state.encoders);
        let reference = g.forward(&self.q_ref);
        if let Some(rcm) = self.rcm {
            telemetry.d_rcm = rcm_deviation(&measured.tip, &measured.base, &rcm);
            telemetry.reference_rcm_error = rcm_error(&reference.tip, &reference.base, &rcm);
            telemetry.lambda = rcm_fraction(&reference.base, &rcm, g.needle_length);
        }
        // Eq. 2.13; a NaN deviation (dropped encoders) also reduces speed.
        let speed_reduced = self.rcm.is_some() && !(telemetry.d_rcm < self.config.kappa * self.config.rcm_tolerance);
        telemetry.speed_reduced = speed_reduced;

        match self.mode {
            MotionMode::Hold => {
                self.limiter.reset();
                self.slider_speed = 0.0;
            }
            MotionMode::Free => {
                let v = self.limiter.apply(&input.m, dt, &self.config.free_limits, false);
                telemetry.applied = v;
                let tip = reference.tip + needle_frame_displacement(&reference.axis, &v) * dt;
                let turn = Rotation3::from_axis_angle(&Vector3::x_axis(), v[3] * dt) * Rotation3::from_axis_angle(&Vector3::y_axis(), v[4] * dt);
                let axis = turn * reference.axis;
                match g.inverse(&tip, &axis) {
                    Ok(q) => self.q_ref = q,
                    Err(_) => {
                        telemetry.unreachable = true;
                        self.limiter.reset();
                    }
                }
            }
            MotionMode::Rcm => self.rcm_cycle(&reference, input, dt, speed_reduced, &mut telemetry),
            MotionMode::Insertion | MotionMode::Retract => {
                let (lo, hi) = if self.mode == MotionMode::Insertion {
                    (-self.config.slider_insertion_speed, self.config.slider_insertion_speed)
                } else {
                    (-self.config.retract_speed, 0.0)
                };
                let desired = if input.slider_speed.is_finite() { input.slider_speed.clamp(lo, hi) } else { 0.0 };
                let step = self.config.slider_accel * dt;
                self.slider_speed += (desired - self.slider_speed).clamp(-step, step);
                let s = self.q_ref[SLIDER] + self.slider_speed * dt;
                if s >= g.motor_min[SLIDER] && s <= g.motor_max[SLIDER] {
                    self.q_ref[SLIDER] = s;
                } else {
                    telemetry.unreachable = true;
                    self.slider_speed = 0.0;
                }
                telemetry.applied = [0.0, 0.0, self.slider_speed, 0.0, 0.0];
            }
        }
        (self.command(time), telemetry)
    }

    /// The RCM mode's cycle (Algorithm 1): the rate-limited input as a pivot about the RCM point
    /// or a translation along the needle, solved by the RCM step (Eq. 2.3–2.9).
    fn rcm_cycle(&mut self, reference: &devices::NeedlePose, input: &ControlInput, dt: f64, speed_reduced: bool, telemetry: &mut ControlTelemetry) {
        let Some(rcm) = self.rcm else {
            // RCM mode without a registered point cannot move.
            telemetry.unreachable = true;
            return;
        };
        let g = self.solver.geometry;
        let mut limits = self.config.rcm_limits;
        if self.config.bound_pivot_tip_speed {
            let r = (reference.tip - rcm).norm().max(1e-6);
            // 80 %: room for the motors' transient tracking error under the watchdog's limit.
            let omega = (0.8 * self.config.tip_inside_speed / r).min(limits.v_max[3]);
            limits.v_max[3] = omega;
            limits.v_max[4] = omega;
        }
        let v = self.limiter.apply(&input.m, dt, &limits, speed_reduced);
        telemetry.applied = v;
        let motion = if v[3] != 0.0 || v[4] != 0.0 {
            let w = Vector3::new(v[3], v[4], 0.0);
            let angle = w.norm() * dt;
            TipMotion::Pivot { axis: Unit::new_normalize(w), angle }
        } else {
            TipMotion::Translate(needle_frame_displacement(&reference.axis, &v) * dt)
        };
        if self.rcm_constraint_disabled {
            // Injected controller bug: treat the motion as free motion about the tip.
            if let TipMotion::Translate(d) = motion {
                if let Ok(q) = g.inverse(&(reference.tip + d), &reference.axis) {
                    self.q_ref = q;
                }
            } else if let TipMotion::Pivot { axis, angle } = motion {
                let r = Rotation3::from_axis_angle(&axis, angle);
                if let Ok(q) = g.inverse(&reference.tip, &(r * reference.axis)) {
                    self.q_ref = q;
                }
            }
        } else {
            let step = self.solver.step(&self.q_ref, motion, &rcm);
            telemetry.halvings = step.halvings;
            telemetry.iterations = step.iterations;
            if step.status == RcmStepStatus::Accepted {
                self.q_ref += step.dq;
            } else if motion_is_nonzero(&motion) {
                telemetry.unreachable = true;
                self.limiter.reset();
            }
        }
    }

    fn command(&mut self, time: f64) -> MotorCommand {
        self.seq += 1;
        MotorCommand { seq: self.seq, time, setpoint: self.q_ref, mode: self.mode }
    }
}

/// The needle frame (e1, e2, e3) for a needle along `axis`: e3 = axis, e1 ⟂ axis in the R.x–R.z
/// plane, e2 = e3 × e1. Valid for any axis the robot can reach (it never points along R.y).
pub fn needle_frame(axis: &Vector3<f64>) -> [Vector3<f64>; 3] {
    let e3 = *axis;
    let e1 = Vector3::y().cross(&e3).normalize();
    let e2 = e3.cross(&e1);
    [e1, e2, e3]
}

fn needle_frame_displacement(axis: &Vector3<f64>, v: &[f64; 5]) -> Vector3<f64> {
    let [e1, e2, e3] = needle_frame(axis);
    e1 * v[0] + e2 * v[1] + e3 * v[2]
}

fn motion_is_nonzero(m: &TipMotion) -> bool {
    match m {
        TipMotion::Translate(d) => d.norm() > 0.0,
        TipMotion::Pivot { angle, .. } => *angle != 0.0,
    }
}
