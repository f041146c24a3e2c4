//! `subretinal bench`: measurements that belong in BENCHMARKS.md rather than in tests.
//!
//! - `rcm`: the distribution of one Algorithm 1 step's run time along a pivot.
//! - `realtime`: the 1 kHz control thread against the wall clock for N seconds: wake-up latency,
//!   missed deadlines and heap allocations inside the loop; with `--with-load`, OCT volumes
//!   rendered and localized beside it in the real-time layout's background.

use crate::alloc_count::thread_allocations;
use crate::control_core::control::{ControlInput, ControlTelemetry, Controller, ControllerConfig, RcmSolver, RcmTolerances, TipMotion};
use crate::control_core::realtime::{LoopStats, PeriodicClock};
use devices::{MotionMode, MotorVector, RobotGeometry, RobotParams, SimRobot};
use hdrhistogram::Histogram;
use safety::Limits;
use serde::Serialize;
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Serialize)]
pub struct StepTiming {
    pub steps: u64,
    pub median_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    pub mean_iterations: f64,
}

/// Time `steps` RCM steps pivoting back and forth at 10°/s about λ = 0.8.
pub fn bench_rcm_step(robot: &RobotParams, limits: &Limits, steps: u64) -> StepTiming {
    let geometry = RobotGeometry::from_params(robot);
    let c = &limits.control;
    let solver =
        RcmSolver::new(geometry, RcmTolerances { eps1: c.eps1, eps2: c.eps2, max_halving_depth: c.max_halving_depth, max_iterations: c.max_iterations });
    let mut q = MotorVector::new(0.0, 0.0, 0.0, 0.0, 0.015);
    let pose = geometry.forward(&q);
    let rcm = pose.base + (pose.tip - pose.base) * 0.8;
    let angle = limits.rotation_speed() * limits.period();
    let mut histogram = Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3).expect("valid bounds");
    let mut iterations = 0u64;
    let mut direction = 1.0;
    for i in 0..steps {
        if i % 1500 == 0 {
            direction = -direction;
        }
        let motion = TipMotion::Pivot { axis: nalgebra::Vector3::y_axis(), angle: angle * direction };
        let start = Instant::now();
        let step = std::hint::black_box(solver.step(std::hint::black_box(&q), motion, &rcm));
        let elapsed = start.elapsed();
        let _ = histogram.record((elapsed.as_nanos() as u64).max(1));
        iterations += step.iterations as u64;
        q += step.dq;
    }
    StepTiming {
        steps,
        median_us: histogram.value_at_quantile(0.5) as f64 / 1000.0,
        p99_us: histogram.value_at_quantile(0.99) as f64 / 1000.0,
        max_us: histogram.max() as f64 / 1000.0,
        mean_iterations: iterations as f64 / steps as f64,
    }
}

/// What the control thread hands the recorder each cycle (a `Copy` value: the bounded channel
/// moves it without allocating).
#[derive(Debug, Clone, Copy)]
pub struct CycleRecord {
    pub cycle: u64,
    pub setpoint: MotorVector,
    pub telemetry: ControlTelemetry,
}

#[derive(Debug, Clone, Serialize)]
pub struct RealtimeReport {
    pub seconds: f64,
    pub stats: LoopStats,
    pub records_received: u64,
    pub records_dropped: u64,
    pub max_d_rcm_um: f64,
    /// OCT volumes rendered and localized beside the loop (`--with-load`).
    pub load_volumes: Option<u64>,
    /// What the OS granted the control thread (the `run --realtime` layout).
    pub layout: crate::control_core::realtime_layout::LayoutReport,
}

/// OCT rendering and perception beside the loop, at the background's priority and CPUs, until
/// `stop`: renders the accuracy cases' volumes (256 × 64 × 512, the image scenarios' size) and
/// localizes each. Returns the volumes done.
fn perception_load(stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> u64 {
    crate::control_core::realtime_layout::enter_background();
    let cases = crate::accuracy::above_cases(8);
    let mut done = 0u64;
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        let case = &cases[done as usize % cases.len()];
        let (Ok((volume, _)), Ok(model)) = (crate::accuracy::render_case(case, [256, 64, 512]), crate::accuracy::model_of(case.needle)) else {
            break;
        };
        let options = crate::accuracy::options(perception::pose::PoseMethod::SrIcpLm, true);
        std::hint::black_box(perception::localize(&volume, &model, None, &options));
        done += 1;
    }
    done
}

