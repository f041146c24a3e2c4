//! SR-SPEED and SR-ACCEL: tip, needle-angular, slider and per-motor speeds and accelerations from
//! windowed encoder differences (see [`crate::motion`] for the quantisation deadband), each over
//! its limit by more than the configured tolerance for `speed_cycles` consecutive cycles.

use super::Persistence;
use crate::context::SafetyContext;
use crate::limits::Limits;
use crate::motion::MotionEstimate;
use crate::requirement::Verdict;
use devices::{MotionMode, RobotParams};

/// Speed limits of SPEC §4 with the watchdog's tolerance.
#[derive(Debug, Clone, PartialEq)]
pub struct SpeedMonitor {
    pub tip_outside: f64,
    pub tip_inside: f64,
    pub angular: f64,
    pub slider_insertion: f64,
    pub retract: f64,
    pub motor: f64,
    /// Allowed excess fraction over each limit.
    pub tolerance: f64,
    tip: Persistence,
    angular_count: Persistence,
    slider: Persistence,
    motors: Persistence,
    /// Cycles after a change of the granted mode during which the previous mode's slider limit
    /// still applies: the robot brakes, and the windowed speed lags the motion by its window
    /// (`speed_window` + `motors.max_speed / motors.max_accel`, at the control rate).
    braking_cycles: u32,
    previous_mode: Option<MotionMode>,
    braking_from: Option<(MotionMode, u32)>,
}

impl SpeedMonitor {
    pub fn new(limits: &Limits, robot: &RobotParams) -> Self {
        let cycles = limits.safety.speed_cycles;
        Self {
            tip_outside: limits.speed.tip_outside,
            tip_inside: limits.speed.tip_inside,
            angular: limits.rotation_speed(),
            slider_insertion: limits.speed.slider_insertion,
            retract: limits.speed.retract,
            motor: robot.motors.max_speed,
            tolerance: limits.safety.speed_tolerance,
            tip: Persistence::new(cycles),
            angular_count: Persistence::new(cycles),
            slider: Persistence::new(cycles),
            motors: Persistence::new(cycles),
            braking_cycles: braking_cycles(limits, robot),
            previous_mode: None,
            braking_from: None,
        }
    }

    pub fn reset(&mut self) {
        self.tip.reset();
        self.angular_count.reset();
        self.slider.reset();
        self.motors.reset();
        self.previous_mode = None;
        self.braking_from = None;
    }

    /// The tip limit for the context: inside the eye the slower one.
    pub fn tip_limit(&self, context: &SafetyContext) -> f64 {
        if context.in_eye {
            self.tip_inside
        } else {
            self.tip_outside
        }
    }

    /// The slider limit for the granted mode, if that mode has its own.
    pub fn slider_limit(&self, context: &SafetyContext) -> Option<f64> {
        self.slider_limit_of(context.granted_mode, context.in_eye)
    }

    fn slider_limit_of(&self, mode: MotionMode, in_eye: bool) -> Option<f64> {
        match mode {
            MotionMode::Insertion => Some(self.slider_insertion),
            MotionMode::Retract => Some(self.retract),
            // Hold permits no motion; in the eye the slowest slider limit bounds any drift.
            MotionMode::Hold if in_eye => Some(self.slider_insertion),
            _ => None,
        }
    }

    /// The slider limit of this cycle: the granted mode's, or while the robot brakes from the
    /// previous mode (for [`Self::braking_cycles`] after the change) the looser of the two
    /// (none when the previous mode had none: its motion is bounded by the tip limit).
    fn effective_slider_limit(&mut self, context: &SafetyContext) -> Option<f64> {
        if let Some(previous) = self.previous_mode.filter(|&m| m != context.granted_mode) {
            self.braking_from = Some((previous, self.braking_cycles));
        }
        self.previous_mode = Some(context.granted_mode);
        let now = self.slider_limit_of(context.granted_mode, context.in_eye);
        match self.braking_from.take() {
            Some((previous, left)) if left > 0 => {
                self.braking_from = Some((previous, left - 1));
                match (now, self.slider_limit_of(previous, context.in_eye)) {
                    (Some(a), Some(b)) => Some(a.max(b)),
                    _ => None,
                }
            }
            _ => now,
        }
    }

