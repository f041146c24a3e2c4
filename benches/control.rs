//! Criterion benchmarks of the control core: one RCM step (Algorithm 1), forward kinematics
//! with the two-point Jacobian, and one full controller cycle in RCM mode.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use devices::{MotionMode, MotorVector, RobotGeometry, RobotParams, RobotState, RobotStatus};
use safety::Limits;
use subretinal::control_core::control::{ControlInput, Controller, ControllerConfig, RcmSolver, RcmTolerances, TipMotion};

fn benches(c: &mut Criterion) {
    let params = RobotParams::builtin();
    let limits = Limits::builtin();
    let geometry = RobotGeometry::from_params(&params);
    let lc = &limits.control;
    let solver =
        RcmSolver::new(geometry, RcmTolerances { eps1: lc.eps1, eps2: lc.eps2, max_halving_depth: lc.max_halving_depth, max_iterations: lc.max_iterations });
    let q = MotorVector::new(0.002, 0.004, -0.001, 0.0, 0.015);
    let pose = geometry.forward(&q);
    let rcm = pose.base + (pose.tip - pose.base) * 0.8;
    let pivot = TipMotion::Pivot { axis: nalgebra::Vector3::y_axis(), angle: limits.rotation_speed() * limits.period() };
    let advance = TipMotion::Translate(pose.axis * limits.speed.tip_inside * limits.period());

    c.bench_function("rcm_step_pivot_10deg_s", |b| b.iter(|| solver.step(black_box(&q), black_box(pivot), black_box(&rcm))));
    c.bench_function("rcm_step_advance_0.5mm_s", |b| b.iter(|| solver.step(black_box(&q), black_box(advance), black_box(&rcm))));
    c.bench_function("forward_kinematics_and_jacobian", |b| b.iter(|| (geometry.forward(black_box(&q)), geometry.jacobian(black_box(&q)))));

    let mut controller = Controller::new(geometry, ControllerConfig::from_limits(&limits), q);
    controller.register_rcm_at_fraction(0.8);
    controller.set_mode(MotionMode::Rcm);
    let state = RobotState { seq: 1, time: 0.0, encoders: q, status: RobotStatus::Ok, drive_travel: None };
    let input = ControlInput { m: [0.0, 0.0, 0.0, 0.0, 1e-3], slider_speed: 0.0 };
    c.bench_function("controller_cycle_rcm", |b| b.iter(|| controller.cycle(0.0, black_box(&state), black_box(&input))));
}

/// One watchdog tick (all twelve monitors) on a state stream of a slow pivot.
fn watchdog(c: &mut Criterion) {
    let params = RobotParams::builtin();
    let limits = Limits::builtin();
    let mut watchdog = safety::Watchdog::new(limits.clone(), &params).expect("valid limits");
    let (_gate, handle) = safety::safety_gate(&limits, &params);
    watchdog.attach_gate(handle);
    let geometry = RobotGeometry::from_params(&params);
    let q0 = MotorVector::new(0.002, 0.004, -0.001, 0.0, 0.015);
    let pose = geometry.forward(&q0);
    let mut context = safety::SafetyContext::new(MotionMode::Rcm, "rcm");
    context.in_eye = true;
    context.rcm_point = Some(pose.base + (pose.tip - pose.base) * 0.8);
    let mut cycle = 0u64;
    c.bench_function("watchdog_tick_rcm", |b| {
        b.iter(|| {
            cycle += 1;
            let time = cycle as f64 * limits.period();
            let mut q = q0;
            q[4] += (cycle % 1000) as f64 * 1e-9;
            let state = RobotState { seq: cycle, time, encoders: q, status: RobotStatus::Ok, drive_travel: None };
            let command = devices::MotorCommand { seq: cycle, time, setpoint: q, mode: MotionMode::Rcm };
            black_box(watchdog.tick(cycle, time, &state, Some(&command), &context))
        })
    });
}

criterion_group!(control, benches, watchdog);
criterion_main!(control);
