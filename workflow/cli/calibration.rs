//! `subretinal calibrate-oct` and `subretinal calibrate` (thesis Ch. 4, SPEC §5.1, §6).
//!
//! `calibrate-oct` calibrates the galvanometer distortion of Eq. 4.1 from a flat glass-slide scan
//! (a NIfTI file, or a simulated slide whose pivots are known, so the error is reported too).
//!
//! `calibrate` runs the marker-free hand-eye calibration on the simulator: a 30G needle held by
//! the robot above the retina near the target, pivoting about the trocar (RCM), is moved along
//! one of the micro-trajectories of SPEC §6; after each step a volume is rendered and the tip
//! localized by [`perception::localize`]; `A' = [R|T]·B` (Eq. 4.3) is solved by SVDT, QT and QKT
//! ([`perception::handeye`]) and the per-point error e_i (Eq. 4.5) reported, with the error of
//! the solved `T_RO` against the simulator's truth `T_RO = T_RW·T_WO`. The marker-based
//! reference (a 0.5 mm steel ball on the tip, RANSAC sphere fit) uses points sampled on the
//! ball's visible half-sphere — the OCT simulator does not render a ball.

use anyhow::{Context, Result};
use devices::oct::{
    render, render_glass_slide, GalvoDistortion, GlassSlide, NeedleState, OctFault, OctScanner, RenderOptions, SlideOrientation, SCAN_RANGE_3MM, SCAN_RANGE_4MM,
};
use devices::{EyeModel, EyeParams, MotorVector, RobotGeometry, RobotParams};
use nalgebra::{Isometry3, Point3, SMatrix, SVector, Vector3};
use perception::distortion::{calibrate_distortion, calibrate_distortion_reversal, correct, detect_slide_surface};
use perception::geometry::SplitMix64;
use perception::handeye::{self, fit_sphere_ransac, transform_error, ErrorStats, HandEyeSolution, Method};
use perception::micro_trajectory::micro_trajectory;
use perception::shape::NeedlePose as ShapePose;
use perception::synthetic::{Background, Scene};
use perception::{localize, Distortion, LocalizeOptions, NeedleModel, Volume};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

mod distortion;
mod scene;

pub use distortion::*;
pub use scene::*;

// ---------------------------------------------------------------------------------------------
// calibrate (hand-eye)
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateArgs {
    /// Micro-trajectory of SPEC §6: 1 = 10 × 20 µm in X, then Z, then Y; 2 = zigzag of
    /// 5 × 20 µm in X, Z, Y, repeated.
    #[arg(long, default_value_t = 1)]
    pub trajectory: u8,
    /// The solver, or all of them.
    #[arg(long, value_enum, ignore_case = true, default_value_t = MethodChoice::All)]
    pub method: MethodChoice,
    /// Gaussian noise σ (grey levels) added to every B-scan.
    #[arg(long, conflicts_with = "noise_sweep")]
    pub noise: Option<f64>,
    /// Noise sweep FROM:TO:STEP (thesis Fig. 4.11: 0:40:4).
    #[arg(long)]
    pub noise_sweep: Option<String>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long)]
    pub json: bool,
    /// Write the sweep's error-vs-σ plot (Fig. 4.11 style) as SVG.
    #[arg(long)]
    pub svg: Option<PathBuf>,
    /// Time each solver (µs per solve, median of many runs) on the captured points.
    #[arg(long)]
    pub bench: bool,
    /// Volume renderer: `devices` (the OCT simulator, devices::oct::render, in the workflow's
    /// scene) or `fixture` (perception's synthetic scene generator).
    #[arg(long, value_enum, ignore_case = true, default_value_t = Renderer::Devices)]
    pub renderer: Renderer,
}

/// `calibrate --method`: one solver or all.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodChoice {
    Svdt,
    Qt,
    Qkt,
    Marker,
    All,
}

impl MethodChoice {
    pub fn solvers(self) -> Vec<Solver> {
        match self {
            MethodChoice::Svdt => vec![Solver::Svdt],
            MethodChoice::Qt => vec![Solver::Qt],
            MethodChoice::Qkt => vec![Solver::Qkt],
            MethodChoice::Marker => vec![Solver::Marker],
            MethodChoice::All => Solver::ALL.to_vec(),
        }
    }
}