    pub fn check(&mut self, est: &MotionEstimate, context: &SafetyContext) -> Verdict {
        let slider_limit = self.effective_slider_limit(context);
        if !est.speeds_valid {
            return Verdict::Nominal;
        }
        let k = 1.0 + self.tolerance;
        let mut verdict = Verdict::Nominal;

        let tip_limit = self.tip_limit(context);
        verdict = verdict.worst(persist_check(&mut self.tip, est.tip_speed_bound, tip_limit, k, || {
            crate::inline_text!(
                "tip speed {:.3} mm/s (raw {:.3}) over the {} limit {:.3} mm/s (+{:.0}%)",
                est.tip_speed_bound * 1e3,
                est.tip_speed * 1e3,
                if context.in_eye { "inside-eye" } else { "outside-eye" },
                tip_limit * 1e3,
                self.tolerance * 100.0
            )
        }));
        let angular = self.angular;
        verdict = verdict.worst(persist_check(&mut self.angular_count, est.angular_speed_bound, angular, k, || {
            crate::inline_text!("needle angular speed {:.2}°/s over the limit {:.2}°/s", est.angular_speed_bound.to_degrees(), angular.to_degrees())
        }));
        if let Some(slider_limit) = slider_limit {
            let mode = context.granted_mode.name();
            verdict = verdict.worst(persist_check(&mut self.slider, est.slider_speed_bound, slider_limit, k, || {
                crate::inline_text!("slider speed {:.3} mm/s over the {mode} limit {:.3} mm/s", est.slider_speed * 1e3, slider_limit * 1e3)
            }));
        } else {
            self.slider.reset();
        }
        let motor = self.motor;
        verdict = verdict.worst(persist_check(&mut self.motors, est.max_motor_speed, motor, k, || {
            let i = argmax(&est.motor_speed_bound);
            crate::inline_text!(
                "motor {} speed {:.3} mm/s over the motor limit {:.3} mm/s",
                devices::kinematics::MOTOR_NAMES[i],
                est.motor_speed_bound[i] * 1e3,
                motor * 1e3
            )
        }));
        verdict
    }
}

/// Cycles for the robot to brake from a mode's speed and for the windowed speed estimate to see
/// it: the finite difference's span plus the stopping time at the motors' acceleration limit.
fn braking_cycles(limits: &Limits, robot: &RobotParams) -> u32 {
    let seconds = limits.safety.speed_window + robot.motors.max_speed / robot.motors.max_accel;
    (seconds * limits.control.rate_hz).ceil().clamp(1.0, 1e6) as u32
}

/// Acceleration limits of SPEC §4: tip translation, needle rotation, per motor.
#[derive(Debug, Clone, PartialEq)]
pub struct AccelMonitor {
    pub tip: f64,
    pub angular: f64,
    pub motor: f64,
    pub tolerance: f64,
    tip_count: Persistence,
    angular_count: Persistence,
    motor_count: Persistence,
    /// Cycles a stop takes to leave the acceleration estimate: the braking time, the speed
    /// window and the acceleration window (at the control rate).
    stopping_cycles: u32,
    previous_mode: Option<MotionMode>,
    stopping_left: u32,
}

impl AccelMonitor {
    pub fn new(limits: &Limits, robot: &RobotParams) -> Self {
        let cycles = limits.safety.speed_cycles;
        Self {
            tip: limits.accel.translation,
            angular: limits.rotation_accel(),
            motor: robot.motors.max_accel,
            tolerance: limits.safety.accel_tolerance,
            tip_count: Persistence::new(cycles),
            angular_count: Persistence::new(cycles),
            motor_count: Persistence::new(cycles),
            stopping_cycles: braking_cycles(limits, robot) + (limits.safety.accel_window * limits.control.rate_hz).ceil().clamp(0.0, 1e6) as u32,
            previous_mode: None,
            stopping_left: 0,
        }
    }

