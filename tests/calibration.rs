//! Hand-eye calibration (thesis Ch. 4, SPEC §6) and the OCT distortion calibration (§4.3.1,
//! SPEC §5.1) on simulated volumes, end to end: robot micro-trajectory → rendered volume →
//! `perception::localize` → SVDT / QT / QKT / marker reference → e_i (Eq. 4.5) and the error of
//! `T_RO` against the simulator's truth; SR-CAL refuses a calibration with outliers.
//!
//! `cargo test --release --test calibration` (extended cases: `-- --ignored`).

use devices::oct::{render_glass_slide, GlassSlide, OctScanner, RenderOptions, SlideOrientation, SCAN_RANGE_3MM, SCAN_RANGE_4MM};
use nalgebra::{Isometry3, Vector3};
use perception::distortion::calibrate_distortion;
use perception::Distortion;
use std::sync::OnceLock;
use subretinal::cli::calibration::{
    bench_solver, bench_sphere, calibrate_slide, calibrate_slide_reversal, simulated_slide, simulated_slides, solve_capture, CalibrationSim, Capture,
    MethodReport, Renderer, Solver,
};

const SEED: u64 = 1;

fn sim() -> &'static CalibrationSim {
    static SIM: OnceLock<CalibrationSim> = OnceLock::new();
    // The OCT simulator (devices::oct::render) in the workflow's scene: its T_WO, scan pattern
    // and needle roll.
    SIM.get_or_init(|| CalibrationSim::new(SEED, CalibrationSim::DIMS, Renderer::Devices).expect("simulated calibration scene"))
}

/// Trajectory #1 at the default noise, captured once for the tests that share it.
fn trajectory_1() -> &'static Capture {
    static CAP: OnceLock<Capture> = OnceLock::new();
    CAP.get_or_init(|| sim().capture(1, 0.0, SEED).expect("capture of trajectory #1"))
}

fn solve_all(cap: &Capture) -> Vec<MethodReport> {
    let limits = safety::Limits::builtin();
    let truth = sim().t_ro();
    Solver::ALL.iter().map(|&s| solve_capture(cap, s, &truth, &limits).unwrap_or_else(|e| panic!("{}: {e:#}", s.name())).1).collect()
}

/// The summary of thesis Fig. 4.10 (box plot per method and trajectory), as a table.
fn print_fig_4_10(rows: &[(u8, &Capture, Vec<MethodReport>)]) {
    println!("Fig. 4.10 summary: calibration error e_i (Eq. 4.5), µm; truth = mean |T̂·b − T·b| over the true tips");
    println!(
        "{:>4} {:<7} {:>6} {:>7} {:>7} {:>7} {:>7} {:>7} {:>8} {:>9} {:>10}",
        "traj", "method", "points", "q1", "median", "mean", "q3", "max", "truth", "rot_deg", "rejected"
    );
    for (traj, cap, reports) in rows {
        for r in reports {
            println!(
                "{:>4} {:<7} {:>6} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>8.2} {:>9.4} {:>10}",
                traj,
                r.method.name(),
                r.points,
                r.q1_error_um,
                r.median_error_um,
                r.mean_error_um,
                r.q3_error_um,
                r.max_error_um,
                r.truth_error_um,
                r.rotation_error_deg,
                cap.rejected()
            );
        }
    }
}

#[test]
fn handeye_mean_error_within_5um_on_both_trajectories_for_every_method() {
    let t0 = std::time::Instant::now();
    let cap2 = sim().capture(2, 0.0, SEED).expect("capture of trajectory #2");
    let cap1 = trajectory_1();
    let rows = vec![(1u8, cap1, solve_all(cap1)), (2u8, &cap2, solve_all(&cap2))];
    print_fig_4_10(&rows);
    for (traj, cap, _) in &rows {
        println!("trajectory #{traj}: simulated {:.1} s; wall: render {:.1} s, localize {:.2} s", cap.sim_time_s, cap.render_s, cap.localize_s);
    }
    println!("wall time of the test: {:.1} s", t0.elapsed().as_secs_f64());
    for (traj, cap, reports) in &rows {
        assert!(cap.rejected() <= 2, "trajectory #{traj}: {} of {} volumes rejected", cap.rejected(), cap.robot.len());
        for r in reports {
            assert!(r.mean_error_um <= 5.0, "trajectory #{traj} {}: mean e {:.2} µm > 5 µm", r.method.name(), r.mean_error_um);
            assert!(r.truth_error_um <= 5.0, "trajectory #{traj} {}: T_RO off the truth by {:.2} µm", r.method.name(), r.truth_error_um);
            assert!(r.accepted, "trajectory #{traj} {}: refused by SR-CAL", r.method.name());
        }
    }
}