/// Which renderer makes the calibration volumes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Renderer {
    /// `perception::synthetic::Scene`: the needle posed in O by the simulator's truth, the
    /// Table 4.1 distortion, speckle and additive noise.
    Fixture,
    /// `devices::oct::render` of the simulated eye.
    Devices,
}

/// A solver choice of the CLI: the three marker-free methods or the marker-based reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Solver {
    Svdt,
    Qt,
    Qkt,
    /// Ball centres (RANSAC sphere fit), solved by SVDT.
    Marker,
}

impl Solver {
    pub const ALL: [Solver; 4] = [Solver::Svdt, Solver::Qt, Solver::Qkt, Solver::Marker];

    pub fn name(self) -> &'static str {
        match self {
            Solver::Svdt => "SVDT",
            Solver::Qt => "QT",
            Solver::Qkt => "QKT",
            Solver::Marker => "marker",
        }
    }
}

/// One method's result on one capture.
#[derive(Debug, Clone, Serialize)]
pub struct MethodReport {
    pub method: Solver,
    pub points: usize,
    pub mean_error_um: f64,
    pub max_error_um: f64,
    pub median_error_um: f64,
    pub q1_error_um: f64,
    pub q3_error_um: f64,
    /// Rotation matrix R (rows) and translation T (mm) of Eq. 4.4.
    pub rotation: [[f64; 3]; 3],
    pub translation_mm: [f64; 3],
    /// Against the simulator's truth T_RO: rotation angle (deg), translation (µm) and the mean
    /// distance (µm) at which the solved and true transforms map the true tip track.
    pub rotation_error_deg: f64,
    pub translation_error_um: f64,
    pub truth_error_um: f64,
    /// Whether safety::check_calibration (SR-CAL) accepts the residual.
    pub accepted: bool,
    pub solve_us: f64,
}

/// Solve `solver` on a capture.
pub fn solve_capture(cap: &Capture, solver: Solver, truth: &Isometry3<f64>, limits: &safety::Limits) -> Result<(HandEyeSolution, MethodReport)> {
    let (b, a) = match solver {
        Solver::Marker => cap.marker_pairs(),
        _ => cap.tip_pairs(),
    };
    let method = match solver {
        Solver::Svdt | Solver::Marker => Method::Svdt,
        Solver::Qt => Method::Qt,
        Solver::Qkt => Method::Qkt,
    };
    let t0 = Instant::now();
    let s = handeye::solve(method, &b, &a).with_context(|| format!("{} calibration", solver.name()))?;
    let solve_us = t0.elapsed().as_secs_f64() * 1e6;
    let (angle, dt, truth_err) = transform_error(&s.transform, truth, &cap.truth_oct);
    let r = s.rotation_matrix();
    let t = s.transform.translation.vector * 1e3;
    let st: ErrorStats = s.stats;
    let report = MethodReport {
        method: solver,
        points: b.len(),
        mean_error_um: st.mean * 1e6,
        max_error_um: st.max * 1e6,
        median_error_um: st.median * 1e6,
        q1_error_um: st.q1 * 1e6,
        q3_error_um: st.q3 * 1e6,
        rotation: [0, 1, 2].map(|i| [0, 1, 2].map(|j| r[(i, j)])),
        translation_mm: [t.x, t.y, t.z],
        rotation_error_deg: angle.to_degrees(),
        translation_error_um: dt * 1e6,
        truth_error_um: truth_err * 1e6,
        accepted: safety::check_calibration(limits, st.mean, st.max).is_ok(),
        solve_us,
    };
    Ok((s, report))
}

/// Median solve time (µs) of `solver` on the capture's points over `runs` runs.
pub fn bench_solver(cap: &Capture, solver: Solver, runs: usize) -> Result<f64> {
    let (b, a) = match solver {
        Solver::Marker => cap.marker_pairs(),
        _ => cap.tip_pairs(),
    };
    let method = match solver {
        Solver::Qt => Method::Qt,
        Solver::Qkt => Method::Qkt,
        _ => Method::Svdt,
    };
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let t0 = Instant::now();
        let s = handeye::solve(method, &b, &a)?;
        std::hint::black_box(&s);
        times.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    Ok(perception::stats::median(&times).unwrap_or(f64::NAN))
}

