//! The simulated robot: five piezo stick-slip motors, each under a low-level position PID at
//! `pid_rate_hz` (10 kHz, the thesis's FPGA loop), with speed and acceleration saturation,
//! stick-slip step granularity, end stops and 0.05 µm encoder quantisation (SPEC §2).
//!
//! Motors are not identical: each has a seeded velocity-gain mismatch (`pid.gain_spread`), so
//! unsynchronised joints show up as RCM deviation the way they do on hardware.
//!
//! The simulator advances only when [`SimRobot::advance`] is called, which is what makes the
//! lockstep runner deterministic; in real time a driver task calls it from the wall clock.

use crate::kinematics::MotorVector;
use crate::params::RobotParams;
use crate::robot::{DeviceError, MotorCommand, Robot, RobotState, RobotStatus};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Faults the simulated hardware can be told to show (SPEC §9). All off by default.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RobotFaults {
    /// Added to every encoder reading (m).
    pub encoder_bias: MotorVector,
    /// Encoder bias growing with time (m/s), from `drift_since`.
    pub encoder_drift: MotorVector,
    pub drift_since: f64,
    /// Encoders report a frozen value.
    pub encoder_freeze: [bool; 5],
    /// Gaussian encoder noise, standard deviation (m).
    pub encoder_noise: f64,
    /// Encoder packets report NaN (dropout) for these motors.
    pub encoder_dropout: [bool; 5],
    /// The carriage does not move: its drive steps on, the carriage stays (a mechanical stall).
    pub motor_stall: [bool; 5],
    /// Motor runs away at this velocity (m/s), ignoring its PID (0: off).
    pub motor_runaway: MotorVector,
    /// Motor moves opposite to its command.
    pub motor_sign_flip: [bool; 5],
}

/// One piezo motor's low-level loop state.
#[derive(Debug, Clone, Copy, PartialEq)]
struct MotorState {
    /// True carriage position (m).
    position: f64,
    velocity: f64,
    integral: f64,
    /// Continuous displacement not yet realised as a whole stick-slip step.
    pending: f64,
    /// Velocity-gain mismatch factor (≈ 1).
    gain: f64,
    frozen_reading: f64,
    /// Net travel the drive has issued (m): its step velocity integrated, as its step counter.
    issued: f64,
}

/// The simulated robot.
#[derive(Debug, Clone)]
pub struct SimRobot {
    params: RobotParams,
    motors: [MotorState; 5],
    setpoint: MotorVector,
    min: MotorVector,
    max: MotorVector,
    time: f64,
    seq: u64,
    /// PID substeps not yet run (fractional part of dt·rate).
    substep_carry: f64,
    pub faults: RobotFaults,
    noise_rng: ChaCha8Rng,
    stopped: bool,
    /// Setpoint interpolation (`pid.interpolate_setpoints`): the low-level loop moves its target
    /// from the previous setpoint to the new one over the interval between commands, as a
    /// position-and-speed command does on the thesis's controller. A late command does not stop
    /// the target at the old setpoint: it goes on at the ramp's speed for up to
    /// `pid.setpoint_extrapolation_s`, and the late setpoint is then reached at the usual pace.
    ramp_from: MotorVector,
    ramp_start: f64,
    ramp_duration: f64,
    last_command_time: Option<f64>,
    /// Time inside `advance`, per PID substep.
    clock: f64,
}

impl SimRobot {
    /// A robot at its home position; `seed` fixes the motor mismatch and encoder noise.
    pub fn new(params: RobotParams, seed: u64) -> Self {
        let home = params.home_motors();
        Self::at(params, home, seed)
    }

