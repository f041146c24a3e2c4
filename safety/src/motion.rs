//! Kinematic quantities the watchdog derives from the raw encoder stream: needle pose by forward
//! kinematics, windowed finite-difference speeds and accelerations with an encoder-quantisation
//! deadband, and a time-stamped history of tip and slider to match OCT acquisition times.
//!
//! Why a deadband: at 1 kHz a single 0.05 µm encoder count is 50 µm/s on one motor, and the
//! lever of the parallel units multiplies it at the tip. Each reading is wrong by at most one
//! count `e`, so a difference over a window `T` is wrong by at most `2·e·G/T` (G = the sum of
//! the Jacobian column norms for the tip). Subtracting that bound gives a *lower bound* of the
//! true speed; a limit checked against it can never trip on quantisation alone.

use devices::kinematics::{MotorVector, RobotGeometry, SLIDER};
use nalgebra::Vector3;

/// A fixed-capacity ring buffer, allocated once; `push` overwrites the oldest entry.
#[derive(Debug, Clone)]
pub struct Ring<T: Copy> {
    items: Vec<T>,
    capacity: usize,
    head: usize,
    len: usize,
}

impl<T: Copy> Ring<T> {
    pub fn with_capacity(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self { items: Vec::with_capacity(capacity), capacity, head: 0, len: 0 }
    }

    pub fn push(&mut self, item: T) {
        if self.items.len() < self.capacity {
            self.items.push(item);
        } else {
            self.items[self.head] = item;
        }
        self.head = (self.head + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The entry `age` pushes ago (0 = newest).
    pub fn back(&self, age: usize) -> Option<T> {
        if age >= self.len {
            return None;
        }
        let index = (self.head + self.capacity - 1 - age) % self.capacity;
        self.items.get(index).copied()
    }

    pub fn clear(&mut self) {
        self.items.clear();
        self.head = 0;
        self.len = 0;
    }
}

/// One encoder sample with its forward kinematics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KinematicSample {
    pub time: f64,
    pub motors: MotorVector,
    pub tip: Vector3<f64>,
    pub base: Vector3<f64>,
    pub axis: Vector3<f64>,
    /// Σ‖J_tip column‖: how far the tip can move per metre of encoder error on every motor.
    pub tip_lever: f64,
}

impl KinematicSample {
    pub fn new(geometry: &RobotGeometry, time: f64, motors: MotorVector) -> Self {
        let pose = geometry.forward(&motors);
        let jacobian = geometry.jacobian_tip(&motors);
        let tip_lever = jacobian.column_iter().map(|c| c.norm()).sum();
        Self { time, motors, tip: pose.tip, base: pose.base, axis: pose.axis, tip_lever }
    }
}

/// Windowed velocities at one sample, time-stamped at the window's midpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
struct VelocitySample {
    time: f64,
    motor: MotorVector,
    tip: Vector3<f64>,
    /// Small-angle angular velocity vector (rad/s): axis_old × axis_new / T.
    angular: Vector3<f64>,
}

/// Speeds and accelerations of one cycle. The `*_bound` values are conservative lower bounds
/// (raw estimate minus the quantisation deadband, floored at 0); the monitors compare those with
/// the limits. The raw values are for recording.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotionEstimate {
    /// Whether enough samples exist for speeds.
    pub speeds_valid: bool,
    /// Whether enough samples exist for accelerations.
    pub accels_valid: bool,
    pub tip_speed: f64,
    pub tip_speed_bound: f64,
    pub angular_speed: f64,
    pub angular_speed_bound: f64,
    /// Signed slider speed (m/s; positive = advancing).
    pub slider_speed: f64,
    /// Lower bound of |slider speed|.
    pub slider_speed_bound: f64,
    /// Per motor |speed| lower bounds.
    pub motor_speed_bound: [f64; 5],
    pub max_motor_speed: f64,
    pub tip_accel: f64,
    pub tip_accel_bound: f64,
    pub angular_accel: f64,
    pub angular_accel_bound: f64,
    pub motor_accel_bound: [f64; 5],
    pub max_motor_accel: f64,
}

/// Windowed finite differences of the encoder stream.
#[derive(Debug, Clone)]
pub struct MotionTracker {
    samples: Ring<KinematicSample>,
    velocities: Ring<(VelocitySample, f64, f64, f64)>,
    speed_window_samples: usize,
    accel_window_samples: usize,
    /// Per-reading encoder error bound (one count).
    encoder_error: f64,
    /// Per-reading needle-axis angle error bound (rad).
    angle_error: f64,
    estimate: MotionEstimate,
}

