//! The three solvers on exact and noisy tracks, the typed errors, the Kalman smoother and the
//! sphere fit.

use super::*;
use crate::geometry::SplitMix64;

fn truth() -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(12e-3, -4e-3, 30e-3), UnitQuaternion::from_euler_angles(0.3, -2.6, 1.1))
}

/// Trajectory #1 of SPEC §6 in O: 10 × 20 µm in X, Z, Y.
fn track() -> Vec<Vector3<f64>> {
    let mut p = Vector3::new(1.5e-3, 1.5e-3, 0.5e-3);
    let mut out = vec![p];
    for axis in [0, 2, 1] {
        for _ in 0..10 {
            p[axis] += 20e-6;
            out.push(p);
        }
    }
    out
}

fn noisy(points: &[Vector3<f64>], sigma: f64, seed: u64) -> Vec<Vector3<f64>> {
    let mut rng = SplitMix64::new(seed);
    points.iter().map(|p| p + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * sigma).collect()
}

#[test]
fn handeye_exact_transform_is_recovered_by_every_method() {
    let t = truth();
    let b = track();
    let a: Vec<_> = b.iter().map(|p| t.transform_point(&Point3::from(*p)).coords).collect();
    for m in Method::ALL {
        let s = solve(m, &b, &a).unwrap();
        let (angle, dt, _) = transform_error(&s.transform, &t, &b);
        assert!(angle < 1e-9 && dt < 1e-9, "{m:?}: {angle} {dt}");
        assert!(s.stats.max < 1e-12, "{m:?}: {:?}", s.stats);
    }
}

#[test]
fn handeye_noisy_points_give_residual_near_noise() {
    let t = truth();
    let b_true = track();
    let a: Vec<_> = b_true.iter().map(|p| t.transform_point(&Point3::from(*p)).coords).collect();
    let sigma = 2e-6;
    let b = noisy(&b_true, sigma, 3);
    let mut means = Vec::new();
    for m in Method::ALL {
        let s = solve(m, &b, &a).unwrap();
        let (_, _, mean_err) = transform_error(&s.transform, &t, &b_true);
        println!("{}: mean e {:.2} µm, max {:.2} µm, vs truth {:.2} µm", m.name(), s.stats.mean * 1e6, s.stats.max * 1e6, mean_err * 1e6);
        // E|N(0, σ² I₃)| ≈ 1.6 σ.
        assert!(s.stats.mean < 2.5 * sigma && s.stats.mean > 0.8 * sigma, "{m:?} {:?}", s.stats);
        assert!(mean_err < 2.0 * sigma, "{m:?} {mean_err}");
        means.push(s.stats.mean);
    }
    // SVDT and QT solve the same least-squares problem.
    assert!((means[0] - means[1]).abs() < 1e-12);
}

#[test]
fn handeye_svd_reflection_is_fixed() {
    // Coplanar points (a proper rotation only) with noise: the SVD may propose a reflection.
    let t = truth();
    let b: Vec<Vector3<f64>> = (0..12).map(|i| Vector3::new((i % 4) as f64 * 20e-6, (i / 4) as f64 * 20e-6, 0.4e-3)).collect();
    let a: Vec<_> = noisy(&b, 0.5e-6, 9).iter().map(|p| t.transform_point(&Point3::from(*p)).coords).collect();
    let s = solve_svdt(&b, &a).unwrap();
    assert!((s.rotation_matrix().determinant() - 1.0).abs() < 1e-9);
    let q = solve_qt(&b, &a).unwrap();
    assert!(s.transform.rotation.angle_to(&q.transform.rotation) < 1e-6);
}

#[test]
fn handeye_typed_errors() {
    let b = track();
    let a = b.clone();
    assert_eq!(solve_svdt(&b[..3], &a[..3]), Err(HandEyeError::TooFewPoints { found: 3, needed: 4 }));
    assert!(matches!(solve_qt(&b, &a[..5]), Err(HandEyeError::LengthMismatch { .. })));
    let line: Vec<Vector3<f64>> = (0..8).map(|i| Vector3::new(i as f64 * 20e-6, 0.0, 0.0)).collect();
    assert!(matches!(solve_svdt(&line, &line), Err(HandEyeError::Degenerate { .. })));
    assert!(matches!(solve_qkt(&line, &line, &KalmanParams::default()), Err(HandEyeError::Degenerate { .. })));
    let mut bad = b.clone();
    bad[2].x = f64::NAN;
    assert_eq!(solve_qt(&bad, &a), Err(HandEyeError::NonFinite { index: 2 }));
    assert!(fit_sphere_ransac(&b[..3], 0.25e-3, 5e-6, 1).is_err());
}

#[test]
fn handeye_kalman_reduces_track_noise() {
    let b_true = track();
    let b = noisy(&b_true, 4e-6, 5);
    let steps: Vec<Vector3<f64>> = (0..b.len()).map(|k| if k == 0 { Vector3::zeros() } else { b_true[k] - b_true[k - 1] }).collect();
    let rms = |p: &[Vector3<f64>]| (p.iter().zip(&b_true).map(|(x, y)| (x - y).norm_squared()).sum::<f64>() / p.len() as f64).sqrt();
    let with = kalman_smooth(&b, Some(&steps), &KalmanParams::default()).unwrap();
    let cv = KalmanParams { model: MotionModel::ConstantVelocity, process_sigma: 4e-6, use_robot_steps: false, ..KalmanParams::default() };
    let free = kalman_smooth(&b, None, &cv).unwrap();
    println!("track rms: raw {:.2} µm, RW+steps {:.2} µm, CV {:.2} µm", rms(&b) * 1e6, rms(&with) * 1e6, rms(&free) * 1e6);
    assert!(rms(&with) < 0.5 * rms(&b));
    assert!(rms(&free) < rms(&b) * 1.2);
}

#[test]
fn handeye_sphere_ransac_finds_the_ball_centre() {
    let centre = Vector3::new(1.4e-3, 1.6e-3, 0.7e-3);
    let radius = 0.25e-3;
    let mut rng = SplitMix64::new(11);
    let mut pts = Vec::new();
    // The visible (upper, −z) half-sphere, 2 µm radial noise, plus 20 % clutter.
    for _ in 0..600 {
        let (u, v) = (rng.uniform(), rng.uniform());
        let phi = std::f64::consts::TAU * u;
        let cos_t = v; // upper hemisphere
        let sin_t = (1.0 - cos_t * cos_t).sqrt();
        let dir = Vector3::new(sin_t * phi.cos(), sin_t * phi.sin(), -cos_t);
        pts.push(centre + dir * (radius + 2e-6 * rng.normal()));
    }
    for _ in 0..150 {
        pts.push(centre + Vector3::new(rng.uniform() - 0.5, rng.uniform() - 0.5, rng.uniform() - 0.5) * 1e-3);
    }
    let s = fit_sphere_ransac(&pts, 0.25e-3, 6e-6, 4).unwrap();
    println!(
        "sphere: centre error {:.2} µm, radius {:.1} µm, rms {:.2} µm, inliers {}",
        (s.centre - centre).norm() * 1e6,
        s.radius * 1e6,
        s.rms * 1e6,
        s.inliers.len()
    );
    assert!((s.centre - centre).norm() < 1.5e-6);
    assert!((s.radius - radius).abs() < 1.5e-6);
}