/// Run the controller and the simulated robot on a dedicated thread at the control rate for
/// `seconds` of wall time, pivoting ±10° about λ = 0.8, with a recorder thread draining a bounded
/// channel.
pub fn bench_realtime(robot_params: &RobotParams, limits: &Limits, seconds: f64, with_load: bool) -> RealtimeReport {
    let geometry = RobotGeometry::from_params(robot_params);
    let config = ControllerConfig { bound_pivot_tip_speed: false, ..ControllerConfig::from_limits(limits) };
    let period = Duration::from_secs_f64(config.period);
    let start = MotorVector::new(0.0, 0.0, 0.0, 0.0, 0.015);
    let (tx, rx) = std::sync::mpsc::sync_channel::<CycleRecord>(4096);
    let recorder = std::thread::spawn(move || {
        let mut received = 0u64;
        let mut max_d_rcm: f64 = 0.0;
        while let Ok(record) = rx.recv() {
            received += 1;
            max_d_rcm = max_d_rcm.max(record.telemetry.d_rcm);
        }
        (received, max_d_rcm)
    });
    let params = robot_params.clone();
    let total_cycles = (seconds / config.period).round() as u64;
    let control = std::thread::Builder::new()
        .name("control".into())
        .spawn(move || {
            let layout = crate::control_core::realtime_layout::enter_control();
            let fifo = layout.control_fifo;
            let mut robot = SimRobot::at(params, start, 1);
            let mut controller = Controller::new(geometry, config, start);
            controller.register_rcm_at_fraction(0.8);
            controller.set_mode(MotionMode::Rcm);
            let omega = 10f64.to_radians();
            let mut clock = PeriodicClock::new(period);
            let mut dropped = 0u64;
            let before = thread_allocations();
            for cycle in 0..total_cycles {
                clock.wait();
                let time = cycle as f64 * config.period;
                // Pivot back and forth: 2 s each way at 10°/s (±10°).
                let direction = if (time / 2.0).floor() as i64 % 2 == 0 { 1.0 } else { -1.0 };
                let input = ControlInput { m: [0.0, 0.0, 0.0, 0.0, omega * direction], slider_speed: 0.0 };
                let state = robot.sample_state();
                let (command, telemetry) = controller.cycle(time, &state, &input);
                let _ = robot.apply_command(&command);
                robot.advance(config.period);
                if tx.try_send(CycleRecord { cycle, setpoint: command.setpoint, telemetry }).is_err() {
                    dropped += 1;
                }
            }
            let allocations = thread_allocations() - before;
            (clock.stats(fifo, allocations), dropped, layout)
        })
        .expect("spawn the control thread");
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let load = with_load.then(|| {
        let stop = stop.clone();
        std::thread::Builder::new().name("perception-load".into()).spawn(move || perception_load(stop)).expect("spawn the load thread")
    });
    let (stats, dropped, layout) = control.join().expect("control thread");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let load_volumes = load.map(|l| l.join().unwrap_or(0));
    let (received, max_d_rcm) = recorder.join().expect("recorder thread");
    RealtimeReport { seconds, stats, records_received: received, records_dropped: dropped, max_d_rcm_um: max_d_rcm * 1e6, load_volumes, layout }
}

