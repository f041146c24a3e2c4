//! Robot parameters of `specs/robot.toml` (SPEC §2), validated at load (SR-CONFIG).

use crate::config::{load_toml, parse_toml, ConfigError, Validator};
use crate::kinematics::MotorVector;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The built-in default, so `subretinal run` works on a fresh clone from any directory.
pub const DEFAULT_ROBOT_TOML: &str = include_str!("../../specs/robot.toml");

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Geometry {
    pub d_a: f64,
    pub d_b: f64,
    pub h_ab: f64,
    pub h_bc: f64,
    pub l0: f64,
    pub needle_length: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Motors {
    pub travel_min: f64,
    pub travel_max: f64,
    pub slider_min: f64,
    pub slider_max: f64,
    pub max_speed: f64,
    pub max_accel: f64,
    pub encoder_resolution: f64,
    pub pid_rate_hz: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PidGains {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
    pub stick_slip_step: f64,
    pub gain_spread: f64,
    /// Spread each new setpoint over the interval since the previous command.
    #[serde(default = "default_true")]
    pub interpolate_setpoints: bool,
    /// With interpolation, how long a setpoint ramp goes on at its speed when the next command is
    /// late (s), before the target holds: the speed part of a position-and-speed command.
    #[serde(default)]
    pub setpoint_extrapolation_s: f64,
}

fn default_true() -> bool {
    true
}

fn default_lost_after_exchanges() -> u32 {
    LinkParams::default().lost_after_exchanges
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Mount {
    pub translation: [f64; 3],
    pub rpy_deg: [f64; 3],
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Home {
    pub motors: [f64; 5],
}

/// Everything `specs/robot.toml` holds.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RobotParams {
    pub geometry: Geometry,
    pub motors: Motors,
    pub pid: PidGains,
    pub mount: Mount,
    pub home: Home,
    /// The robot server's link and its own command watchdog (`subretinal robot-server`).
    #[serde(default)]
    pub link: LinkParams,
}

/// `[link]`: timing of the robot link and the server's command watchdog.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LinkParams {
    /// The server holds the motors when no valid command came for this long (ms): wall time in
    /// a wall-clock session, robot time in a stepped one.
    pub command_timeout_ms: f64,
    /// A stepped session's robot time stands still while the client is silent, so the server
    /// also holds when no valid datagram at all arrives for this long of wall time (ms).
    pub stepped_idle_timeout_ms: f64,
    /// How long a stepped client waits for its state reply before the exchange counts as lost (ms).
    pub stepped_reply_timeout_ms: f64,
    /// How long the client waits for the server's answer to its session request (ms).
    pub handshake_timeout_ms: f64,
    /// The client counts the robot as lost after this many exchanges in a row without a state
    /// report (one exchange per control cycle).
    #[serde(default = "default_lost_after_exchanges")]
    pub lost_after_exchanges: u32,
}

impl Default for LinkParams {
    fn default() -> Self {
        Self {
            command_timeout_ms: 10.0,
            stepped_idle_timeout_ms: 1000.0,
            stepped_reply_timeout_ms: 250.0,
            handshake_timeout_ms: 1000.0,
            lost_after_exchanges: 3,
        }
    }
}

impl RobotParams {
    /// Load and validate a robot file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let params: RobotParams = load_toml(path)?;
        params.validate(path)?;
        Ok(params)
    }

    /// The embedded `specs/robot.toml`.
    pub fn builtin() -> Self {
        Self::from_toml_str(Path::new("specs/robot.toml"), DEFAULT_ROBOT_TOML).expect("the embedded specs/robot.toml is valid (checked by tests)")
    }

    /// Parse and validate TOML text attributed to `path`.
    pub fn from_toml_str(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let params: RobotParams = parse_toml(path, text)?;
        params.validate(path)?;
        Ok(params)
    }

    /// Physical plausibility of every value; the ranges are wide enough for any bench-top
    /// ophthalmic robot and narrow enough to catch unit mistakes (mm typed as m).
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let v = Validator::new(path);
        let g = &self.geometry;
        v.positive("geometry.d_a", g.d_a, 0.2, "m")?;
        v.positive("geometry.d_b", g.d_b, 0.2, "m")?;
        v.range("geometry.h_ab", g.h_ab, 0.0, 0.2, "m")?;
        v.range("geometry.h_bc", g.h_bc, 0.0, 0.2, "m")?;
        v.range("geometry.l0", g.l0, 0.0, 0.2, "m")?;
        v.positive("geometry.needle_length", g.needle_length, 0.1, "m")?;
        let m = &self.motors;
        v.range("motors.travel_min", m.travel_min, -0.1, 0.0, "m")?;
        v.range("motors.travel_max", m.travel_max, 0.0, 0.1, "m")?;
        v.require(m.travel_max > m.travel_min, "motors.travel_max", m.travel_max, "must be greater than motors.travel_min")?;
        v.range("motors.slider_min", m.slider_min, -0.1, 0.1, "m")?;
        v.range("motors.slider_max", m.slider_max, -0.1, 0.1, "m")?;
        v.require(m.slider_max > m.slider_min, "motors.slider_max", m.slider_max, "must be greater than motors.slider_min")?;
        v.positive("motors.max_speed", m.max_speed, 0.1, "m/s")?;
        v.positive("motors.max_accel", m.max_accel, 10.0, "m/s^2")?;
        v.range("motors.encoder_resolution", m.encoder_resolution, 1e-10, 1e-5, "m")?;
        v.range("motors.pid_rate_hz", m.pid_rate_hz, 1000.0, 100_000.0, "Hz")?;
        let p = &self.pid;
        v.positive("pid.kp", p.kp, 1e5, "1/s")?;
        v.range("pid.ki", p.ki, 0.0, 1e7, "1/s^2")?;
        v.range("pid.kd", p.kd, 0.0, 1.0, "")?;
        v.range("pid.stick_slip_step", p.stick_slip_step, 0.0, 1e-6, "m")?;
        v.range("pid.gain_spread", p.gain_spread, 0.0, 0.5, "(fraction)")?;
        for (i, t) in self.mount.translation.iter().enumerate() {
            v.range(&format!("mount.translation[{i}]"), *t, -1.0, 1.0, "m")?;
        }
        for (i, a) in self.mount.rpy_deg.iter().enumerate() {
            v.range(&format!("mount.rpy_deg[{i}]"), *a, -180.0, 180.0, "deg")?;
        }
        for (i, q) in self.home.motors.iter().enumerate() {
            let (lo, hi) = if i == 4 { (m.slider_min, m.slider_max) } else { (m.travel_min, m.travel_max) };
            v.range(&format!("home.motors[{i}]"), *q, lo, hi, "m (motor travel)")?;
        }
        let l = &self.link;
        v.range("link.command_timeout_ms", l.command_timeout_ms, 1.0, 1000.0, "ms")?;
        v.range("link.stepped_idle_timeout_ms", l.stepped_idle_timeout_ms, 10.0, 60_000.0, "ms")?;
        v.range("link.stepped_reply_timeout_ms", l.stepped_reply_timeout_ms, 1.0, 10_000.0, "ms")?;
        v.range("link.handshake_timeout_ms", l.handshake_timeout_ms, 10.0, 60_000.0, "ms")?;
        v.range("link.lost_after_exchanges", f64::from(l.lost_after_exchanges), 1.0, 1000.0, "exchanges")?;
        Ok(())
    }

    /// T_WR, the mount pose of the robot base in the world (eye) frame.
    pub fn mount_pose(&self) -> Isometry3<f64> {
        let [r, p, y] = self.mount.rpy_deg.map(f64::to_radians);
        Isometry3::from_parts(Translation3::from(Vector3::from(self.mount.translation)), UnitQuaternion::from_euler_angles(r, p, y))
    }

    pub fn home_motors(&self) -> MotorVector {
        MotorVector::from(self.home.motors)
    }

    /// Lower travel bound per motor (a1, a2, b1, b2, s).
    pub fn motor_min(&self) -> MotorVector {
        let m = &self.motors;
        MotorVector::new(m.travel_min, m.travel_min, m.travel_min, m.travel_min, m.slider_min)
    }

    /// Upper travel bound per motor (a1, a2, b1, b2, s).
    pub fn motor_max(&self) -> MotorVector {
        let m = &self.motors;
        MotorVector::new(m.travel_max, m.travel_max, m.travel_max, m.travel_max, m.slider_max)
    }

    /// Whether every motor lies within its travel.
    pub fn within_travel(&self, q: &MotorVector) -> bool {
        let (lo, hi) = (self.motor_min(), self.motor_max());
        (0..5).all(|i| q[i] >= lo[i] && q[i] <= hi[i])
    }
}