/// Captures of trajectory #1 at each σ with the methods that could solve (a method without
/// enough localized tips is left out of its row).
fn sweep(sigmas: &[f64]) -> Vec<(f64, usize, Vec<MethodReport>)> {
    let limits = safety::Limits::builtin();
    let truth = sim().t_ro();
    sigmas
        .iter()
        .map(|&sg| {
            let cap = if sg == 0.0 { trajectory_1().clone() } else { sim().capture(1, sg, SEED).expect("capture") };
            let reports = Solver::ALL.iter().filter_map(|&s| solve_capture(&cap, s, &truth, &limits).ok().map(|r| r.1)).collect();
            (sg, cap.rejected(), reports)
        })
        .collect()
}

fn print_sweep(rows: &[(f64, usize, Vec<MethodReport>)]) {
    println!("Fig. 4.11: mean e (µm) [T_RO error vs truth, µm] against B-scan noise σ, trajectory #1");
    print!("{:>5}", "σ");
    for s in Solver::ALL {
        print!(" {:>17}", s.name());
    }
    println!(" {:>9}", "rejected");
    for (sg, rejected, reports) in rows {
        print!("{sg:>5}");
        for s in Solver::ALL {
            match reports.iter().find(|r| r.method == s) {
                Some(r) => print!(" {:>7.2} [{:>7.2}]", r.mean_error_um, r.truth_error_um),
                None => print!(" {:>17}", "no calibration"),
            }
        }
        println!(" {rejected:>9}");
    }
}

/// The ends of the asserted range: no noise and σ 24 (the whole curve, σ 0…40 by 4, is the
/// ignored `noise_sweep_full_0_to_40`).
#[test]
fn noise_sweep_error_within_10um_up_to_sigma_24() {
    let rows = sweep(&[0.0, 24.0]);
    print_sweep(&rows);
    for (sg, rejected, reports) in &rows {
        assert_eq!(reports.len(), Solver::ALL.len(), "σ {sg}: a method could not calibrate");
        // Measured: 0 rejected up to σ = 16 (the full sweep), 4 of 31 at σ = 24.
        assert!(*rejected <= 8, "σ {sg}: {rejected} volumes rejected");
        for r in reports {
            assert!(r.mean_error_um <= 10.0, "σ {sg} {}: mean e {:.2} µm", r.method.name(), r.mean_error_um);
            assert!(r.truth_error_um <= 10.0, "σ {sg} {}: T_RO error {:.2} µm", r.method.name(), r.truth_error_um);
        }
    }
}

/// The whole of Fig. 4.11 (σ = 0…40 by 4); the goal (≤ 10 µm) is only asserted up to σ = 24.
/// Measured: at σ ≥ 32 every volume is rejected by `localize` (no tip), so the marker-free
/// methods have no calibration there; the marker reference (sampled ball points) still does.
#[test]
#[ignore = "extended: 10 more captures (~2 min on 2 cores)"]
fn noise_sweep_full_0_to_40() {
    let sigmas: Vec<f64> = (0..=10).map(|i| 4.0 * i as f64).collect();
    let rows = sweep(&sigmas);
    print_sweep(&rows);
    for (sg, _, reports) in rows.iter().filter(|r| r.0 <= 24.0) {
        assert_eq!(reports.len(), Solver::ALL.len(), "σ {sg}");
        for r in reports {
            assert!(r.mean_error_um <= 10.0, "σ {sg} {}: {:.2} µm", r.method.name(), r.mean_error_um);
        }
    }
}

#[test]
fn outlier_localizations_push_the_residual_over_sr_cal() {
    let limits = safety::Limits::builtin();
    let mut cap = trajectory_1().clone();
    // Three tip localizations 200 µm off (e.g. the tip found on the wrong B-scan cluster).
    for (k, offset) in [(5usize, Vector3::new(200e-6, 0.0, 0.0)), (14, Vector3::new(0.0, 0.0, -200e-6)), (26, Vector3::new(0.0, 200e-6, 0.0))] {
        if let Some(b) = cap.oct[k].as_mut() {
            *b += offset;
        }
    }
    let truth = sim().t_ro();
    for s in [Solver::Svdt, Solver::Qt, Solver::Qkt] {
        let (solution, r) = solve_capture(&cap, s, &truth, &limits).expect("solvable");
        let verdict = safety::check_calibration(&limits, solution.stats.mean, solution.stats.max);
        println!(
            "{} with 3 outliers: mean {:.1} µm, max {:.1} µm (limits {:.1} / {:.1} µm): {}",
            s.name(),
            r.mean_error_um,
            r.max_error_um,
            limits.safety.calibration_max_mean * 1e6,
            limits.safety.calibration_max_max * 1e6,
            if verdict.is_err() { "refused" } else { "ACCEPTED" }
        );
        assert!(verdict.is_err(), "{}: a calibration with 200 µm outliers must be refused", s.name());
        assert!(!r.accepted);
        assert!(solution.stats.max > limits.safety.calibration_max_max);
    }
}

