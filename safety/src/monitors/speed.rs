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
        }
    }

    pub fn reset(&mut self) {
        self.tip.reset();
        self.angular_count.reset();
        self.slider.reset();
        self.motors.reset();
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
        match context.granted_mode {
            MotionMode::Insertion => Some(self.slider_insertion),
            MotionMode::Retract => Some(self.retract),
            // Hold permits no motion; in the eye the slowest slider limit bounds any drift.
            MotionMode::Hold if context.in_eye => Some(self.slider_insertion),
            _ => None,
        }
    }

    pub fn check(&mut self, est: &MotionEstimate, context: &SafetyContext) -> Verdict {
        if !est.speeds_valid {
            return Verdict::Nominal;
        }
        let k = 1.0 + self.tolerance;
        let mut verdict = Verdict::Nominal;

        let tip_limit = self.tip_limit(context);
        verdict = verdict.worst(persist_check(&mut self.tip, est.tip_speed_bound, tip_limit, k, || {
            format!(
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
            format!("needle angular speed {:.2}°/s over the limit {:.2}°/s", est.angular_speed_bound.to_degrees(), angular.to_degrees())
        }));
        if let Some(slider_limit) = self.slider_limit(context) {
            let mode = context.granted_mode.name();
            verdict = verdict.worst(persist_check(&mut self.slider, est.slider_speed_bound, slider_limit, k, || {
                format!("slider speed {:.3} mm/s over the {mode} limit {:.3} mm/s", est.slider_speed * 1e3, slider_limit * 1e3)
            }));
        } else {
            self.slider.reset();
        }
        let motor = self.motor;
        verdict = verdict.worst(persist_check(&mut self.motors, est.max_motor_speed, motor, k, || {
            let i = argmax(&est.motor_speed_bound);
            format!(
                "motor {} speed {:.3} mm/s over the motor limit {:.3} mm/s",
                devices::kinematics::MOTOR_NAMES[i],
                est.motor_speed_bound[i] * 1e3,
                motor * 1e3
            )
        }));
        verdict
    }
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
        }
    }

    pub fn reset(&mut self) {
        self.tip_count.reset();
        self.angular_count.reset();
        self.motor_count.reset();
    }

    pub fn check(&mut self, est: &MotionEstimate) -> Verdict {
        if !est.accels_valid {
            return Verdict::Nominal;
        }
        let k = 1.0 + self.tolerance;
        let (tip, angular, motor) = (self.tip, self.angular, self.motor);
        let mut verdict = persist_check(&mut self.tip_count, est.tip_accel_bound, tip, k, || {
            format!("tip acceleration {:.2} mm/s² (raw {:.2}) over the limit {:.2} mm/s²", est.tip_accel_bound * 1e3, est.tip_accel * 1e3, tip * 1e3)
        });
        verdict = verdict.worst(persist_check(&mut self.angular_count, est.angular_accel_bound, angular, k, || {
            format!("needle angular acceleration {:.1}°/s² over the limit {:.1}°/s²", est.angular_accel_bound.to_degrees(), angular.to_degrees())
        }));
        verdict = verdict.worst(persist_check(&mut self.motor_count, est.max_motor_accel, motor, k, || {
            let i = argmax(&est.motor_accel_bound);
            format!(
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
fn persist_check(count: &mut Persistence, value: f64, limit: f64, k: f64, message: impl FnOnce() -> String) -> Verdict {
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