    pub fn reset(&mut self) {
        self.tip_count.reset();
        self.angular_count.reset();
        self.motor_count.reset();
        self.previous_mode = None;
        self.stopping_left = 0;
    }

    /// Whether the robot is stopping into a hold granted this cycle or within the last
    /// `stopping_cycles`: the hold freezes the setpoint and the motors brake at their own limit
    /// (SPEC §8 and the stopping model in specs/limits.toml), so only the motors' physical
    /// acceleration limit applies while the stop is in the estimate.
    fn stopping(&mut self, context: &SafetyContext) -> bool {
        let mode = context.granted_mode;
        if mode == MotionMode::Hold && self.previous_mode.is_some_and(|m| m != MotionMode::Hold) {
            self.stopping_left = self.stopping_cycles;
        } else if mode != MotionMode::Hold {
            self.stopping_left = 0;
        }
        self.previous_mode = Some(mode);
        let stopping = self.stopping_left > 0;
        self.stopping_left = self.stopping_left.saturating_sub(1);
        stopping
    }

    pub fn check(&mut self, est: &MotionEstimate, context: &SafetyContext) -> Verdict {
        let stopping = self.stopping(context);
        if !est.accels_valid {
            return Verdict::Nominal;
        }
        let k = 1.0 + self.tolerance;
        let (tip, angular, motor) = (self.tip, self.angular, self.motor);
        let mut verdict = Verdict::Nominal;
        if stopping {
            self.tip_count.reset();
            self.angular_count.reset();
        } else {
            verdict = persist_check(&mut self.tip_count, est.tip_accel_bound, tip, k, || {
                crate::inline_text!(
                    "tip acceleration {:.2} mm/s² (raw {:.2}) over the limit {:.2} mm/s²",
                    est.tip_accel_bound * 1e3,
                    est.tip_accel * 1e3,
                    tip * 1e3
                )
            });
            verdict = verdict.worst(persist_check(&mut self.angular_count, est.angular_accel_bound, angular, k, || {
                crate::inline_text!(
                    "needle angular acceleration {:.1}°/s² over the limit {:.1}°/s²",
                    est.angular_accel_bound.to_degrees(),
                    angular.to_degrees()
                )
            }));
        }
        verdict = verdict.worst(persist_check(&mut self.motor_count, est.max_motor_accel, motor, k, || {
            let i = argmax(&est.motor_accel_bound);
            crate::inline_text!(
                "motor {} acceleration {:.1} mm/s² over the motor limit {:.1} mm/s²",
                devices::kinematics::MOTOR_NAMES[i],
                est.motor_accel_bound[i] * 1e3,
                motor * 1e3
            )
        }));
        verdict
    }
}

/// Over `limit·k` for the persistence count → violation; over `limit` at all → warning.
fn persist_check(count: &mut Persistence, value: f64, limit: f64, k: f64, message: impl FnOnce() -> crate::InlineText) -> Verdict {
    let threshold = limit * k;
    let over = value > threshold || value.is_nan();
    if count.update(over) {
        Verdict::violation(value, threshold, message())
    } else if over || value > limit {
        Verdict::Warning
    } else {
        Verdict::Nominal
    }
}

