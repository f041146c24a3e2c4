//! The robot model of SPEC §2: analytic Jacobians against finite differences, IK∘FK identity,
//! one-to-one map, and no singularity over the travel.

use devices::{MotorVector, RobotGeometry, RobotParams};
use nalgebra::{Matrix3x5, Matrix6x5};
use proptest::prelude::*;

fn geometry() -> RobotGeometry {
    RobotGeometry::from_params(&RobotParams::builtin())
}

/// Any motor vector within the travel.
fn motors_in_travel() -> impl Strategy<Value = MotorVector> {
    let g = geometry();
    let (lo, hi) = (g.motor_min, g.motor_max);
    (lo[0]..hi[0], lo[1]..hi[1], lo[2]..hi[2], lo[3]..hi[3], lo[4]..hi[4]).prop_map(|(a, b, c, d, e)| MotorVector::new(a, b, c, d, e))
}

fn finite_difference(f: impl Fn(&MotorVector) -> nalgebra::Vector3<f64>, m: &MotorVector) -> Matrix3x5<f64> {
    let h = 1e-7;
    let mut j = Matrix3x5::zeros();
    for i in 0..5 {
        let (mut up, mut down) = (*m, *m);
        up[i] += h;
        down[i] -= h;
        j.set_column(i, &((f(&up) - f(&down)) / (2.0 * h)));
    }
    j
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(1000))]

    #[test]
    fn jacobians_match_central_finite_differences(m in motors_in_travel()) {
        let g = geometry();
        for (analytic, numeric) in [
            (g.jacobian_tip(&m), finite_difference(|q| g.forward(q).tip, &m)),
            (g.jacobian_base(&m), finite_difference(|q| g.forward(q).base, &m)),
        ] {
            let rel = (analytic - numeric).norm() / analytic.norm();
            prop_assert!(rel < 1e-6, "relative error {rel:e} at {m:?}");
        }
    }

    #[test]
    fn inverse_of_forward_is_the_identity(m in motors_in_travel()) {
        let g = geometry();
        let pose = g.forward(&m);
        let q = g.inverse(&pose.tip, &pose.axis).expect("every pose of the travel has an inverse");
        let back = g.forward(&q);
        prop_assert!((back.tip - pose.tip).norm() < 1e-9, "tip error {:e} m", (back.tip - pose.tip).norm());
        prop_assert!((back.axis - pose.axis).norm() < 1e-12);
        // One-to-one: the motors themselves come back.
        prop_assert!((q - m).amax() < 1e-9, "motor error {:e} m", (q - m).amax());
    }

    #[test]
    fn different_motors_give_different_poses(a in motors_in_travel(), b in motors_in_travel()) {
        prop_assume!((a - b).amax() > 1e-6);
        let g = geometry();
        let (pa, pb) = (g.forward(&a), g.forward(&b));
        let pose_distance = (pa.tip - pb.tip).norm() + (pa.base - pb.base).norm();
        prop_assert!(pose_distance > 1e-9);
    }
}

/// The smallest singular value of the two-point Jacobian [J_tip; J_base] over a dense grid of
/// the travel stays bounded away from zero: the workspace is free of singularities (§2.2.1).
#[test]
fn no_singularity_over_the_travel() {
    let g = geometry();
    let n = 7;
    let lerp = |i: usize, k: usize| g.motor_min[k] + (g.motor_max[k] - g.motor_min[k]) * i as f64 / (n - 1) as f64;
    let mut smallest = f64::INFINITY;
    let mut largest: f64 = 0.0;
    for i0 in 0..n {
        for i1 in 0..n {
            for i2 in 0..n {
                for i3 in 0..n {
                    for i4 in 0..n {
                        let m = MotorVector::new(lerp(i0, 0), lerp(i1, 1), lerp(i2, 2), lerp(i3, 3), lerp(i4, 4));
                        let j: Matrix6x5<f64> = g.jacobian(&m);
                        let sv = j.singular_values();
                        smallest = smallest.min(sv.min());
                        largest = largest.max(sv.max());
                    }
                }
            }
        }
    }
    println!(
        "smallest singular value of [J_tip; J_base] over {} grid points of the travel: {smallest:.4} (largest {largest:.4}, condition <= {:.1})",
        n.pow(5),
        largest / smallest
    );
    // Bounded away from zero over the whole travel (the smallest value sits at the extreme tilt
    // corners, where ∂θ/∂a2 = 1/(d_A(1+u²)) is smallest).
    assert!(smallest > 0.01, "near-singular: {smallest}");
}
