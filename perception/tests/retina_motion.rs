//! `perception::retina_motion` on synthetic ILM surfaces: a sphere of the retina's radius seen
//! tilted in the field, with a smooth relief of Gaussian bumps, white noise and optionally the
//! heights' quantisation to voxels. An eye rotation about its centre leaves the sphere where it is
//! and slides the relief; the registration must recover the slide and twist within its stated
//! uncertainty, leave a needle's dimple and shadow out, and refuse what it cannot resolve.

use nalgebra::{Vector2, Vector3};
use perception::retina_motion::{register, NeedleFootprint, ReferenceSurface, RegistrationError, RegistrationOptions};
use perception::surface::{SurfaceGrid, SurfaceOptions};
use proptest::prelude::*;

const FIELD: f64 = 3e-3;
const CELL: f64 = 40e-6;

/// A seeded standard normal (xorshift64* and Box–Muller): the tests need no generator crate.
struct Noise(u64);

impl Noise {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

/// The scene: the sphere (radius, apex off the field) and the bumps (centre, amplitude, σ).
struct Retina {
    radius: f64,
    apex: Vector2<f64>,
    bumps: Vec<(Vector2<f64>, f64, f64)>,
}

impl Retina {
    fn new(relief: f64) -> Self {
        let bumps = vec![
            (Vector2::new(0.9e-3, 1.1e-3), 15e-6 * relief, 0.5e-3),
            (Vector2::new(2.1e-3, 0.8e-3), -12e-6 * relief, 0.6e-3),
            (Vector2::new(1.6e-3, 2.3e-3), 14e-6 * relief, 0.55e-3),
            (Vector2::new(0.4e-3, 2.5e-3), -10e-6 * relief, 0.7e-3),
        ];
        Self { radius: 11e-3, apex: Vector2::new(2.5e-3, -0.5e-3), bumps }
    }

    fn sphere(&self, p: &Vector2<f64>) -> f64 {
        let r2 = (p - self.apex).norm_squared();
        1.2e-3 + (self.radius - (self.radius * self.radius - r2).sqrt())
    }

    fn relief(&self, p: &Vector2<f64>) -> f64 {
        self.bumps.iter().map(|(c, a, s)| a * (-(p - c).norm_squared() / (2.0 * s * s)).exp()).sum()
    }