fn argmax(values: &[f64; 5]) -> usize {
    let mut best = 0;
    for i in 1..5 {
        if values[i] > values[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slider_moving(speed: f64) -> MotionEstimate {
        MotionEstimate { speeds_valid: true, slider_speed: speed, slider_speed_bound: speed, ..Default::default() }
    }

    fn in_eye(mode: MotionMode) -> SafetyContext {
        let mut c = SafetyContext::new(mode, "test");
        c.in_eye = true;
        c
    }

    /// A hold granted while the slider moves at an RCM motion's speed is not an over-speed while
    /// the robot brakes and the window catches up; the same speed kept after that trips.
    #[test]
    fn a_hold_mid_motion_allows_braking_then_enforces_the_hold_limit() {
        let limits = Limits::builtin();
        let robot = RobotParams::builtin();
        let mut monitor = SpeedMonitor::new(&limits, &robot);
        let grace = braking_cycles(&limits, &robot);
        assert!(grace as usize > limits.safety.speed_cycles as usize, "the grace must outlast the persistence");
        let fast = slider_moving(4.0 * limits.speed.slider_insertion);
        for _ in 0..100 {
            assert!(!matches!(monitor.check(&fast, &in_eye(MotionMode::Rcm)), Verdict::Violation(_)));
        }
        let hold = in_eye(MotionMode::Hold);
        for cycle in 0..grace {
            assert!(!matches!(monitor.check(&fast, &hold), Verdict::Violation(_)), "tripped while braking, cycle {cycle}");
        }
        let tripped = (0..limits.safety.speed_cycles + 1).any(|_| matches!(monitor.check(&fast, &hold), Verdict::Violation(_)));
        assert!(tripped, "a slider still moving at 4x the hold limit after braking must trip");
    }

    /// Without a mode change the hold limit applies from the first cycle.
    #[test]
    fn a_hold_that_starts_moving_trips_after_the_persistence() {
        let limits = Limits::builtin();
        let mut monitor = SpeedMonitor::new(&limits, &RobotParams::builtin());
        let hold = in_eye(MotionMode::Hold);
        let still = slider_moving(0.0);
        for _ in 0..10 {
            monitor.check(&still, &hold);
        }
        let fast = slider_moving(4.0 * limits.speed.slider_insertion);
        let cycles = (1..=limits.safety.speed_cycles + 1).find(|_| matches!(monitor.check(&fast, &hold), Verdict::Violation(_)));
        assert_eq!(cycles, Some(limits.safety.speed_cycles));
    }
}

#[cfg(test)]
mod accel_tests {
    use super::*;

    fn accelerating(tip_accel: f64, motor_accel: f64) -> MotionEstimate {
        MotionEstimate { accels_valid: true, tip_accel, tip_accel_bound: tip_accel, max_motor_accel: motor_accel, ..Default::default() }
    }

    fn violated(v: Verdict) -> bool {
        matches!(v, Verdict::Violation(_))
    }

    /// Stopping into a hold decelerates the tip beyond `accel.translation` for a few cycles: not a
    /// trip; the same acceleration outside a stop trips, and a motor beyond its physical limit
    /// trips even while stopping.
    #[test]
    fn stopping_into_a_hold_is_bounded_by_the_motor_limit_only() {
        let limits = Limits::builtin();
        let robot = RobotParams::builtin();
        let mut monitor = AccelMonitor::new(&limits, &robot);
        let rcm = SafetyContext::new(MotionMode::Rcm, "test");
        let hold = SafetyContext::new(MotionMode::Hold, "test");
        let braking = accelerating(3.0 * limits.accel.translation, 0.5 * robot.motors.max_accel);
        monitor.check(&accelerating(0.0, 0.0), &rcm);
        for _ in 0..monitor.stopping_cycles {
            assert!(!violated(monitor.check(&braking, &hold)), "a hold's stop tripped SR-ACCEL");
        }
        assert!((0..=limits.safety.speed_cycles).any(|_| violated(monitor.check(&braking, &hold))), "a hold still accelerating after the stop must trip");

        let mut monitor = AccelMonitor::new(&limits, &robot);
        monitor.check(&accelerating(0.0, 0.0), &rcm);
        let runaway = accelerating(0.0, 3.0 * robot.motors.max_accel);
        assert!((0..=limits.safety.speed_cycles).any(|_| violated(monitor.check(&runaway, &hold))), "a motor over its physical limit must trip while stopping");
    }
}