    /// A robot with its motors at `start`.
    pub fn at(params: RobotParams, start: MotorVector, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5349_4d52_4f42_4f54);
        let spread = params.pid.gain_spread;
        let motors = std::array::from_fn(|i| MotorState {
            position: start[i],
            velocity: 0.0,
            integral: 0.0,
            pending: 0.0,
            gain: 1.0 + if spread > 0.0 { rng.gen_range(-spread..=spread) } else { 0.0 },
            frozen_reading: start[i],
            issued: 0.0,
        });
        let (min, max) = (params.motor_min(), params.motor_max());
        Self {
            params,
            motors,
            setpoint: start,
            min,
            max,
            time: 0.0,
            seq: 0,
            substep_carry: 0.0,
            faults: RobotFaults::default(),
            noise_rng: rng,
            stopped: false,
            ramp_from: start,
            ramp_start: 0.0,
            ramp_duration: 0.0,
            last_command_time: None,
            clock: 0.0,
        }
    }

    pub fn params(&self) -> &RobotParams {
        &self.params
    }

    /// Simulated robot time (s).
    pub fn time(&self) -> f64 {
        self.time
    }

    /// True motor positions (ground truth; not available on hardware).
    pub fn true_positions(&self) -> MotorVector {
        MotorVector::from_fn(|i, _| self.motors[i].position)
    }

    /// Debug view of the PID state: (integral, velocity) per motor.
    pub fn pid_state(&self) -> [(f64, f64); 5] {
        std::array::from_fn(|i| (self.motors[i].integral, self.motors[i].velocity))
    }

    /// True motor velocities (ground truth).
    pub fn true_velocities(&self) -> MotorVector {
        MotorVector::from_fn(|i, _| self.motors[i].velocity)
    }

    pub fn setpoint(&self) -> MotorVector {
        self.setpoint
    }

    /// Advance the physics by `dt` seconds of PID substeps.
    pub fn advance(&mut self, dt: f64) {
        let rate = self.params.motors.pid_rate_hz;
        let exact = dt * rate + self.substep_carry;
        let steps = exact.floor();
        self.substep_carry = exact - steps;
        let h = 1.0 / rate;
        self.clock = self.time;
        for _ in 0..steps as u64 {
            self.clock += h;
            self.pid_substep(h);
        }
        self.time += dt;
    }

    /// The low-level loop's target at time `t`: on the ramp to the setpoint, past its end along
    /// the ramp's speed for at most `pid.setpoint_extrapolation_s`, then the setpoint.
    fn goal_at(&self, t: f64) -> MotorVector {
        let fraction = if self.ramp_duration > 0.0 { (t - self.ramp_start) / self.ramp_duration } else { 1.0 };
        // Within a part per million of the ramp's end counts as on time (substep rounding).
        if fraction <= 1.0 + 1e-6 {
            return self.ramp_from + (self.setpoint - self.ramp_from) * fraction.clamp(0.0, 1.0);
        }
        let late = (t - self.ramp_start - self.ramp_duration).min(self.params.pid.setpoint_extrapolation_s).max(0.0);
        self.setpoint + (self.setpoint - self.ramp_from) * (late / self.ramp_duration)
    }

    fn pid_substep(&mut self, h: f64) {
        let (kp, ki, kd) = (self.params.pid.kp, self.params.pid.ki, self.params.pid.kd);
        let (vmax, amax) = (self.params.motors.max_speed, self.params.motors.max_accel);
        let step = self.params.pid.stick_slip_step;
        let goal = self.goal_at(self.clock);
        for i in 0..5 {
            let target = goal[i].clamp(self.min[i], self.max[i]);
            // The low-level loop closes on the encoder, as on hardware: encoder faults move the
            // real carriage (a bias shifts it, a frozen reading makes the PID drive on).
            let sensed = self.sense(i);
            let m = &mut self.motors[i];
            let mut demand = if sensed.is_finite() {
                let error = target - sensed;
                // PI on position error gives a velocity demand; conditional integration (anti-windup).
                let d = kp * error + ki * m.integral - kd * m.velocity;
                if d.abs() < vmax {
                    m.integral += error * h;
                }
                d * m.gain
            } else {
                // A dropped-out encoder faults the axis: the controller stops it.
                0.0
            };
            if self.faults.motor_sign_flip[i] {
                demand = -demand;
            }
            if self.faults.motor_runaway[i] != 0.0 {
                demand = self.faults.motor_runaway[i];
            }
            if self.stopped {
                demand = 0.0;
            }
            let demand = demand.clamp(-vmax, vmax);
            let dv = (demand - m.velocity).clamp(-amax * h, amax * h);
            m.velocity += dv;
            m.issued += m.velocity * h;
            if self.faults.motor_stall[i] {
                // The drive steps, the carriage slips in place.
                m.pending = 0.0;
                continue;
            }
            // Stick-slip: displacement happens in whole steps of the piezo.
            m.pending += m.velocity * h;
            let moved = if step > 0.0 { (m.pending / step).trunc() * step } else { m.pending };
            m.pending -= moved;
            m.position += moved;
            // End stops.
            if m.position < self.min[i] {
                m.position = self.min[i];
                m.velocity = m.velocity.max(0.0);
            } else if m.position > self.max[i] {
                m.position = self.max[i];
                m.velocity = m.velocity.min(0.0);
            }
        }
    }

    /// The encoder value of motor `i` as the hardware measures it (with encoder faults), before
    /// quantisation; NaN on dropout, the last value when frozen.
    fn sense(&mut self, i: usize) -> f64 {
        let f = &self.faults;
        if f.encoder_dropout[i] {
            return f64::NAN;
        }
        if f.encoder_freeze[i] {
            return self.motors[i].frozen_reading;
        }
        let mut value = self.motors[i].position + f.encoder_bias[i];
        if self.time > f.drift_since {
            value += f.encoder_drift[i] * (self.time - f.drift_since);
        }
        value
    }

    /// What the encoders read now (quantised, with any injected encoder faults).
    pub fn encoder_reading(&mut self) -> MotorVector {
        let res = self.params.motors.encoder_resolution;
        let mut out = MotorVector::zeros();
        for i in 0..5 {
            let frozen = self.faults.encoder_freeze[i];
            let mut value = self.sense(i);
            if self.faults.encoder_noise > 0.0 && !frozen {
                let n: f64 = StandardNormal.sample(&mut self.noise_rng);
                value += n * self.faults.encoder_noise;
            }
            let reading = if frozen { value } else { (value / res).round() * res };
            if !frozen && reading.is_finite() {
                self.motors[i].frozen_reading = reading;
            }
            out[i] = reading;
        }
        out
    }

    /// The next state packet.
    pub fn sample_state(&mut self) -> RobotState {
        self.seq += 1;
        let encoders = self.encoder_reading();
        let drive_travel = MotorVector::from_fn(|i, _| self.motors[i].issued);
        RobotState {
            seq: self.seq,
            time: self.time,
            encoders,
            status: if self.stopped { RobotStatus::Stopped } else { RobotStatus::Ok },
            drive_travel: Some(drive_travel),
        }
    }

    /// Accept new setpoints (non-finite setpoints are rejected, as a real controller would).
    pub fn apply_command(&mut self, command: &MotorCommand) -> Result<(), DeviceError> {
        if !command.setpoint.iter().all(|x| x.is_finite()) {
            return Err(DeviceError::Rejected("non-finite setpoint".into()));
        }
        if self.params.pid.interpolate_setpoints {
            let interval = self.last_command_time.map(|t| self.time - t).unwrap_or(0.0).clamp(0.0, 0.1);
            // Start the new ramp from where the old one (or its extrapolation) had got to.
            self.ramp_from = self.goal_at(self.time);
            // A late command is reached at the usual pace: the target went on meanwhile.
            if !(self.ramp_duration > 0.0 && self.params.pid.setpoint_extrapolation_s > 0.0 && interval > 1.5 * self.ramp_duration) {
                self.ramp_duration = interval;
            }
            self.ramp_start = self.time;
        }
        self.last_command_time = Some(self.time);
        self.setpoint = command.setpoint;
        Ok(())
    }

    /// Freeze the setpoint at the current true position.
    pub fn halt(&mut self) {
        self.setpoint = self.true_positions();
        self.ramp_from = self.setpoint;
        self.ramp_duration = 0.0;
    }

    /// Release a previous [`Robot::stop`].
    pub fn release(&mut self) {
        self.stopped = false;
    }
}