/// Time `ticks` watchdog ticks (all twelve monitors) on the encoder stream of a 10°/s pivot about
/// λ = 0.8 in RCM mode, per-tick into an HDR histogram.
pub fn bench_watchdog_tick(robot: &RobotParams, limits: &Limits, ticks: u64) -> StepTiming {
    let geometry = RobotGeometry::from_params(robot);
    let config = ControllerConfig { bound_pivot_tip_speed: false, ..ControllerConfig::from_limits(limits) };
    let start = MotorVector::new(0.0, 0.0, 0.0, 0.0, 0.015);
    let mut controller = Controller::new(geometry, config, start);
    let rcm = controller.register_rcm_at_fraction(0.8);
    controller.set_mode(MotionMode::Rcm);
    let mut watchdog = match safety::Watchdog::new(limits.clone(), robot) {
        Ok(w) => w,
        Err(_) => return StepTiming { steps: 0, median_us: f64::NAN, p99_us: f64::NAN, max_us: f64::NAN, mean_iterations: 0.0 },
    };
    let (_gate, handle) = safety::safety_gate(limits, robot);
    watchdog.attach_gate(handle.clone());
    handle.grant(MotionMode::Rcm, true);
    let mut context = safety::SafetyContext::new(MotionMode::Rcm, "rcm");
    context.in_eye = true;
    context.rcm_point = Some(rcm);
    let mut histogram = Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3).expect("valid bounds");
    let mut last = None;
    let period = config.period;
    for cycle in 0..ticks {
        let time = cycle as f64 * period;
        let direction = if (time / 2.0).floor() as i64 % 2 == 0 { 1.0 } else { -1.0 };
        let input = ControlInput { m: [0.0, 0.0, 0.0, 0.0, 5f64.to_radians() * direction], slider_speed: 0.0 };
        // Ideal tracking: the encoders read the previous setpoint, quantised.
        let encoders = last.map(|c: devices::MotorCommand| c.setpoint.map(|x| (x / 5e-8).round() * 5e-8)).unwrap_or(start);
        let state = devices::RobotState { seq: cycle + 1, time, encoders, status: devices::RobotStatus::Ok, drive_travel: None };
        let begin = Instant::now();
        let status = std::hint::black_box(watchdog.tick(cycle, time, &state, last.as_ref(), &context));
        let _ = histogram.record((begin.elapsed().as_nanos() as u64).max(1));
        let _ = status;
        let (command, _) = controller.cycle(time, &state, &input);
        last = Some(command);
    }
    StepTiming {
        steps: ticks,
        median_us: histogram.value_at_quantile(0.5) as f64 / 1000.0,
        p99_us: histogram.value_at_quantile(0.99) as f64 / 1000.0,
        max_us: histogram.max() as f64 / 1000.0,
        mean_iterations: 0.0,
    }
}

/// One control cycle of the whole engine (watchdog, controller, gate, robot link, recording
/// hand-off), in-line and through the orchestra's channels on simulated time.
#[derive(Debug, Clone, Serialize)]
pub struct EngineCycleTiming {
    pub mode: String,
    pub cycles: u64,
    pub median_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    /// Heap allocations made on the control thread over the measured cycles.
    pub allocations: u64,
}

/// Step the nominal scenario's engine `cycles` times holding still (after a warm-up), in
/// lockstep and orchestrated: per-cycle time and allocations on the calling thread.
pub fn bench_engine_cycles(cycles: u64) -> Result<Vec<EngineCycleTiming>, crate::control_core::procedure::RunError> {
    use crate::control_core::procedure::{prepare, RunConfig, RunMode};
    let (scenario, _) = crate::scenario::Scenario::builtin("nominal").expect("the nominal scenario is built in");
    let config = RunConfig {
        scenario_path: "specs/scenarios/nominal.toml".into(),
        scenario,
        robot: RobotParams::builtin(),
        limits: Limits::builtin(),
        eye: devices::EyeParams::builtin(),
        seed: 1,
        faults: Vec::new(),
    };
    let sink = crate::control_core::engine::NullSink;
    let mut out = Vec::new();
    for (name, mode) in [("lockstep", RunMode::LOCKSTEP), ("orchestrated", RunMode::ORCHESTRATED)] {
        let (mut engine, orchestra, _) = prepare(&config, &sink, mode)?;
        engine.start();
        engine.hold();
        let hold = ControlInput::default();
        for _ in 0..2000 {
            engine.step(&hold);
        }
        let mut histogram = Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3).expect("valid bounds");
        let before = thread_allocations();
        for _ in 0..cycles {
            let start = Instant::now();
            engine.step(&hold);
            let _ = histogram.record((start.elapsed().as_nanos() as u64).max(1));
        }
        let allocations = thread_allocations() - before;
        if let Some(orchestra) = orchestra {
            orchestra.shutdown(&mut engine)?;
        }
        out.push(EngineCycleTiming {
            mode: name.into(),
            cycles,
            median_us: histogram.value_at_quantile(0.5) as f64 / 1000.0,
            p99_us: histogram.value_at_quantile(0.99) as f64 / 1000.0,
            max_us: histogram.max() as f64 / 1000.0,
            allocations,
        });
    }
    Ok(out)
}
