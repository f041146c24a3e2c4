//! Control of SPEC §4: the RCM step of Algorithm 1 and the pivot experiment of Fig. 2.7.

use devices::{MotorVector, RobotGeometry, RobotParams};
use nalgebra::{Unit, Vector3};
use proptest::prelude::*;
use safety::Limits;
use subretinal::control_core::control::{rcm_error, RcmSolver, RcmStepStatus, RcmTolerances, TipMotion};
use subretinal::pivot::{run_pivot, PivotSettings};

fn solver() -> RcmSolver {
    let limits = Limits::builtin();
    let c = &limits.control;
    RcmSolver::new(
        RobotGeometry::from_params(&RobotParams::builtin()),
        RcmTolerances { eps1: c.eps1, eps2: c.eps2, max_halving_depth: c.max_halving_depth, max_iterations: c.max_iterations },
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(500))]

    /// For random needle poses with the RCM registered somewhere along the needle, random small
    /// tip displacements and pivots give e_rcm ≤ ε2 after every accepted step.
    #[test]
    fn accepted_rcm_steps_keep_the_rcm_error_within_eps2(
        a1 in -0.010f64..0.010, da in -0.005f64..0.005, b1 in -0.010f64..0.010, db in -0.005f64..0.005, s in 0.005f64..0.025,
        lambda in 0.4f64..1.0,
        d in prop::array::uniform3(-5e-6f64..5e-6),
        pivot in prop::option::of((prop::array::uniform2(-1.0f64..1.0), -5e-4f64..5e-4)),
    ) {
        let rcm_solver = solver();
        let g = rcm_solver.geometry;
        let q = MotorVector::new(a1, a1 + da, b1, b1 + db, s);
        let pose = g.forward(&q);
        let rcm = pose.base + (pose.tip - pose.base) * lambda;
        let motion = match pivot {
            Some(([wx, wy], angle)) if wx * wx + wy * wy > 1e-6 => TipMotion::Pivot { axis: Unit::new_normalize(Vector3::new(wx, wy, 0.0)), angle },
            _ => TipMotion::Translate(Vector3::from(d)),
        };
        let step = rcm_solver.step(&q, motion, &rcm);
        prop_assert_ne!(step.status, RcmStepStatus::NotConverged);
        if step.status == RcmStepStatus::Accepted {
            let after = g.forward(&(q + step.dq));
            let e = rcm_error(&after.tip, &after.base, &rcm);
            prop_assert!(e <= rcm_solver.tolerances.eps2, "e_rcm {e:e} after an accepted step");
            prop_assert!(g.within_travel(&(q + step.dq)));
        } else {
            prop_assert_eq!(step.dq, MotorVector::zeros());
        }
    }
}

#[test]
fn unreachable_target_gives_zero_step() {
    let rcm_solver = solver();
    let g = rcm_solver.geometry;
    // Slider at its upper end: advancing further is outside the travel.
    let q = MotorVector::new(0.0, 0.0, 0.0, 0.0, g.motor_max[4]);
    let pose = g.forward(&q);
    let step = rcm_solver.step(&q, TipMotion::Translate(pose.axis * 1e-5), &pose.base);
    assert_eq!(step.status, RcmStepStatus::Unreachable);
    assert_eq!(step.dq, MotorVector::zeros());
}

#[test]
fn steps_are_halved_until_the_mid_step_error_is_within_eps2() {
    // Joint-space chords of realistic steps stay within nanometres of the RCM, so tighten ε2 to
    // exercise the recursion: a 3° pivot has a mid-step error of a few nm.
    let mut rcm_solver = solver();
    rcm_solver.tolerances.eps2 = 1e-10;
    let g = rcm_solver.geometry;
    let q = MotorVector::new(0.0, 0.0, 0.0, 0.0, 0.015);
    let pose = g.forward(&q);
    let rcm = pose.base + (pose.tip - pose.base) * 0.6;
    let motion = TipMotion::Pivot { axis: Vector3::y_axis(), angle: 3f64.to_radians() };
    let step = rcm_solver.step(&q, motion, &rcm);
    assert_eq!(step.status, RcmStepStatus::Accepted);
    assert!(step.halvings >= 1, "expected halving, got {step:?}");
    assert!(step.mid_step_rcm_error <= 1e-10);
    // The accepted step covers 3° / 2^halvings.
    let turned = g.forward(&(q + step.dq)).axis.angle(&pose.axis);
    assert!((turned - 3f64.to_radians() / 2f64.powi(step.halvings as i32)).abs() < 1e-6);
    // With no halving allowed, the step is refused: Δq = 0.
    rcm_solver.tolerances.max_halving_depth = 0;
    let refused = rcm_solver.step(&q, motion, &rcm);
    assert_eq!(refused.status, RcmStepStatus::RcmErrorTooLarge);
    assert_eq!(refused.dq, MotorVector::zeros());
}

fn pivot(lambda: f64, rate_hz: f64) -> subretinal::pivot::PivotReport {
    run_pivot(&PivotSettings { lambda, angle_deg: 30.0, speed_deg_s: 10.0, rate_hz, seed: 1 }, &RobotParams::builtin(), &Limits::builtin()).expect("pivot runs")
}

/// Fig. 2.7 in simulation: 30° at 10°/s about λ ∈ {1.0, 0.8, 0.6} at 1 kHz keeps d_rcm ≤ 50 µm
/// (thesis: ≤ 1 mm); the thesis's 15 ms loop on the same motors does measurably worse.
#[test]
fn pivot_30_degrees_keeps_the_rcm_within_50_um_at_1khz() {
    for lambda in [1.0, 0.8, 0.6] {
        let fast = pivot(lambda, 1000.0);
        let slow = pivot(lambda, 1000.0 / 15.0);
        println!(
            "lambda {lambda}: 1 kHz max {:.2} um (mean {:.2}, p95 {:.2}); 15 ms loop max {:.2} um (mean {:.2}, p95 {:.2})",
            fast.max_d_rcm_um, fast.mean_d_rcm_um, fast.p95_d_rcm_um, slow.max_d_rcm_um, slow.mean_d_rcm_um, slow.p95_d_rcm_um
        );
        assert!(fast.max_d_rcm_um <= 50.0, "lambda {lambda}: {:.2} um", fast.max_d_rcm_um);
        assert!(fast.reached_deg[0] > 14.9 && fast.reached_deg[1] < -14.9, "pivot incomplete: {:?}", fast.reached_deg);
        assert!(slow.max_d_rcm_um > fast.max_d_rcm_um, "the 15 ms loop should deviate more");
    }
}