impl MotionTracker {
    /// `speed_window` and `accel_window` in seconds, converted to samples at `rate_hz`.
    pub fn new(geometry: &RobotGeometry, encoder_error: f64, rate_hz: f64, speed_window: f64, accel_window: f64) -> Self {
        let speed_window_samples = ((speed_window * rate_hz).round() as usize).max(1);
        let accel_window_samples = ((accel_window * rate_hz).round() as usize).max(1);
        // θA = atan((a2 − a1)/d_A): one count on each motor moves it by ≤ 2e/d_A, likewise θB.
        let angle_error = 2.0 * encoder_error / geometry.d_a + 2.0 * encoder_error / geometry.d_b;
        Self {
            samples: Ring::with_capacity(speed_window_samples + 1),
            velocities: Ring::with_capacity(accel_window_samples + 1),
            speed_window_samples,
            accel_window_samples,
            encoder_error,
            angle_error,
            estimate: MotionEstimate::default(),
        }
    }

    pub fn reset(&mut self) {
        self.samples.clear();
        self.velocities.clear();
        self.estimate = MotionEstimate::default();
    }

    pub fn estimate(&self) -> &MotionEstimate {
        &self.estimate
    }

    pub fn latest(&self) -> Option<KinematicSample> {
        self.samples.back(0)
    }

    /// Add a new (finite) sample and update the estimate.
    pub fn push(&mut self, sample: KinematicSample) -> &MotionEstimate {
        self.samples.push(sample);
        let mut est = MotionEstimate::default();
        let Some(old) = self.samples.back(self.speed_window_samples) else {
            self.estimate = est;
            return &self.estimate;
        };
        let span = sample.time - old.time;
        if !(span > 0.0 && span.is_finite()) {
            self.estimate = est;
            return &self.estimate;
        }
        let e = self.encoder_error;
        let motor_velocity = (sample.motors - old.motors) / span;
        let tip_velocity = (sample.tip - old.tip) / span;
        let cross = old.axis.cross(&sample.axis);
        let angle = cross.norm().atan2(old.axis.dot(&sample.axis));
        let angular_velocity = if cross.norm() > 0.0 { cross.normalize() * (angle / span) } else { Vector3::zeros() };

        let motor_deadband = 2.0 * e / span;
        let tip_deadband = e * (sample.tip_lever + old.tip_lever) / span;
        let angle_deadband = 2.0 * self.angle_error / span;
        est.speeds_valid = true;
        est.tip_speed = tip_velocity.norm();
        est.tip_speed_bound = (est.tip_speed - tip_deadband).max(0.0);
        est.angular_speed = angle / span;
        est.angular_speed_bound = (est.angular_speed - angle_deadband).max(0.0);
        est.slider_speed = motor_velocity[SLIDER];
        for i in 0..5 {
            est.motor_speed_bound[i] = (motor_velocity[i].abs() - motor_deadband).max(0.0);
        }
        est.slider_speed_bound = est.motor_speed_bound[SLIDER];
        est.max_motor_speed = est.motor_speed_bound.iter().copied().fold(0.0, f64::max);

        let velocity = VelocitySample { time: 0.5 * (sample.time + old.time), motor: motor_velocity, tip: tip_velocity, angular: angular_velocity };
        self.velocities.push((velocity, motor_deadband, tip_deadband, angle_deadband));
        if let Some((v_old, motor_db_old, tip_db_old, angle_db_old)) = self.velocities.back(self.accel_window_samples) {
            let accel_span = velocity.time - v_old.time;
            if accel_span > 0.0 && accel_span.is_finite() {
                est.accels_valid = true;
                let tip_accel = (velocity.tip - v_old.tip) / accel_span;
                est.tip_accel = tip_accel.norm();
                est.tip_accel_bound = (est.tip_accel - (tip_deadband + tip_db_old) / accel_span).max(0.0);
                let angular_accel = (velocity.angular - v_old.angular) / accel_span;
                est.angular_accel = angular_accel.norm();
                est.angular_accel_bound = (est.angular_accel - (angle_deadband + angle_db_old) / accel_span).max(0.0);
                let motor_accel = (velocity.motor - v_old.motor) / accel_span;
                for i in 0..5 {
                    est.motor_accel_bound[i] = (motor_accel[i].abs() - (motor_deadband + motor_db_old) / accel_span).max(0.0);
                }
                est.max_motor_accel = est.motor_accel_bound.iter().copied().fold(0.0, f64::max);
            }
        }
        self.estimate = est;
        &self.estimate
    }
}

/// A point of the kinematic history: enough to place an OCT acquisition in robot terms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HistoryPoint {
    pub time: f64,
    pub tip: Vector3<f64>,
    pub slider: f64,
}