impl Robot for SimRobot {
    async fn read_state(&mut self) -> Result<RobotState, DeviceError> {
        Ok(self.sample_state())
    }

    async fn send_command(&mut self, command: &MotorCommand) -> Result<(), DeviceError> {
        self.apply_command(command)
    }

    async fn stop(&mut self) -> Result<(), DeviceError> {
        self.halt();
        self.stopped = true;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::{poll_ready, MotionMode};

    fn command(setpoint: MotorVector) -> MotorCommand {
        MotorCommand { seq: 1, time: 0.0, setpoint, mode: MotionMode::Free }
    }

    /// The low-level loop expects the smooth setpoints the controller produces: a small step
    /// settles to the encoder resolution, and a 5 mm/s ramp is tracked with a bounded lag.
    #[test]
    fn motor_settles_on_small_steps_and_tracks_ramps() {
        let mut robot = SimRobot::new(RobotParams::builtin(), 1);
        let home = robot.params().home_motors();
        let target = home + MotorVector::repeat(10e-6);
        poll_ready(robot.send_command(&command(target))).unwrap().unwrap();
        for _ in 0..500 {
            robot.advance(1e-3);
        }
        let err = (robot.true_positions() - target).amax();
        assert!(err < 0.1e-6, "step error {err}");
        let mut worst_lag: f64 = 0.0;
        for k in 1..=500 {
            let sp = target + MotorVector::repeat(5e-3 * k as f64 * 1e-3);
            robot.apply_command(&command(sp)).unwrap();
            robot.advance(1e-3);
            // After the 25 ms the acceleration limit needs to reach 5 mm/s, the lag stays bounded.
            if k > 100 {
                worst_lag = worst_lag.max((sp - robot.true_positions()).amax());
            }
        }
        assert!(worst_lag < 40e-6, "ramp lag {worst_lag}");
        // Integral action pulls the steady lag below the proportional-only lag v/kp.
        let final_lag = (target + MotorVector::repeat(5e-3 * 0.5) - robot.true_positions()).amax();
        assert!(final_lag < 5e-3 / robot.params().pid.kp, "final lag {final_lag}");
    }

    /// Peak |acceleration| (1 ms finite differences of the true velocity) of a 2 mm/s ramp
    /// commanded every millisecond, with the commands from `late_from` to `late_to` (ms) missing
    /// (a stalled sender).
    fn ramp_with_missing_commands(extrapolation_s: f64, late_from: usize, late_to: usize) -> f64 {
        let mut params = RobotParams::builtin();
        params.pid.setpoint_extrapolation_s = extrapolation_s;
        let mut robot = SimRobot::new(params, 5);
        let home = robot.params().home_motors();
        let speed = 2e-3;
        let (mut peak, mut last_v) = (0.0_f64, 0.0_f64);
        for k in 1..=400 {
            if !(late_from..late_to).contains(&k) {
                robot.apply_command(&command(home + MotorVector::repeat(speed * k as f64 * 1e-3))).unwrap();
            }
            robot.advance(1e-3);
            let v = robot.true_velocities()[0];
            if k > 150 {
                peak = peak.max((v - last_v).abs() / 1e-3);
            }
            last_v = v;
        }
        peak
    }

    /// A command a few milliseconds late does not make the target stop at the old setpoint
    /// (the motors would brake and then jump): it goes on at the ramp's speed, and the late
    /// setpoint is met without a jolt. Past the extrapolation time the target holds.
    #[test]
    fn a_late_command_is_bridged_at_the_ramp_speed_then_the_target_holds() {
        let steady = ramp_with_missing_commands(0.016, 0, 0);
        let bridged = ramp_with_missing_commands(0.016, 200, 210);
        let braked = ramp_with_missing_commands(0.0, 200, 210);
        assert!(braked > 10.0 * steady.max(1e-3), "no braking without extrapolation? {braked} vs {steady}");
        assert!(bridged < 0.2 * braked, "extrapolation should bridge a 10 ms gap: {bridged} vs {braked} m/s^2");
        // A silence of 200 ms: the target stops 16 ms of ramp past the last setpoint.
        let mut params = RobotParams::builtin();
        params.pid.setpoint_extrapolation_s = 0.016;
        let mut robot = SimRobot::new(params, 6);
        let home = robot.params().home_motors();
        let mut last = home;
        for k in 1..=200 {
            last = home + MotorVector::repeat(2e-3 * k as f64 * 1e-3);
            robot.apply_command(&command(last)).unwrap();
            robot.advance(1e-3);
        }
        for _ in 0..200 {
            robot.advance(1e-3);
        }
        let target_past = robot.goal_at(robot.time())[0] - last[0];
        assert!((target_past - 2e-3 * 0.016).abs() < 1e-9, "target {target_past} m past the last setpoint, expected 32 um");
        // The motors follow it (the PI loop's slow pole, ~0.2 s, is still settling).
        let past = robot.true_positions()[0] - last[0];
        assert!((past - target_past).abs() < 3e-6, "motors {past} m past the last setpoint");
    }

    #[test]
    fn speed_and_acceleration_saturate() {
        let params = RobotParams::builtin();
        let (vmax, amax) = (params.motors.max_speed, params.motors.max_accel);
        let mut robot = SimRobot::new(params, 2);
        let target = robot.params().home_motors() + MotorVector::repeat(0.01);
        robot.apply_command(&command(target)).unwrap();
        let mut last_v = MotorVector::zeros();
        for _ in 0..1000 {
            robot.advance(1e-4);
            let v = robot.true_velocities();
            assert!(v.amax() <= vmax * (1.0 + 1e-12));
            assert!((v - last_v).amax() <= amax * 1e-4 * (1.0 + 1e-9));
            last_v = v;
        }
    }

    #[test]
    fn encoders_are_quantised_and_end_stops_hold() {
        let params = RobotParams::builtin();
        let res = params.motors.encoder_resolution;
        let max = params.motor_max();
        let mut robot = SimRobot::new(params, 3);
        robot.apply_command(&command(MotorVector::repeat(1.0))).unwrap();
        for _ in 0..20_000 {
            robot.advance(1e-3);
        }
        let state = poll_ready(robot.read_state()).unwrap().unwrap();
        for i in 0..5 {
            assert!(robot.true_positions()[i] <= max[i]);
            let q = state.encoders[i] / res;
            assert!((q - q.round()).abs() < 1e-6);
        }
        assert!((robot.true_positions() - max).amax() < 1e-12);
    }

    #[test]
    fn nan_command_is_rejected() {
        let mut robot = SimRobot::new(RobotParams::builtin(), 4);
        let mut sp = robot.setpoint();
        sp[0] = f64::NAN;
        assert!(robot.apply_command(&command(sp)).is_err());
    }

    /// The drives' reported travel follows the carriages within a stick-slip step; a stalled
    /// carriage stays where it is while its drive steps on (and its encoder stands still).
    #[test]
    fn drive_travel_follows_the_carriage_and_steps_on_under_a_stall() {
        let mut robot = SimRobot::new(RobotParams::builtin(), 6);
        let step = robot.params().pid.stick_slip_step;
        let origin = robot.true_positions();
        let start = robot.sample_state().drive_travel.expect("the simulator reports its drives");
        robot.faults.motor_stall[1] = true;
        let target = origin + MotorVector::repeat(20e-6);
        robot.apply_command(&command(target)).unwrap();
        let before = robot.sample_state();
        for _ in 0..500 {
            robot.advance(1e-3);
        }
        let after = robot.sample_state();
        let drive = after.drive_travel.expect("drive travel") - start;
        let moved = robot.true_positions() - origin;
        for i in [0, 2, 3, 4] {
            assert!((drive[i] - moved[i]).abs() <= step * (1.0 + 1e-9), "motor {i}: drive {} vs moved {}", drive[i], moved[i]);
            assert!((moved[i] - 20e-6).abs() < 0.1e-6, "motor {i} moved {}", moved[i]);
        }
        assert_eq!(moved[1], 0.0, "the stalled carriage moved");
        assert_eq!(after.encoders[1], before.encoders[1], "the stalled carriage's encoder changed");
        assert!(drive[1] > 20e-6, "the stalled drive issued only {} m", drive[1]);
    }
}