/// Median time (µs) of one RANSAC sphere fit of the marker reference.
pub fn bench_sphere(sim: &CalibrationSim, runs: usize) -> Result<f64> {
    let mut rng = SplitMix64::new(5);
    let pts = sim.marker_points(&Vector3::new(1.5e-3, 1.5e-3, 0.6e-3), 0.0, &mut rng);
    let mut times = Vec::with_capacity(runs);
    for k in 0..runs.max(1) {
        let t0 = Instant::now();
        let s = fit_sphere_ransac(&pts, BALL_RADIUS, 6e-6, k as u64)?;
        std::hint::black_box(&s);
        times.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    Ok(perception::stats::median(&times).unwrap_or(f64::NAN))
}

/// Parse FROM:TO:STEP.
pub fn parse_sweep(text: &str) -> Result<Vec<f64>> {
    let parts: Vec<f64> =
        text.split(':').map(|p| p.trim().parse::<f64>().with_context(|| format!("{p:?} in {text:?} is not a number"))).collect::<Result<_>>()?;
    let [from, to, step] = parts[..] else { crate::bail_input!("noise sweep must be FROM:TO:STEP, got {text:?}") };
    if !(from.is_finite() && to.is_finite() && step.is_finite() && step > 0.0 && from >= 0.0 && to >= from && to <= 128.0) {
        crate::bail_input!("noise sweep {text:?}: need 0 <= FROM <= TO <= 128 and STEP > 0");
    }
    let n = ((to - from) / step + 1e-9).floor() as usize;
    Ok((0..=n).map(|i| from + i as f64 * step).collect())
}

/// Hand-written SVG of the sweep: calibration error (µm) vs σ, one polyline per method.
pub fn sweep_svg(sigmas: &[f64], rows: &[(Solver, Vec<Option<f64>>)], title: &str) -> String {
    let (w, h, left, right, top, bottom) = (640.0, 400.0, 60.0, 130.0, 40.0, 50.0);
    let xmax = sigmas.iter().copied().fold(1.0, f64::max);
    let ymax = rows.iter().flat_map(|(_, v)| v.iter().flatten().copied()).fold(5.0, f64::max) * 1.1;
    let px = |s: f64| left + (w - left - right) * s / xmax;
    let py = |e: f64| h - bottom - (h - top - bottom) * e / ymax;
    let colours = ["#1f77b4", "#d62728", "#2ca02c", "#7f7f7f"];
    let mut s = format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{}\" y=\"20\" text-anchor=\"middle\" font-size=\"14\">{title}</text>\n", w / 2.0);
    s += &format!(
        "<line x1=\"{left}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"black\"/>\n<line x1=\"{left}\" y1=\"{top}\" x2=\"{left}\" y2=\"{}\" stroke=\"black\"/>\n",
        h - bottom,
        w - right,
        h - bottom,
        h - bottom
    );
    for &sg in sigmas {
        s += &format!("<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{sg}</text>\n", px(sg), h - bottom + 16.0);
    }
    let ticks = 5;
    for i in 0..=ticks {
        let e = ymax * i as f64 / ticks as f64;
        s += &format!(
            "<text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{e:.1}</text>\n<line x1=\"{left}\" y1=\"{:.1}\" x2=\"{}\" y2=\"{:.1}\" stroke=\"#ddd\"/>\n",
            left - 6.0,
            py(e) + 4.0,
            py(e),
            w - right,
            py(e)
        );
    }
    s += &format!("<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">noise σ (grey levels)</text>\n", (left + w - right) / 2.0, h - 12.0);
    s += &format!(
        "<text x=\"16\" y=\"{}\" transform=\"rotate(-90 16 {})\" text-anchor=\"middle\">mean error e (µm)</text>\n",
        (top + h - bottom) / 2.0,
        (top + h - bottom) / 2.0
    );
    for (i, (solver, values)) in rows.iter().enumerate() {
        let c = colours[i % colours.len()];
        let pts: Vec<String> = sigmas.iter().zip(values).filter_map(|(sg, v)| v.map(|e| format!("{:.1},{:.1}", px(*sg), py(e)))).collect();
        s += &format!("<polyline fill=\"none\" stroke=\"{c}\" stroke-width=\"2\" points=\"{}\"/>\n", pts.join(" "));
        for p in &pts {
            let (x, y) = p.split_once(',').unwrap_or(("0", "0"));
            s += &format!("<circle cx=\"{x}\" cy=\"{y}\" r=\"3\" fill=\"{c}\"/>\n");
        }
        let ly = top + 10.0 + 18.0 * i as f64;
        s += &format!(
            "<line x1=\"{}\" y1=\"{ly}\" x2=\"{}\" y2=\"{ly}\" stroke=\"{c}\" stroke-width=\"2\"/><text x=\"{}\" y=\"{}\">{}</text>\n",
            w - right + 10.0,
            w - right + 30.0,
            w - right + 36.0,
            ly + 4.0,
            solver.name()
        );
    }
    s += "</svg>\n";
    s
}

#[derive(Debug, Serialize)]
struct RunReport {
    trajectory: u8,
    noise_sigma: f64,
    volumes: usize,
    rejected_volumes: usize,
    sim_time_s: f64,
    wall_s: f64,
    render_s: f64,
    localize_s: f64,
    truth_rotation: [[f64; 3]; 3],
    truth_translation_mm: [f64; 3],
    methods: Vec<MethodReport>,
    errors: Vec<String>,
}

fn run_once(sim: &CalibrationSim, args: &CalibrateArgs, solvers: &[Solver], sigma: f64, limits: &safety::Limits) -> Result<(RunReport, Capture)> {
    let t0 = Instant::now();
    let cap = sim.capture(args.trajectory, sigma, args.seed)?;
    let truth = sim.t_ro();
    let mut methods = Vec::new();
    let mut errors = Vec::new();
    for &solver in solvers {
        match solve_capture(&cap, solver, &truth, limits) {
            Ok((_, mut r)) => {
                if args.bench {
                    r.solve_us = bench_solver(&cap, solver, 2000)?;
                }
                methods.push(r);
            }
            Err(e) => errors.push(format!("{}: {e:#}", solver.name())),
        }
    }
    let rt = truth.rotation.to_rotation_matrix().into_inner();
    let tt = truth.translation.vector * 1e3;
    Ok((
        RunReport {
            trajectory: args.trajectory,
            noise_sigma: sigma,
            volumes: cap.robot.len(),
            rejected_volumes: cap.rejected(),
            sim_time_s: cap.sim_time_s,
            wall_s: t0.elapsed().as_secs_f64(),
            render_s: cap.render_s,
            localize_s: cap.localize_s,
            truth_rotation: [0, 1, 2].map(|i| [0, 1, 2].map(|j| rt[(i, j)])),
            truth_translation_mm: [tt.x, tt.y, tt.z],
            methods,
            errors,
        },
        cap,
    ))
}

fn print_run(r: &RunReport) {
    println!(
        "hand-eye calibration, trajectory #{}, noise σ {}: {} volumes ({} rejected), simulated {:.1} s, wall {:.1} s (render {:.1} s, localize {:.1} s)",
        r.trajectory, r.noise_sigma, r.volumes, r.rejected_volumes, r.sim_time_s, r.wall_s, r.render_s, r.localize_s
    );
    println!(
        "{:<7} {:>6} {:>13} {:>12} {:>10} {:>11} {:>12} {:>13} {:>9} {:>9}",
        "method", "points", "mean_error_um", "max_error_um", "median_um", "rot_err_deg", "trans_err_um", "truth_err_um", "SR-CAL", "solve_us"
    );
    for m in &r.methods {
        println!(
            "{:<7} {:>6} {:>13.2} {:>12.2} {:>10.2} {:>11.4} {:>12.1} {:>13.2} {:>9} {:>9.1}",
            m.method_name(),
            m.points,
            m.mean_error_um,
            m.max_error_um,
            m.median_error_um,
            m.rotation_error_deg,
            m.translation_error_um,
            m.truth_error_um,
            if m.accepted { "accepted" } else { "REFUSED" },
            m.solve_us
        );
    }
    for m in &r.methods {
        println!(
            "{} transform T_RO: R = [{}], T = [{:.4}, {:.4}, {:.4}] mm",
            m.method_name(),
            m.rotation.iter().map(|row| format!("[{:+.5}, {:+.5}, {:+.5}]", row[0], row[1], row[2])).collect::<Vec<_>>().join(", "),
            m.translation_mm[0],
            m.translation_mm[1],
            m.translation_mm[2]
        );
    }
    let t = &r.truth_rotation;
    println!(
        "truth  T_RO: R = [[{:+.5}, {:+.5}, {:+.5}], [{:+.5}, {:+.5}, {:+.5}], [{:+.5}, {:+.5}, {:+.5}]], T = [{:.4}, {:.4}, {:.4}] mm",
        t[0][0],
        t[0][1],
        t[0][2],
        t[1][0],
        t[1][1],
        t[1][2],
        t[2][0],
        t[2][1],
        t[2][2],
        r.truth_translation_mm[0],
        r.truth_translation_mm[1],
        r.truth_translation_mm[2]
    );
    for e in &r.errors {
        println!("failed: {e}");
    }
}

impl MethodReport {
    pub fn method_name(&self) -> &'static str {
        self.method.name()
    }
}