/// Time-ordered tip/slider history over the last few seconds (preallocated ring).
#[derive(Debug, Clone)]
pub struct KinematicHistory {
    ring: Ring<HistoryPoint>,
}

impl KinematicHistory {
    pub fn new(seconds: f64, rate_hz: f64) -> Self {
        let capacity = ((seconds * rate_hz).ceil() as usize).saturating_add(2);
        Self { ring: Ring::with_capacity(capacity) }
    }

    pub fn push(&mut self, point: HistoryPoint) {
        self.ring.push(point);
    }

    pub fn clear(&mut self) {
        self.ring.clear();
    }

    /// Tip and slider at `time`, linearly interpolated between the bracketing samples; `None`
    /// when `time` is older than the history or newer than its last sample by more than
    /// `max_extrapolation` (then the newest sample is used).
    pub fn at(&self, time: f64, max_extrapolation: f64) -> Option<HistoryPoint> {
        let newest = self.ring.back(0)?;
        if time >= newest.time {
            return (time - newest.time <= max_extrapolation).then_some(newest);
        }
        // Binary search over ages: find the youngest sample with time <= t.
        let (mut lo, mut hi) = (0usize, self.ring.len() - 1);
        let oldest = self.ring.back(hi)?;
        if time < oldest.time {
            return None;
        }
        // Invariant: back(lo).time > time >= back(hi).time.
        while hi - lo > 1 {
            let mid = (lo + hi) / 2;
            let point = self.ring.back(mid)?;
            if point.time > time {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let after = self.ring.back(lo)?;
        let before = self.ring.back(hi)?;
        let span = after.time - before.time;
        let w = if span > 0.0 { (time - before.time) / span } else { 0.0 };
        Some(HistoryPoint { time, tip: before.tip + (after.tip - before.tip) * w, slider: before.slider + (after.slider - before.slider) * w })
    }
}

/// Distance from `point` to the needle segment base→tip. This is d_rcm of Eq. 2.12 with the
/// RCM point on the needle, `p_rcm`, taken as the nearest needle point to `x_rcm`; inside the
/// segment it equals the cross-product-area form of Eq. 2.9,
/// `‖(x_rcm − x_tip) × (x_rcm − x_base)‖ / ‖x_tip − x_base‖`. Beyond either end the distance to
/// that end is used, so a needle withdrawn out of the trocar reads as a large deviation.
pub fn distance_to_segment(point: &Vector3<f64>, base: &Vector3<f64>, tip: &Vector3<f64>) -> f64 {
    let d = tip - base;
    let length_sq = d.norm_squared();
    if length_sq <= 0.0 {
        return (point - base).norm();
    }
    let t = ((point - base).dot(&d) / length_sq).clamp(0.0, 1.0);
    (point - (base + d * t)).norm()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ring_overwrites_oldest() {
        let mut r = Ring::with_capacity(3);
        for i in 0..5 {
            r.push(i);
        }
        assert_eq!(r.len(), 3);
        assert_eq!(r.back(0), Some(4));
        assert_eq!(r.back(2), Some(2));
        assert_eq!(r.back(3), None);
    }

    #[test]
    fn segment_distance_matches_eq_2_9_inside_the_segment() {
        let base = Vector3::new(0.0, 0.0, 0.0);
        let tip = Vector3::new(0.0, 0.0, -0.03);
        let x = Vector3::new(0.0003, 0.0004, -0.01);
        let eq_2_9 = (x - tip).cross(&(x - base)).norm() / (tip - base).norm();
        assert!((distance_to_segment(&x, &base, &tip) - eq_2_9).abs() < 1e-15);
        assert!((eq_2_9 - 0.0005).abs() < 1e-15);
        // Beyond the tip: distance to the tip.
        let beyond = Vector3::new(0.0, 0.0, -0.031);
        assert!((distance_to_segment(&beyond, &base, &tip) - 0.001).abs() < 1e-15);
    }

    #[test]
    fn history_interpolates() {
        let mut h = KinematicHistory::new(1.0, 10.0);
        for i in 0..20 {
            let t = i as f64 * 0.1;
            h.push(HistoryPoint { time: t, tip: Vector3::new(t, 0.0, 0.0), slider: 2.0 * t });
        }
        let p = h.at(1.55, 0.0).expect("inside history");
        assert!((p.tip.x - 1.55).abs() < 1e-12 && (p.slider - 3.1).abs() < 1e-12);
        assert!(h.at(0.2, 0.0).is_none(), "older than the ring");
        assert!(h.at(2.0, 0.05).is_none());
        assert!(h.at(1.92, 0.05).is_some());
    }
}