#[test]
fn distortion_calibration_flattens_the_slide() {
    let (volume, truth) = simulated_slide([256, 64, 1024], SEED).expect("simulated slide");
    let r = calibrate_slide(&volume, Some(&truth), "simulated").expect("distortion calibration");
    let e = r.error_pct.expect("simulated truth");
    println!(
        "pivots: x_c {:.3} mm ({:.2} %), z_xc {:.2} mm ({:.2} %), y_c {:.3} mm ({:.2} %), z_yc {:.1} mm ({:.2} %)",
        r.x_c_mm, e[0], r.z_xc_mm, e[1], r.y_c_mm, e[2], r.z_yc_mm, e[3]
    );
    println!(
        "apparent curvature p-v {:.2} µm → {:.2} µm; ideal plane through the estimate {:.2} µm p-v; {:.1} ms",
        r.curvature_pv_before_um,
        r.curvature_pv_after_um,
        r.model_flatness_pv_um.unwrap_or(f64::NAN),
        r.wall_ms
    );
    assert!(r.curvature_pv_before_um > 5.0, "the raw slide must look curved");
    assert!(r.curvature_pv_after_um <= 3.0, "corrected curvature {:.2} µm p-v", r.curvature_pv_after_um);
    assert!(r.model_flatness_pv_um.is_some_and(|f| f <= 3.0), "{:?}", r.model_flatness_pv_um);
}

/// The reversal calibration recovers the simulated pivots within 1 %.
///
/// Why one scan of the ±3 µm slide cannot do it (measured, BENCHMARKS.md "OCT distortion
/// calibration"): the pivots are seen only through the arch a flat surface makes in the raw image,
/// Δx²/(2·z_xc) ≈ 7.4 µm and Δy²/(2·z_yc) ≈ 2.6 µm over the 3 mm field; the slide's own form
/// (±3 µm, wavelengths 3–20 mm) adds a bow of the same order (seed 1: 0.55 m⁻¹ of curvature in y
/// against 1/z_yc = 2.33 m⁻¹, slopes of 8·10⁻⁴ that move the apex by 0.3 mm). One scan cannot
/// tell the two apart: single-scan errors on seeds 1–6 are 3–38 % in y_c or z_yc whatever the
/// detector, while on a perfectly flat slide the same single scan is unbiased with σ(z_yc) =
/// 0.32 % (the noise floor: 0.27 µm RMS per A-scan over 14.5 k inlier A-scans). Turning the slide over
/// inverts its form, turning it 180° inverts its slopes; the four scans of
/// `SlideOrientation::REVERSAL` cancel every form term but the odd–odd ones (twist), which do
/// not bias the pivots. Measured with `subretinal calibrate-oct --reversal [--field-mm 4] --seed N`,
/// seeds 1–6 (256 × 128 × 1024): 4 mm field ≤ 0.46 % (this test, seed 1: x_c 0.02, z_xc 0.02,
/// y_c 0.04, z_yc 0.30 %), 3 mm field ≤ 0.95 % (too little margin to assert).
#[test]
fn distortion_pivots_within_one_percent() {
    let (volumes, truth) = simulated_slides([256, 128, 1024], SCAN_RANGE_4MM, &SlideOrientation::REVERSAL, SEED).expect("simulated slides");
    let r = calibrate_slide_reversal(&volumes, Some(&truth), "simulated").expect("reversal calibration");
    let e = r.error_pct.expect("simulated truth");
    println!(
        "reversal, 4 mm field: x_c {:.3} mm ({:.2} %), z_xc {:.2} mm ({:.2} %), y_c {:.3} mm ({:.2} %), z_yc {:.1} mm ({:.2} %); {:.0} ms",
        r.x_c_mm, e[0], r.z_xc_mm, e[1], r.y_c_mm, e[2], r.z_yc_mm, e[3], r.wall_ms
    );
    assert!(e.iter().all(|&p| p <= 1.0), "{e:?}");
    assert!(r.curvature_pv_after_um <= 3.0, "corrected curvature {:.2} µm p-v", r.curvature_pv_after_um);
}

