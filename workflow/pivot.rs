//! The thesis's RCM pivot experiment (Fig. 2.7) in simulation: register the RCM at fraction λ
//! along the needle, pivot by ±angle/2 about it at a set angular speed on the simulated motors,
//! and measure the RCM deviation d_rcm (Eq. 2.12) from the encoders every millisecond.

use crate::control_core::control::{ControlInput, Controller, ControllerConfig};
use devices::{MotionMode, MotorVector, RobotGeometry, RobotParams, SimRobot};
use safety::Limits;
use serde::Serialize;

/// What to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PivotSettings {
    /// RCM position along the needle: 1 = at the tip.
    pub lambda: f64,
    /// Total pivot angle (deg): the needle swings from 0 to +angle/2, to −angle/2, and back to 0.
    pub angle_deg: f64,
    /// Angular speed (deg/s).
    pub speed_deg_s: f64,
    /// Control-loop rate (Hz); the thesis ran 1/15 ms.
    pub rate_hz: f64,
    pub seed: u64,
}

/// One millisecond sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PivotSample {
    pub t_s: f64,
    pub angle_deg: f64,
    pub d_rcm_um: f64,
    pub lambda: f64,
}

/// The experiment's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PivotReport {
    pub lambda: f64,
    pub angle_deg: f64,
    pub speed_deg_s: f64,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub max_d_rcm_um: f64,
    pub mean_d_rcm_um: f64,
    pub p95_d_rcm_um: f64,
    /// Largest pivot angle actually reached either side (deg).
    pub reached_deg: [f64; 2],
    #[serde(skip)]
    pub samples: Vec<PivotSample>,
}