/// `subretinal calibrate`, judged against the SR-CAL limits of `limits` (`--limits`).
pub fn calibrate_cli(args: &CalibrateArgs, limits: &safety::Limits) -> Result<()> {
    let solvers = args.method.solvers();
    micro_trajectory(args.trajectory, [1.0; 3]).map_err(|e| crate::input_error!("{e}"))?;
    let sim = CalibrationSim::new(args.seed, CalibrationSim::DIMS, args.renderer)?;
    if let Some(sweep) = &args.noise_sweep {
        let sigmas = parse_sweep(sweep)?;
        let mut runs = Vec::new();
        for &sg in &sigmas {
            let (r, _) = run_once(&sim, args, &solvers, sg, limits)?;
            if !args.json {
                eprintln!("σ {sg}: done in {:.1} s", r.wall_s);
            }
            runs.push(r);
        }
        let rows: Vec<(Solver, Vec<Option<f64>>)> =
            solvers.iter().map(|&s| (s, runs.iter().map(|r| r.methods.iter().find(|m| m.method == s).map(|m| m.mean_error_um)).collect())).collect();
        if let Some(path) = &args.svg {
            std::fs::write(path, sweep_svg(&sigmas, &rows, &format!("Hand-eye calibration error vs B-scan noise, trajectory #{}", args.trajectory)))
                .with_context(|| format!("writing {}", path.display()))?;
        }
        if args.json {
            println!("{}", serde_json::to_string_pretty(&runs)?);
            return Ok(());
        }
        println!("noise sweep, trajectory #{}: mean error e (µm) [truth error µm]", args.trajectory);
        print!("{:>6}", "σ");
        for s in &solvers {
            print!(" {:>18}", s.name());
        }
        println!(" {:>9}", "rejected");
        for r in &runs {
            print!("{:>6}", r.noise_sigma);
            for s in &solvers {
                match r.methods.iter().find(|m| m.method == *s) {
                    Some(m) => print!(" {:>8.2} [{:>7.2}]", m.mean_error_um, m.truth_error_um),
                    None => print!(" {:>18}", "failed"),
                }
            }
            println!(" {:>9}", r.rejected_volumes);
        }
        if let Some(path) = &args.svg {
            println!("plot written to {}", path.display());
        }
        return Ok(());
    }
    let sigma = args.noise.unwrap_or(0.0);
    if !(sigma.is_finite() && (0.0..=128.0).contains(&sigma)) {
        crate::bail_input!("--noise must be in [0, 128] grey levels");
    }
    let (r, _) = run_once(&sim, args, &solvers, sigma, limits)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print_run(&r);
        if args.bench {
            println!("RANSAC sphere fit (marker reference): {:.1} µs", bench_sphere(&sim, 200)?);
        }
    }
    if let Some(path) = &args.svg {
        let rows: Vec<(Solver, Vec<Option<f64>>)> = r.methods.iter().map(|m| (m.method, vec![Some(m.mean_error_um)])).collect();
        std::fs::write(path, sweep_svg(&[sigma], &rows, "Hand-eye calibration error")).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
