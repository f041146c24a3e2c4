//! Shared fixtures: a lockstep "robot" that turns a motor trajectory into quantised encoder
//! packets, a pivoting trajectory about an RCM point through the robot's inverse kinematics, and
//! context builders.
#![allow(dead_code)]

use devices::kinematics::{MotorVector, RobotGeometry};
use devices::{MotionMode, MotorCommand, RobotParams, RobotState, RobotStatus};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use perception::{EstimatorKind, PerceptionResult};
use safety::{HandEye, Limits, RequirementId, SafetyContext, Watchdog, WatchdogStatus};

pub const DT: f64 = 0.001;

pub fn robot() -> RobotParams {
    RobotParams::builtin()
}

pub fn limits() -> Limits {
    Limits::builtin()
}

pub fn geometry() -> RobotGeometry {
    RobotGeometry::from_params(&robot())
}

pub fn quantum() -> f64 {
    robot().motors.encoder_resolution
}

/// Round each motor to the encoder resolution, as the encoders report it.
pub fn quantise(m: &MotorVector) -> MotorVector {
    let q = quantum();
    m.map(|x| (x / q).round() * q)
}

/// A nominal motor vector well inside the travel, needle tilted in both units.
pub fn base_motors() -> MotorVector {
    MotorVector::new(0.0, 0.004, 0.0, 0.002, 0.010)
}

/// The RCM point 8 mm behind the tip of `base_motors()` along the needle (inside the segment).
pub fn rcm_point() -> Vector3<f64> {
    let pose = geometry().forward(&base_motors());
    pose.tip - pose.axis * 0.008
}

/// Pivot about the RCM point: the tip follows a smooth Lissajous figure of amplitude `amplitude`
/// (m) at `omega` (rad/s), starting at rest (every velocity is zero at t = 0); the axis always
/// passes through x_rcm; motors by closed-form IK.
pub fn pivot_motors(t: f64, amplitude: f64, omega: f64) -> MotorVector {
    let g = geometry();
    let tip0 = g.forward(&base_motors()).tip;
    let rcm = rcm_point();
    let tip = tip0
        + Vector3::new(amplitude * (1.0 - (omega * t).cos()), amplitude * (1.0 - (0.7 * omega * t).cos()), 0.3 * amplitude * (1.0 - (0.5 * omega * t).cos()));
    let axis = (tip - rcm).normalize();
    g.inverse(&tip, &axis).expect("pivot trajectory stays in travel")
}

/// Lockstep driver: each `step` makes one packet and one command at the next cycle.
pub struct Lockstep {
    pub cycle: u64,
    pub seq: u64,
    pub time: f64,
    pub command_seq: u64,
}

impl Lockstep {
    pub fn new() -> Self {
        Self { cycle: 0, seq: 0, time: 0.0, command_seq: 0 }
    }

    pub fn state(&mut self, encoders: MotorVector) -> RobotState {
        self.seq += 1;
        RobotState { seq: self.seq, time: self.time, encoders, status: RobotStatus::Ok, drive_travel: None }
    }

    pub fn command(&mut self, setpoint: MotorVector, mode: MotionMode) -> MotorCommand {
        self.command_seq += 1;
        MotorCommand { seq: self.command_seq, time: self.time, setpoint, mode }
    }

    /// One cycle: robot at `motors` (quantised), command with the same setpoint.
    pub fn tick(&mut self, wd: &mut Watchdog, motors: MotorVector, mode: MotionMode, ctx: &SafetyContext) -> WatchdogStatus {
        let state = self.state(quantise(&motors));
        let command = self.command(motors, mode);
        let status = wd.tick(self.cycle, self.time, &state, Some(&command), ctx);
        self.advance();
        status
    }

    pub fn advance(&mut self) {
        self.cycle += 1;
        self.time = self.cycle as f64 * DT;
    }
}

/// Run `cycles` cycles of `motors(t)` and return the first trip's requirement and cycle.
pub fn run(
    wd: &mut Watchdog,
    ls: &mut Lockstep,
    cycles: u64,
    mode: MotionMode,
    ctx: &SafetyContext,
    motors: impl Fn(f64) -> MotorVector,
) -> Option<(RequirementId, u64)> {
    for _ in 0..cycles {
        let t = ls.time;
        ls.tick(wd, motors(t), mode, ctx);
    }
    wd.latched_trip().map(|t| (t.requirement, t.cycle))
}

/// Run `cycles` cycles of `motors(t)` and return the latched trip; panics when none tripped.
pub fn wd_trip(wd: &mut Watchdog, ls: &mut Lockstep, cycles: u64, mode: MotionMode, c: &SafetyContext, motors: impl Fn(f64) -> MotorVector) -> safety::Trip {
    run(wd, ls, cycles, mode, c, motors);
    wd.latched_trip().cloned().expect("tripped")
}

pub fn watchdog() -> Watchdog {
    Watchdog::new(limits(), &robot()).expect("builtin limits and robot are consistent")
}

pub fn watchdog_with(limits: Limits) -> Watchdog {
    Watchdog::new(limits, &robot()).expect("test limits are consistent")
}

pub fn ctx(mode: MotionMode, in_eye: bool) -> SafetyContext {
    SafetyContext { in_eye, ..SafetyContext::new(mode, "test") }
}

/// A T_RO that is not the identity, with a good residual.
pub fn hand_eye() -> HandEye {
    HandEye {
        t_ro: Isometry3::from_parts(Translation3::new(0.002, -0.001, -0.045), UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3)),
        residual_mean: 5e-6,
        residual_max: 12e-6,
    }
}

/// Context of an armed insertion with calibration and target.
pub fn insertion_ctx(target_depth: f64) -> SafetyContext {
    SafetyContext {
        in_eye: true,
        target_depth: Some(target_depth),
        hand_eye: Some(hand_eye()),
        insertion_armed: true,
        rcm_point: None,
        ..SafetyContext::new(MotionMode::Insertion, "insertion")
    }
}

/// A depth estimate of a volume acquired at `acquired_at`.
pub fn depth_result(volume_seq: u64, acquired_at: f64, depth: f64, rpe_margin: Option<f64>) -> PerceptionResult {
    PerceptionResult {
        volume_seq,
        acquired_at,
        produced_at: acquired_at + 0.1,
        tip: None,
        axis: None,
        roll: None,
        depth: Some(depth),
        rpe_margin,
        ilm_z_at_tip: None,
        confidence: 0.9,
        rejected: None,
        source: EstimatorKind::Surrogate,
        retina_motion: None,
    }
}

pub fn with_slider(mut m: MotorVector, s: f64) -> MotorVector {
    m[devices::kinematics::SLIDER] = s;
    m
}
