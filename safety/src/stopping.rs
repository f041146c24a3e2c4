//! The worst-case stopping distance behind every physical bound (SPEC §8): a monitor that trips
//! only when its bound is reached lets the robot cross it by whatever it moves before it stops,
//! so each such monitor trips this much earlier.
//!
//! After the bound is reached in the world, the robot keeps moving for
//! - the **reaction** time: the watchdog may be judging a robot state up to `state_deadline` old
//!   (an older one trips SR-TIMING), or the gate may pass commands for `heartbeat_timeout` on a
//!   stalled watchdog — the longest of these is [`crate::budget::stale_interval`] —, the trip
//!   holds the gate in the cycle it is seen, and the robot still reaches the setpoint it was last
//!   given (one command interval) — so `stale_interval + 2 / rate_hz`;
//! - the **braking** time: the held setpoint stops every motor from at most its speed limit at
//!   its acceleration limit (`specs/robot.toml`: `max_speed / max_accel`).
//!
//! A point of the needle moving at `v` does not speed up while it stops, so it travels at most
//! `v · (reaction + braking)` past the bound. `v` is the fastest the watchdog lets that point
//! move without tripping SR-SPEED: the phase's speed limits plus `speed_tolerance`.

use crate::limits::Limits;
use devices::RobotParams;

/// Reaction and braking times of a stop, from the limits and the robot (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StoppingModel {
    /// Seconds from the bound being reached to the motors starting to brake.
    pub reaction: f64,
    /// Seconds the motors need to brake from their speed limit.
    pub braking: f64,
    /// Factor on every speed limit the watchdog tolerates before SR-SPEED trips.
    pub speed_allowance: f64,
    /// Tolerated tip speed inside the eye (m/s).
    pub tip_inside: f64,
    /// Tolerated needle angular speed (rad/s).
    pub angular: f64,
    /// Tolerated slider speed in insertion (m/s).
    pub slider_insertion: f64,
}

impl StoppingModel {
    pub fn new(limits: &Limits, robot: &RobotParams) -> Self {
        let s = &limits.safety;
        let allowance = 1.0 + s.speed_tolerance;
        Self {
            reaction: crate::budget::stale_interval(limits) + 2.0 / limits.control.rate_hz,
            braking: robot.motors.max_speed / robot.motors.max_accel,
            speed_allowance: allowance,
            tip_inside: limits.speed.tip_inside * allowance,
            angular: limits.rotation_speed() * allowance,
            slider_insertion: limits.speed.slider_insertion * allowance,
        }
    }

    /// Time from the bound being reached until the robot is at rest (s).
    pub fn stopping_time(&self) -> f64 {
        self.reaction + self.braking
    }

    /// Worst-case travel past a bound of a point moving at `speed` (m).
    pub fn distance(&self, speed: f64) -> f64 {
        speed * self.stopping_time()
    }

    /// Fastest tolerated speed of the needle point nearest the RCM when the tip is `lever` from
    /// it: the tip's speed plus the needle's rotation about the tip (rigid-body velocity).
    pub fn rcm_point_speed(&self, lever: f64) -> f64 {
        self.tip_inside + self.angular * lever
    }

    /// Worst-case depth gained past a depth bound in insertion (m): the slider's tolerated speed.
    pub fn insertion_overshoot(&self) -> f64 {
        self.distance(self.slider_insertion)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_stopping_times_come_from_the_specs() {
        let limits = Limits::builtin();
        let robot = RobotParams::builtin();
        let m = StoppingModel::new(&limits, &robot);
        let expected_reaction = crate::budget::stale_interval(&limits) + 2.0 / limits.control.rate_hz;
        assert!((m.reaction - expected_reaction).abs() < 1e-12);
        assert!((m.braking - robot.motors.max_speed / robot.motors.max_accel).abs() < 1e-12);
        // The slider at 0.1 mm/s (+10 %) stops within a few micrometres.
        let overshoot = m.insertion_overshoot();
        assert!(overshoot > 0.0 && overshoot < 5e-6, "{overshoot}");
        // Farther from the RCM the needle sweeps faster there, so the margin grows.
        assert!(m.distance(m.rcm_point_speed(0.015)) > m.distance(m.rcm_point_speed(0.005)));
    }
}