/// The single-scan limit, both halves: on an ideally flat slide (no form error, full speckle and
/// noise) one 3 mm scan recovers the pivots within 1 % (measured seeds 1–8: |z_yc| ≤ 0.52 %,
/// σ 0.32 %; this test, seed 1: 0.06 / 0.17 / 0.08 / 0.17 %); on the ±3 µm slide the same scan is
/// off by more than 5 % in y_c or z_yc (seed 1: y_c 34.4 %, z_yc 19.0 %), i.e. the slide's form,
/// not resolution or noise, limits one scan.
#[test]
fn single_scan_limit_is_the_slide_form_not_the_noise() {
    let scanner = OctScanner::new([256, 64, 1024], SCAN_RANGE_3MM, Isometry3::identity()).expect("scanner");
    let truth = Distortion::THESIS;
    let options = RenderOptions::default();
    let pct = |d: &Distortion| [d.x_c / truth.x_c, d.z_xc / truth.z_xc, d.y_c / truth.y_c, d.z_yc / truth.z_yc].map(|r| (r - 1.0).abs() * 100.0);
    let flat = render_glass_slide(&GlassSlide { flatness: 0.0, seed: SEED, ..GlassSlide::default() }, &scanner, &options, SEED).expect("flat slide");
    let e_flat = pct(&calibrate_distortion(&flat).expect("flat calibration"));
    let wavy = render_glass_slide(&GlassSlide { seed: SEED, ..GlassSlide::default() }, &scanner, &options, SEED).expect("±3 µm slide");
    let e_wavy = pct(&calibrate_distortion(&wavy).expect("±3 µm calibration"));
    println!("single 3 mm scan, pivot errors (%): ideal flat {e_flat:.3?}, ±3 µm slide {e_wavy:.2?}");
    assert!(e_flat.iter().all(|&p| p <= 1.0), "{e_flat:?}");
    assert!(e_wavy[2].max(e_wavy[3]) > 5.0, "{e_wavy:?}");
}

/// Perception's own fixture scene calibrates as well (the CLI's `--renderer fixture`), so the
/// solvers are checked on two independent renderers.
#[test]
fn fixture_renderer_calibrates_within_5um() {
    let sim = CalibrationSim::new(SEED, CalibrationSim::DIMS, Renderer::Fixture).expect("scene");
    let cap = sim.capture(1, 0.0, SEED).expect("capture");
    let limits = safety::Limits::builtin();
    for s in Solver::ALL {
        let (_, r) = solve_capture(&cap, s, &sim.t_ro(), &limits).unwrap_or_else(|e| panic!("{}: {e:#}", s.name()));
        println!("fixture {}: mean e {:.2} µm, truth {:.2} µm", s.name(), r.mean_error_um, r.truth_error_um);
        assert!(r.mean_error_um <= 5.0 && r.truth_error_um <= 5.0, "{}: {:.2} / {:.2} µm", s.name(), r.mean_error_um, r.truth_error_um);
    }
}

/// Solve time per method (µs, median of 5000) on trajectory #1's 31 points, and the marker's
/// RANSAC sphere fit.
#[test]
#[ignore = "benchmark: prints timings"]
fn bench_solve_time_per_method() {
    let cap = trajectory_1();
    for s in Solver::ALL {
        println!("{:<7} solve: {:.2} µs", s.name(), bench_solver(cap, s, 5000).expect("solvable"));
    }
    println!("RANSAC sphere fit (440 points, 400 iterations): {:.1} µs", bench_sphere(sim(), 200).expect("fit"));
    println!("trajectory #1: simulated {:.1} s, wall render {:.1} s + localize {:.2} s", cap.sim_time_s, cap.render_s, cap.localize_s);
}

/// `calibrate` judges SR-CAL by the limits it is given (`--limits`): the same calibration is
/// accepted under the built-in residual limit and refused under a limit below its residual.
#[test]
fn calibrate_judges_by_the_limits_it_is_given() {
    let run = |extra: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_subretinal"))
            .args(["calibrate", "--trajectory", "1", "--method", "svdt"])
            .args(extra)
            .output()
            .expect("run calibrate");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).lines().find(|l| l.starts_with("SVDT ")).map(str::to_string).expect("the SVDT row")
    };
    assert!(run(&[]).contains("accepted"));
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/specs/limits.toml")).expect("limits");
    let tight: String = text
        .lines()
        .map(|l| if l.starts_with("calibration_max_mean") { "calibration_max_mean = 1.0e-6".to_string() } else { l.to_string() })
        .collect::<Vec<_>>()
        .join("\n");
    let path = std::env::temp_dir().join(format!("subretinal-tight-limits-{}.toml", std::process::id()));
    std::fs::write(&path, tight).expect("write limits");
    let refused = run(&["--limits", path.to_str().expect("utf-8 path")]);
    let _ = std::fs::remove_file(&path);
    assert!(refused.contains("REFUSED"), "{refused}");
}