    /// Heights with the relief moved rigidly: displacement `shift` of the point `centre`, then
    /// `twist` about it (the sphere stays: a rotation about the eye centre).
    fn heights(&self, shift: Vector2<f64>, twist: f64, centre: Vector2<f64>, sigma: f64, quantum: f64, seed: u64) -> Vec<Vector3<f64>> {
        let n = (FIELD / CELL).round() as usize;
        let mut noise = Noise(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
        let (s, c) = twist.sin_cos();
        let mut points = Vec::with_capacity(n * n);
        for iy in 0..n {
            for ix in 0..n {
                let p = Vector2::new((ix as f64 + 0.5) * CELL, (iy as f64 + 0.5) * CELL);
                let w = p - centre - shift;
                let u = Vector2::new(c * w.x + s * w.y, -s * w.x + c * w.y) + centre;
                let mut z = self.sphere(&p) + self.relief(&u) + sigma * noise.normal();
                if quantum > 0.0 {
                    z = (z / quantum).round() * quantum;
                }
                points.push(Vector3::new(p.x, p.y, z));
            }
        }
        points
    }
}

fn grid(points: &[Vector3<f64>]) -> SurfaceGrid {
    SurfaceGrid::sampled(points, [FIELD, FIELD], &SurfaceOptions { cell: CELL, ..SurfaceOptions::default() })
}

fn options() -> RegistrationOptions {
    RegistrationOptions { height_resolution: 3.9e-6, ..RegistrationOptions::default() }
}

/// Register a moved copy of `retina`; returns (estimated − true lateral shift, its stated σ, the
/// twist's error, its stated σ).
fn recover(retina: &Retina, shift: Vector2<f64>, twist: f64, sigma: f64, footprints: &[NeedleFootprint], seed: u64) -> (Vector2<f64>, f64, f64, f64) {
    let reference_grid = grid(&retina.heights(Vector2::zeros(), 0.0, Vector2::zeros(), sigma, 0.0, seed));
    let reference = ReferenceSurface::new(&reference_grid, &[], &options()).expect("reference");
    let c = reference.centre();
    let centre = Vector2::new(c.x, c.y);
    let current = grid(&retina.heights(shift, twist, centre, sigma, 0.0, seed + 1));
    let fit = register(&current, footprints, &reference, None, &options()).expect("registered");
    (fit.motion.shift - shift, fit.lateral_sigma(), fit.twist() - twist, fit.twist_sigma())
}

#[test]
fn a_surface_registered_with_itself_does_not_move() {
    let retina = Retina::new(1.0);
    let points = retina.heights(Vector2::zeros(), 0.0, Vector2::zeros(), 1e-6, 3.9e-6, 3);
    let g = grid(&points);
    let reference = ReferenceSurface::new(&g, &[], &options()).expect("reference");
    let fit = register(&g, &[], &reference, None, &options()).expect("registered");
    assert!(fit.motion.shift.norm() < 1e-9 && fit.twist().abs() < 1e-9, "{:?}", fit.motion);
}

#[test]
fn a_known_slide_and_twist_are_recovered_within_their_uncertainty() {
    let retina = Retina::new(1.0);
    for (k, (shift_um, twist_deg)) in [((60.0, -40.0), 0.0), ((-250.0, 120.0), 0.3), ((0.0, 380.0), -0.5)].into_iter().enumerate() {
        let shift = Vector2::new(shift_um.0, shift_um.1) * 1e-6;
        let (error, sigma, twist_error, twist_sigma) = recover(&retina, shift, f64::to_radians(twist_deg), 1e-6, &[], 10 + k as u64);
        println!(
            "shift {shift_um:?} um, twist {twist_deg} deg: error {:.2} um, sigma {:.2} um, twist error {:.4} deg, sigma {:.4} deg",
            error.norm() * 1e6,
            sigma * 1e6,
            twist_error.to_degrees(),
            twist_sigma.to_degrees()
        );
        // Resolved well enough for the trocar check (it acts on σ ≤ about 46 µm).
        assert!(sigma > 0.0 && sigma < 20e-6, "sigma {sigma}");
        assert!(error.norm() <= 4.0 * sigma, "error {error:?} > 4 sigma {sigma}");
        assert!(twist_error.abs() <= 4.0 * twist_sigma, "twist error {twist_error} > 4 sigma {twist_sigma}");
    }
}

#[test]
fn the_needle_dimple_and_shadow_are_left_out() {
    let retina = Retina::new(1.0);
    let reference_grid = grid(&retina.heights(Vector2::zeros(), 0.0, Vector2::zeros(), 1e-6, 0.0, 20));
    let reference = ReferenceSurface::new(&reference_grid, &[], &options()).expect("reference");
    let c = reference.centre();
    let shift = Vector2::new(-150e-6, 90e-6);
    let mut points = retina.heights(shift, 0.0, Vector2::new(c.x, c.y), 1e-6, 0.0, 21);
    // A 60 µm dimple (σ 0.3 mm) under a tip at the field's centre, and its shadow toward +y: no
    // retina measured there.
    let tip = Vector3::new(1.5e-3, 1.4e-3, 0.0);
    let axis = Vector3::new(0.0, -0.5, 0.85);
    for p in points.iter_mut() {
        let d2 = (p.x - tip.x).powi(2) + (p.y - tip.y).powi(2);
        p.z += 60e-6 * (-d2 / (2.0 * 0.3e-3f64.powi(2))).exp();
    }
    points.retain(|p| !(p.y > tip.y && (p.x - tip.x).abs() < 0.15e-3));
    let footprint = NeedleFootprint::new(&tip, Some(&axis));
    let fit = register(&grid(&points), &[footprint], &reference, None, &options()).expect("registered");
    let error = (fit.motion.shift - shift).norm();
    println!("with the needle: error {:.2} um, sigma {:.2} um, cells {}", error * 1e6, fit.lateral_sigma() * 1e6, fit.cells);
    assert!(error <= 4.0 * fit.lateral_sigma().max(1e-6), "error {error}");
    // Without its footprint the dimple is an outlier region the Huber weights only partly remove.
    let unmasked = register(&grid(&points), &[], &reference, None, &options()).map(|f| (f.motion.shift - shift).norm());
    println!("without the footprint: {unmasked:?}");
}

#[test]
fn too_few_cells_are_refused() {
    let retina = Retina::new(1.0);
    let mut points = retina.heights(Vector2::zeros(), 0.0, Vector2::zeros(), 1e-6, 0.0, 30);
    points.retain(|p| p.x < 0.5e-3 && p.y < 0.5e-3);
    let g = grid(&points);
    assert!(matches!(ReferenceSurface::new(&g, &[], &options()), Err(RegistrationError::TooFewCells { .. })));
    let full = grid(&retina.heights(Vector2::zeros(), 0.0, Vector2::zeros(), 1e-6, 0.0, 31));
    let reference = ReferenceSurface::new(&full, &[], &options()).expect("reference");
    assert!(matches!(register(&g, &[], &reference, None, &options()), Err(RegistrationError::TooFewCells { .. })));
    // A grid of another size is a mismatch, not a panic.
    let other = SurfaceGrid::sampled(&points, [FIELD / 2.0, FIELD], &SurfaceOptions { cell: CELL, ..SurfaceOptions::default() });
    assert!(matches!(register(&other, &[], &reference, None, &options()), Err(RegistrationError::GridMismatch)));
}

/// A sphere without relief does not determine a slide about the eye centre: refused, or a lateral
/// uncertainty too large for the trocar check to act on (it needs ≤ about 46 µm).
#[test]
fn a_surface_without_relief_does_not_claim_a_slide() {
    let retina = Retina::new(0.0);
    let reference_grid = grid(&retina.heights(Vector2::zeros(), 0.0, Vector2::zeros(), 1e-6, 0.0, 40));
    let reference = ReferenceSurface::new(&reference_grid, &[], &options()).expect("reference");
    let current = grid(&retina.heights(Vector2::zeros(), 0.0, Vector2::zeros(), 1e-6, 0.0, 41));
    match register(&current, &[], &reference, None, &options()) {
        Ok(fit) => assert!(fit.lateral_sigma() > 46e-6, "a flat relief claims {:.1} um", fit.lateral_sigma() * 1e6),
        Err(e) => println!("refused: {e}"),
    }
}

/// How well the stated σ states the error: 160 seeded slides and twists in the search (noise,
/// slide and twist drawn afresh for each; `CASES=n` for more), errors over their σ. Measured
/// (BENCHMARKS.md, 1 500 cases): laterally RMS 1.05 and 1.40 per axis, slides read 1.3 σ long on
/// average — the one-sided smoothing windows at the field's edges read the relief inward of the
/// cell, which cancels at no motion and not across a slide —, the twist RMS 1.18 with tails to
/// 5 σ. The bounds hold that with a margin and fail when the calibration gets worse.
#[test]
fn the_stated_uncertainty_is_calibrated() {
    let retina = Retina::new(1.0);
    let mut draw = Noise(0x5EED_CAFE);
    let cases: u64 = std::env::var("CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(160);
    let mut z: [Vec<f64>; 4] = Default::default();
    for case in 0..cases {
        let shift = Vector2::new(draw.uniform() - 0.5, draw.uniform() - 0.5) * 800e-6;
        let twist = (draw.uniform() - 0.5) * 0.02;
        let (error, sigma, twist_error, twist_sigma) = recover(&retina, shift, twist, 1e-6, &[], 1000 + 2 * case);
        z[0].push(error.x / sigma);
        z[1].push(error.y / sigma);
        z[2].push(twist_error / twist_sigma);
        z[3].push(error.dot(&shift.normalize()) / sigma);
    }
    // (name, largest |mean|, largest RMS, largest |error|/σ)
    let bounds = [("x", 0.3, 1.6, 5.0), ("y", 0.3, 1.6, 5.0), ("twist", 0.3, 1.4, 6.0), ("along the slide", 1.6, 1.8, 5.0)];
    for ((name, max_mean, max_rms, max_worst), z) in bounds.iter().zip(&z) {
        let n = z.len() as f64;
        let mean = z.iter().sum::<f64>() / n;
        let rms = (z.iter().map(|v| v * v).sum::<f64>() / n).sqrt();
        let worst = z.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        println!("{name}: error/sigma mean {mean:.3}, rms {rms:.3}, worst {worst:.2}");
        assert!(mean.abs() < *max_mean, "{name}: mean {mean}");
        assert!(rms > 0.6 && rms < *max_rms, "{name}: rms {rms}");
        assert!(worst < *max_worst, "{name}: worst {worst}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]
    /// Every slide in the search lands in its own basin: a neighbouring one is a bump's width off
    /// (hundreds of µm, ≫ 6σ). How well σ states the error, the twist's included, is the test
    /// above's: the twist's tails reach 5σ.
    #[test]
    fn slides_within_the_search_are_recovered(dx in -400e-6f64..400e-6, dy in -400e-6f64..400e-6, twist in -0.01f64..0.01, seed in 0u64..1000) {
        let retina = Retina::new(1.0);
        let (error, sigma, twist_error, _) = recover(&retina, Vector2::new(dx, dy), twist, 1e-6, &[], seed);
        prop_assert!(error.norm() <= 6.0 * sigma, "error {:.2} um, sigma {:.2} um", error.norm() * 1e6, sigma * 1e6);
        // A twist that did not converge: 0.05 rad is ten times its σ here.
        prop_assert!(twist_error.abs() < 0.05, "twist error {twist_error} rad");
    }
}