#[derive(Debug, thiserror::Error)]
pub enum PivotError {
    #[error("lambda = {0}: must be in [0.3, 1.0]")]
    Lambda(f64),
    #[error("angle = {0} deg: must be in (0, 40]")]
    Angle(f64),
    #[error("speed = {speed} deg/s: must be in [{min:.4}, 30] (the pivot of {angle} deg must end within {MAX_PIVOT_S} s of simulated time)")]
    Speed { speed: f64, min: f64, angle: f64 },
    #[error("rate = {0} Hz: must be in [50, 2000]")]
    Rate(f64),
    #[error("the pivot start pose is unreachable: {0}")]
    Start(#[from] devices::IkError),
    #[error("the pivot stalled at {angle_deg:.2} deg (target {target_deg:.2} deg): motor travel or RCM step rejected")]
    Stalled { angle_deg: f64, target_deg: f64 },
}

/// The longest pivot experiment accepted (simulated s).
pub const MAX_PIVOT_S: f64 = 600.0;

/// Needle angle about R.y relative to straight down (deg), from the needle axis.
fn pivot_angle_deg(axis: &nalgebra::Vector3<f64>) -> f64 {
    (-axis.x).atan2(-axis.z).to_degrees()
}

/// The settings' ranges: λ in [0.3, 1], the angle in (0, 40]°, the speed from what the sample
/// buffer's bound allows to 30°/s, the control rate in [50, 2000] Hz.
fn validate(settings: &PivotSettings) -> Result<(), PivotError> {
    if !(0.3..=1.0).contains(&settings.lambda) {
        return Err(PivotError::Lambda(settings.lambda));
    }
    if !(settings.angle_deg > 0.0 && settings.angle_deg <= 40.0) {
        return Err(PivotError::Angle(settings.angle_deg));
    }
    // The sample buffer holds 4 × angle / speed + 10 s at one sample per millisecond (the three
    // legs sweep 2 × angle, with ramps); bounded so that it stays finite.
    let min_speed = 4.0 * settings.angle_deg / (MAX_PIVOT_S - 10.0);
    if !(settings.speed_deg_s >= min_speed && settings.speed_deg_s <= 30.0) {
        return Err(PivotError::Speed { speed: settings.speed_deg_s, min: min_speed, angle: settings.angle_deg });
    }
    if !(50.0..=2000.0).contains(&settings.rate_hz) {
        return Err(PivotError::Rate(settings.rate_hz));
    }
    Ok(())
}

/// One sample of the measured pose at `encoders` against the RCM point `rcm`.
fn sample(geometry: &RobotGeometry, encoders: &MotorVector, rcm: &nalgebra::Vector3<f64>, time: f64) -> PivotSample {
    let pose = geometry.forward(encoders);
    PivotSample {
        t_s: time,
        angle_deg: pivot_angle_deg(&pose.axis),
        d_rcm_um: crate::control_core::control::rcm_deviation(&pose.tip, &pose.base, rcm) * 1e6,
        lambda: crate::control_core::control::rcm_fraction(&pose.base, rcm, geometry.needle_length),
    }
}

/// Run the experiment.
pub fn run_pivot(settings: &PivotSettings, robot_params: &RobotParams, limits: &Limits) -> Result<PivotReport, PivotError> {
    validate(settings)?;
    let geometry = RobotGeometry::from_params(robot_params);
    let mut limits = limits.clone();
    limits.control.rate_hz = settings.rate_hz;
    limits.speed.rotation_deg_s = settings.speed_deg_s;
    let mut config = ControllerConfig::from_limits(&limits);
    config.bound_pivot_tip_speed = false;
    let period = config.period;

    // Start straight down, the slider half out, so both pivot directions have travel.
    let slider_mid = 0.5 * (robot_params.motors.slider_min + robot_params.motors.slider_max);
    let start = MotorVector::new(0.0, 0.0, 0.0, 0.0, slider_mid);
    let start_pose = geometry.forward(&start);
    geometry.inverse(&start_pose.tip, &start_pose.axis)?;
    let mut robot = SimRobot::at(robot_params.clone(), start, settings.seed);
    let mut controller = Controller::new(geometry, config, start);
    let rcm = controller.register_rcm_at_fraction(settings.lambda);
    controller.set_mode(MotionMode::Rcm);

    let half = settings.angle_deg / 2.0;
    let legs = [half, -half, 0.0];
    let omega_max = settings.speed_deg_s.to_radians();
    let alpha = limits.rotation_accel();
    let mut samples = Vec::with_capacity(((4.0 * settings.angle_deg / settings.speed_deg_s + 10.0) * 1000.0) as usize);
    let mut reached = [0.0f64, 0.0f64];
    let mut time = 0.0;
    let substeps = ((period / 1e-3).round() as usize).max(1);
    let sub_dt = period / substeps as f64;
    let mut leg = 0;
    let mut stalled_cycles = 0;
    while leg < legs.len() {
        let state = robot.sample_state();
        let angle = pivot_angle_deg(&geometry.forward(&controller.reference()).axis);
        let remaining = legs[leg] - angle;
        // Decelerate so the rate limiter can stop on the target: ω ≤ √(2·α·remaining).
        let brake = (2.0 * alpha * remaining.abs().to_radians()).sqrt();
        let omega = omega_max.min(brake).max(1e-4) * remaining.signum();
        let done = remaining.abs() < 0.01;
        let input = ControlInput { m: [0.0, 0.0, 0.0, 0.0, if done { 0.0 } else { omega }], slider_speed: 0.0 };
        let (command, telemetry) = controller.cycle(time, &state, &input);
        if telemetry.unreachable {
            stalled_cycles += 1;
            if stalled_cycles > 100 {
                return Err(PivotError::Stalled { angle_deg: angle, target_deg: legs[leg] });
            }
        }
        robot.apply_command(&command).ok();
        for _ in 0..substeps {
            robot.advance(sub_dt);
            time += sub_dt;
            samples.push(sample(&geometry, &robot.encoder_reading(), &rcm, time));
        }
        reached[0] = reached[0].max(angle);
        reached[1] = reached[1].min(angle);
        if done {
            leg += 1;
        }
    }
    // Let the motors settle for 0.2 s after the last leg.
    for _ in 0..((0.2 / period) as usize) {
        let state = robot.sample_state();
        let (command, _) = controller.cycle(time, &state, &ControlInput::default());
        robot.apply_command(&command).ok();
        for _ in 0..substeps {
            robot.advance(sub_dt);
            time += sub_dt;
            samples.push(sample(&geometry, &robot.encoder_reading(), &rcm, time));
        }
    }
    let mut d: Vec<f64> = samples.iter().map(|s| s.d_rcm_um).collect();
    d.sort_by(f64::total_cmp);
    let n = d.len().max(1);
    let max = d.last().copied().unwrap_or(0.0);
    let mean = d.iter().sum::<f64>() / n as f64;
    let p95 = perception::stats::quantile_sorted(&d, 0.95).unwrap_or(0.0);
    Ok(PivotReport {
        lambda: settings.lambda,
        angle_deg: settings.angle_deg,
        speed_deg_s: settings.speed_deg_s,
        rate_hz: settings.rate_hz,
        duration_s: time,
        max_d_rcm_um: max,
        mean_d_rcm_um: mean,
        p95_d_rcm_um: p95,
        reached_deg: reached,
        samples,
    })
}

/// Write the time series as CSV.
pub fn write_csv(report: &PivotReport, path: &std::path::Path) -> std::io::Result<()> {
    use std::io::Write;
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(w, "t_s,angle_deg,d_rcm_um,lambda")?;
    for s in &report.samples {
        writeln!(w, "{:.4},{:.5},{:.4},{:.5}", s.t_s, s.angle_deg, s.d_rcm_um, s.lambda)?;
    }
    w.flush()
}
