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

// ---------------------------------------------------------------------------------------------
// calibrate-oct
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateOctArgs {
    /// Raw NIfTI scans of a flat glass slide: one (single-scan calibration) or four, in the
    /// reversal orientations (as placed, turned 180° about z, turned over about y, turned over
    /// about x). Without files a simulated slide is rendered.
    pub files: Vec<PathBuf>,
    #[arg(long)]
    pub json: bool,
    /// Seed of the simulated slide's speckle and flatness error.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Simulated slide: scan it in the four reversal orientations and calibrate from all four
    /// (cancels the slide's own ±3 µm form; needed for pivots within 1 %).
    #[arg(long)]
    pub reversal: bool,
    /// Simulated slide: lateral scan range, 3 or 4 mm.
    #[arg(long, default_value_t = 3)]
    pub field_mm: u8,
}

/// The result of a distortion calibration (mm, µm and % at the edges only).
#[derive(Debug, Clone, Serialize)]
pub struct OctCalibrationReport {
    pub source: String,
    /// Number of slide scans used (1, or 4 for the reversal calibration).
    pub scans: usize,
    pub x_c_mm: f64,
    pub z_xc_mm: f64,
    pub y_c_mm: f64,
    pub z_yc_mm: f64,
    /// Only for a simulated slide: |estimate − truth| / truth per parameter (%).
    pub error_pct: Option<[f64; 4]>,
    /// Apparent curvature of the slide (peak-to-valley of the quadratic part of a quadric fitted
    /// to the detected top surface over the field), raw and after Eq. 4.1 with the calibration
    /// (first scan).
    pub curvature_pv_before_um: f64,
    pub curvature_pv_after_um: f64,
    /// Only for a simulated slide: peak-to-valley of an ideally flat plane seen through the
    /// true distortion and corrected with the estimated one (the model's residual).
    pub model_flatness_pv_um: Option<f64>,
    pub wall_ms: f64,
}

/// Raw top surface of a slide per A-scan (sub-voxel line fit), as raw positions.
fn slide_surface_raw(volume: &Volume) -> Vec<Vector3<f64>> {
    detect_slide_surface(volume)
}

/// Peak-to-valley (m) over the points' lateral extent of the quadratic part of the quadric
/// z = c0 + c1 x + c2 y + c3 x² + c4 y² + c5 xy fitted by least squares.
fn curvature_pv(points: &[Vector3<f64>]) -> Option<f64> {
    if points.len() < 12 {
        return None;
    }
    let n = points.len() as f64;
    let (mx, my) = (points.iter().map(|p| p.x).sum::<f64>() / n, points.iter().map(|p| p.y).sum::<f64>() / n);
    let row = |p: &Vector3<f64>| {
        let (x, y) = ((p.x - mx) * 1e3, (p.y - my) * 1e3);
        SVector::<f64, 6>::from([1.0, x, y, x * x, y * y, x * y])
    };
    let mut ata = SMatrix::<f64, 6, 6>::zeros();
    let mut atb = SVector::<f64, 6>::zeros();
    for p in points {
        let r = row(p);
        ata += r * r.transpose();
        atb += r * p.z;
    }
    let c = ata.lu().solve(&atb)?;
    let (lo, hi) = points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
        let r = row(p);
        let q = c[3] * r[3] + c[4] * r[4] + c[5] * r[5];
        (lo.min(q), hi.max(q))
    });
    Some(hi - lo)
}

/// Calibrate the distortion of a slide volume and measure the curvature before and after.
pub fn calibrate_slide(volume: &Volume, truth: Option<&Distortion>, source: &str) -> Result<OctCalibrationReport> {
    let t0 = Instant::now();
    let d = calibrate_distortion(volume).context("distortion calibration failed")?;
    let wall_ms = t0.elapsed().as_secs_f64() * 1e3;
    report(volume, 1, d, truth, source, wall_ms)
}

/// Calibrate from four slide scans in the reversal orientations
/// ([`perception::distortion::calibrate_distortion_reversal`]); curvature on the first scan.
pub fn calibrate_slide_reversal(volumes: &[Volume], truth: Option<&Distortion>, source: &str) -> Result<OctCalibrationReport> {
    let t0 = Instant::now();
    let d = calibrate_distortion_reversal(volumes).context("reversal distortion calibration failed")?;
    let wall_ms = t0.elapsed().as_secs_f64() * 1e3;
    let first = volumes.first().context("no slide scans")?;
    report(first, volumes.len(), d, truth, source, wall_ms)
}

fn report(volume: &Volume, scans: usize, d: Distortion, truth: Option<&Distortion>, source: &str, wall_ms: f64) -> Result<OctCalibrationReport> {
    let raw = slide_surface_raw(volume);
    let corrected: Vec<Vector3<f64>> = raw.iter().map(|p| correct(&d, p)).collect();
    let before = curvature_pv(&raw).context("too few slide surface points to measure the curvature")?;
    let after = curvature_pv(&corrected).context("too few slide surface points to measure the curvature")?;
    let (error_pct, model_flatness_pv_um) = match truth {
        Some(t) => {
            let pct = |e: f64, t: f64| (e - t).abs() / t.abs() * 100.0;
            let g = GalvoDistortion::new(*t);
            let [nx, ny, _] = volume.dims;
            let [sx, sy, _] = volume.voxel_size;
            let depth = 0.3e-3;
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for iy in (0..ny).step_by(4) {
                for ix in (0..nx).step_by(4) {
                    let raw = g.raw_from_true(&Vector3::new(ix as f64 * sx, iy as f64 * sy, depth));
                    let z = correct(&d, &raw).z;
                    lo = lo.min(z);
                    hi = hi.max(z);
                }
            }
            (Some([pct(d.x_c, t.x_c), pct(d.z_xc, t.z_xc), pct(d.y_c, t.y_c), pct(d.z_yc, t.z_yc)]), Some((hi - lo) * 1e6))
        }
        None => (None, None),
    };
    Ok(OctCalibrationReport {
        source: source.to_string(),
        scans,
        x_c_mm: d.x_c * 1e3,
        z_xc_mm: d.z_xc * 1e3,
        y_c_mm: d.y_c * 1e3,
        z_yc_mm: d.z_yc * 1e3,
        error_pct,
        curvature_pv_before_um: before * 1e6,
        curvature_pv_after_um: after * 1e6,
        model_flatness_pv_um,
        wall_ms,
    })
}

/// Render the simulated glass slide (26 × 76 × 1 mm, ±3 µm flatness, thesis §4.3.1) through the
/// Table 4.1 distortion, over the 3 × 3 mm field.
pub fn simulated_slide(dims: [usize; 3], seed: u64) -> Result<(Volume, Distortion)> {
    let (mut volumes, truth) = simulated_slides(dims, SCAN_RANGE_3MM, &[SlideOrientation::AsPlaced], seed)?;
    Ok((volumes.remove(0), truth))
}

/// The simulated slide scanned once per orientation (`SlideOrientation::REVERSAL` for the
/// reversal calibration) over `scan_range` (3 or 4 mm; the pivots keep their place relative to
/// the field centre, `GalvoDistortion::thesis_for_field`). Each scan has its own speckle seed.
pub fn simulated_slides(dims: [usize; 3], scan_range: [f64; 3], orientations: &[SlideOrientation], seed: u64) -> Result<(Vec<Volume>, Distortion)> {
    let scanner = OctScanner::new(dims, scan_range, Isometry3::identity())?;
    let galvo = GalvoDistortion::thesis_for_field(scan_range);
    let options = RenderOptions { distortion: Some(galvo), ..RenderOptions::default() };
    let volumes = orientations
        .iter()
        .enumerate()
        .map(|(k, &orientation)| {
            let slide = GlassSlide { seed, orientation, ..GlassSlide::default() };
            render_glass_slide(&slide, &scanner, &options, seed ^ ((k as u64) << 32))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((volumes, galvo.params))
}

pub fn calibrate_oct_cli(args: &CalibrateOctArgs) -> Result<()> {
    let report = match args.files.len() {
        1 => {
            let path = &args.files[0];
            let volume = perception::io::read_nifti(path).with_context(|| format!("reading {}", path.display()))?;
            calibrate_slide(&volume, None, &path.display().to_string())?
        }
        4 => {
            let volumes = args
                .files
                .iter()
                .map(|path| perception::io::read_nifti(path).with_context(|| format!("reading {}", path.display())))
                .collect::<Result<Vec<_>>>()?;
            calibrate_slide_reversal(&volumes, None, &format!("{} reversal scans", volumes.len()))?
        }
        0 => {
            let range = match args.field_mm {
                3 => SCAN_RANGE_3MM,
                4 => SCAN_RANGE_4MM,
                other => crate::bail_input!("--field-mm must be 3 or 4, not {other}"),
            };
            let dims = [256, if args.reversal { 128 } else { 64 }, 1024];
            let source = format!("simulated glass slide (±3 µm flatness, Table 4.1 pivots, {} mm field)", args.field_mm);
            if args.reversal {
                let (volumes, truth) = simulated_slides(dims, range, &SlideOrientation::REVERSAL, args.seed)?;
                calibrate_slide_reversal(&volumes, Some(&truth), &format!("{source}, 4 reversal scans"))?
            } else {
                let (volumes, truth) = simulated_slides(dims, range, &[SlideOrientation::AsPlaced], args.seed)?;
                calibrate_slide(&volumes[0], Some(&truth), &source)?
            }
        }
        n => crate::bail_input!("calibrate-oct takes one slide scan or four reversal scans, not {n}"),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!("distortion calibration from {} ({} scan{})", report.source, report.scans, if report.scans == 1 { "" } else { "s" });
    println!("  x_c  = {:9.3} mm", report.x_c_mm);
    println!("  z_xc = {:9.3} mm", report.z_xc_mm);
    println!("  y_c  = {:9.3} mm", report.y_c_mm);
    println!("  z_yc = {:9.3} mm", report.z_yc_mm);
    if let Some(e) = report.error_pct {
        println!("  error vs simulated pivots: x_c {:.2} %, z_xc {:.2} %, y_c {:.2} %, z_yc {:.2} %", e[0], e[1], e[2], e[3]);
    }
    println!("  apparent curvature p-v: {:.2} µm raw → {:.2} µm corrected", report.curvature_pv_before_um, report.curvature_pv_after_um);
    if let Some(f) = report.model_flatness_pv_um {
        println!("  ideal flat plane corrected with the estimate: {f:.2} µm p-v");
    }
    println!("  calibration wall time {:.1} ms", report.wall_ms);
    Ok(())
}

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

/// The simulated scene of the calibration: eye, scanner, needle, robot and the truth `T_RO`.
#[derive(Debug, Clone)]
pub struct CalibrationSim {
    pub eye: EyeModel,
    pub scanner: OctScanner,
    pub needle: NeedleModel,
    pub geometry: RobotGeometry,
    /// `T_WR` (robot mount pose).
    pub t_wr: Isometry3<f64>,
    /// The RCM (trocar) in W.
    pub rcm_w: Vector3<f64>,
    /// Start tip in R.
    pub start_r: Vector3<f64>,
    /// Signs of the R.x, R.y, R.z steps that move the tip away from the retina.
    pub signs: [f64; 3],
    pub seed: u64,
    pub renderer: Renderer,
    /// The robot's encoder resolution (m, `specs/robot.toml` `motors.encoder_resolution`): the
    /// motors are quantized to it.
    pub encoder_resolution: f64,
}

/// One captured micro-trajectory.
#[derive(Debug, Clone, Default)]
pub struct Capture {
    /// Robot tip positions A' (frame R, from the forward kinematics of the encoder readings).
    pub robot: Vec<Vector3<f64>>,
    /// Localized OCT tips B (frame O), None where the volume was rejected.
    pub oct: Vec<Option<Vector3<f64>>>,
    /// True tips (frame O).
    pub truth_oct: Vec<Vector3<f64>>,
    /// Marker-ball centres (frame O) by RANSAC sphere fit, None where the fit failed.
    pub marker: Vec<Option<Vector3<f64>>>,
    /// Simulated procedure time (s): motion, settling and acquisitions.
    pub sim_time_s: f64,
    /// Wall time of rendering and of localization (s).
    pub render_s: f64,
    pub localize_s: f64,
}

impl Capture {
    /// Pairs (B, A') of the accepted localizations.
    pub fn tip_pairs(&self) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
        self.oct.iter().zip(&self.robot).filter_map(|(b, a)| b.map(|b| (b, *a))).unzip()
    }

    pub fn marker_pairs(&self) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
        self.marker.iter().zip(&self.robot).filter_map(|(b, a)| b.map(|b| (b, *a))).unzip()
    }

    pub fn rejected(&self) -> usize {
        self.oct.iter().filter(|b| b.is_none()).count()
    }
}

/// Largest vitreous noise σ (grey levels) at which a calibration volume is still localized.
pub const CALIBRATION_MAX_NOISE_SIGMA: f64 = 48.0;

/// Marker ball radius (0.5 mm diameter, thesis §4.4).
pub const BALL_RADIUS: f64 = 0.25e-3;

impl CalibrationSim {
    /// Volume size of the simulated calibration: the 3 × 3 × 2 mm field at 512 × 96 × 512.
    pub const DIMS: [usize; 3] = [512, 96, 512];

    /// Elevation of the needle against the B-scan plane's lateral axes in the fixture's frame O
    /// (the fixture's default scene; its segmentation handles up to about 25°).
    pub const FIXTURE_ELEVATION_DEG: f64 = 15.7;

    /// The scene for `renderer`. The needle pivots about the trocar (RCM). With the `devices`
    /// renderer it is the workflow's scene: `engine::oct_frame`, the image estimator's scan
    /// pattern (B-scans across the needle) and needle roll (bevel away from the microscope), the
    /// steep trocar → target approach. With the `fixture` the view axis is tilted toward the
    /// needle so that it descends at [`Self::FIXTURE_ELEVATION_DEG`] in O (the fixture's
    /// segmentation handles up to about 25°) and its cross-sections are in the B-scans.
    pub fn new(seed: u64, dims: [usize; 3], renderer: Renderer) -> Result<Self> {
        let eye = EyeModel::new(EyeParams::builtin(), seed);
        let params = RobotParams::builtin();
        let geometry = RobotGeometry::from_params(&params);
        let t_wr = params.mount_pose();
        let rcm_w = eye.trocar();
        let target = eye.target_on_ilm();
        let n = (target - rcm_w).normalize();
        let down = Vector3::new(0.0, 0.0, -1.0);
        let view = match renderer {
            Renderer::Devices => down,
            Renderer::Fixture => {
                let u = (down - n * n.dot(&down)).try_normalize(1e-9).context("needle axis parallel to the microscope axis")?;
                let a = Self::FIXTURE_ELEVATION_DEG.to_radians();
                u * a.cos() + n * a.sin()
            }
        };
        // O.x across the needle, so O.y runs along it; the needle points toward −O.y.
        let mut hint = n.cross(&view);
        if view.cross(&hint).dot(&n) > 0.0 {
            hint = -hint;
        }
        let mut scanner = match renderer {
            // The workflow's own scene: its T_WO and the scan pattern the image estimator uses
            // (B-scans across the nominal approach), so the CLI calibrates what a run calibrates.
            Renderer::Devices => {
                let t_wo = crate::engine::oct_frame(&eye, SCAN_RANGE_3MM);
                let approach_o = t_wo.inverse_transform_vector(&crate::scan_plan::nominal_approach(&eye));
                let pattern = crate::scan_plan::scan_pattern_in_o(&-approach_o, SCAN_RANGE_3MM);
                OctScanner::new(dims, SCAN_RANGE_3MM, t_wo * pattern)?
            }
            Renderer::Fixture => OctScanner::centred_on_looking(&target, &view, &hint, dims, SCAN_RANGE_3MM)?,
        };
        if renderer == Renderer::Fixture {
            // The fixture's segmentation wants the needle well inside the range: ILM at 1.4 mm.
            let shift = 1.4e-3 - dims[2] as f64 / 3.0 * scanner.voxel_size()[2];
            scanner.pose_wo.translation.vector -= scanner.pose_wo.rotation * Vector3::new(0.0, 0.0, shift);
        }
        let up_w = scanner.up_w();
        // Start 200 µm above the ILM, near the target.
        let start_w = target + up_w * 200e-6 - scanner.pose_wo.rotation * Vector3::new(100e-6, -100e-6, 0.0);
        let start_r = t_wr.inverse_transform_point(&Point3::from(start_w)).coords;
        let signs = [Vector3::x(), Vector3::y(), Vector3::z()].map(|e| if (t_wr.rotation * e).dot(&up_w) >= -1e-3 { 1.0 } else { -1.0 });
        let needle = NeedleModel::builtin("30g").context("built-in 30G needle model missing")?;
        let encoder_resolution = params.motors.encoder_resolution;
        Ok(Self { eye, scanner, needle, geometry, t_wr, rcm_w, start_r, signs, seed, renderer, encoder_resolution })
    }

    /// The truth `T_RO = T_RW·T_WO`.
    pub fn t_ro(&self) -> Isometry3<f64> {
        self.t_wr.inverse() * self.scanner.pose_wo
    }

    /// Motors for a tip at `tip_r` (frame R) with the needle through the RCM, quantized to the
    /// encoder resolution.
    fn motors_for(&self, tip_r: &Vector3<f64>) -> Result<MotorVector> {
        let rcm_r = self.t_wr.inverse_transform_point(&Point3::from(self.rcm_w)).coords;
        let axis = (tip_r - rcm_r).normalize();
        let m = self.geometry.inverse(tip_r, &axis)?;
        let step = self.encoder_resolution;
        Ok(m.map(|v| (v / step).round() * step))
    }

    /// Points on the visible (microscope-side) half of the marker ball centred at `centre_o`,
    /// with the depth localisation noise of an A-scan surface (voxel-size quantisation plus
    /// `sigma`-dependent jitter) and 10 % clutter.
    fn marker_points(&self, centre_o: &Vector3<f64>, sigma: f64, rng: &mut SplitMix64) -> Vec<Vector3<f64>> {
        let vs = self.scanner.voxel_size();
        let radial = 0.5 * vs[2] + 0.1e-6 * sigma;
        let mut pts = Vec::with_capacity(440);
        for _ in 0..400 {
            let phi = std::f64::consts::TAU * rng.uniform();
            let cos_t = rng.uniform();
            let sin_t = (1.0 - cos_t * cos_t).sqrt();
            let dir = Vector3::new(sin_t * phi.cos(), sin_t * phi.sin(), -cos_t);
            pts.push(centre_o + dir * (BALL_RADIUS + radial * rng.normal()));
        }
        for _ in 0..40 {
            pts.push(centre_o + Vector3::new(rng.uniform() - 0.5, rng.uniform() - 0.5, rng.uniform() - 0.5) * 0.8e-3);
        }
        pts
    }

    /// A volume of perception's fixture with the needle at the simulator's true pose in O.
    fn fixture_volume(&self, tip_w: &Vector3<f64>, axis_w: &Vector3<f64>, sigma: f64, seed: u64) -> Volume {
        let base = Scene::needle_above_retina(self.scanner.dims, seed);
        let tip = self.scanner.o_from_w(tip_w);
        let axis = self.scanner.pose_wo.rotation.inverse() * axis_w;
        let ilm_depth = self.scanner.o_from_w(&self.eye.target_on_ilm()).z;
        let scene = Scene {
            scan_range: self.scanner.scan_range,
            background: Background::Retina { ilm_depth, thickness: 250e-6, bump_amplitude: 15e-6, eye_radius: 11e-3 },
            needle: Some((self.needle.clone(), ShapePose { tip, axis, roll: 0.1 })),
            // The added B-scan noise on top of the fixture's own.
            noise_sigma: (base.noise_sigma.powi(2) + sigma * sigma).sqrt(),
            distortion: Some(Distortion::THESIS),
            ..base
        };
        scene.render().0
    }

    /// Move along micro-trajectory `which`, render a volume after each step with B-scan noise
    /// `sigma` (0: the default speckle and noise only), and localize the tip.
    pub fn capture(&self, which: u8, sigma: f64, seed: u64) -> Result<Capture> {
        let path = micro_trajectory(which, self.signs).map_err(|e| crate::input_error!("{e}"))?;
        let mut cap = Capture::default();
        let mut options = RenderOptions::default();
        if sigma > 0.0 {
            options.fault = OctFault::noise_burst(sigma);
        }
        // The calibration's own noise gate: the sweep of Fig. 4.11 goes to σ = 40, past the
        // insertion-time TooNoisy gate (20); a noisy calibration is caught by its residual
        // (SR-CAL) instead. No RPE is needed here.
        let mut localize_options = LocalizeOptions { rpe: false, seed, ..LocalizeOptions::default() };
        localize_options.gates.max_noise_sigma = localize_options.gates.max_noise_sigma.max(CALIBRATION_MAX_NOISE_SIGMA);
        let mut rng = SplitMix64::new(seed ^ 0xBA11);
        let mut previous: Option<Vector3<f64>> = None;
        for (k, d) in path.iter().enumerate() {
            let m = self.motors_for(&(self.start_r + d))?;
            let pose = self.geometry.forward(&m);
            let tip_w = self.t_wr.transform_point(&Point3::from(pose.tip)).coords;
            let axis_w = self.t_wr.rotation * pose.axis;
            // Motion at 0.2 mm/s, 50 ms settling, then the acquisition.
            if let Some(p) = previous {
                cap.sim_time_s += (pose.tip - p).norm() / 0.2e-3 + 0.05;
            }
            previous = Some(pose.tip);
            options.acquired_at = cap.sim_time_s;
            let t0 = Instant::now();
            let volume_seed = seed.wrapping_mul(1000).wrapping_add(k as u64);
            let volume = match self.renderer {
                Renderer::Devices => render(
                    &self.eye,
                    &self.needle,
                    Some(&NeedleState::new(tip_w, axis_w, devices::oct_device::MOUNTED_NEEDLE_ROLL)),
                    &self.scanner,
                    &options,
                    volume_seed,
                )?,
                Renderer::Fixture => self.fixture_volume(&tip_w, &axis_w, sigma, volume_seed),
            };
            cap.render_s += t0.elapsed().as_secs_f64();
            cap.sim_time_s += volume.meta.acquisition_time;
            let truth = volume.meta.ground_truth.as_ref().map(|g| g.tip).unwrap_or_else(|| self.scanner.o_from_w(&tip_w));
            let t1 = Instant::now();
            let l = localize(&volume, &self.needle, None, &LocalizeOptions { volume_seq: k as u64, ..localize_options.clone() });
            cap.localize_s += t1.elapsed().as_secs_f64();
            cap.oct.push(if l.result.rejected.is_none() { l.result.tip } else { None });
            let ball = self.marker_points(&truth, sigma, &mut rng);
            cap.marker.push(
                fit_sphere_ransac(&ball, BALL_RADIUS, 3.0 * (0.5 * self.scanner.voxel_size()[2] + 0.1e-6 * sigma), seed ^ k as u64).ok().map(|s| s.centre),
            );
            cap.truth_oct.push(truth);
            cap.robot.push(pose.tip);
        }
        Ok(cap)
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

pub fn calibrate_cli(args: &CalibrateArgs) -> Result<()> {
    let solvers = args.method.solvers();
    micro_trajectory(args.trajectory, [1.0; 3]).map_err(|e| crate::input_error!("{e}"))?;
    let sim = CalibrationSim::new(args.seed, CalibrationSim::DIMS, args.renderer)?;
    let limits = safety::Limits::builtin();
    if let Some(sweep) = &args.noise_sweep {
        let sigmas = parse_sweep(sweep)?;
        let mut runs = Vec::new();
        for &sg in &sigmas {
            let (r, _) = run_once(&sim, args, &solvers, sg, &limits)?;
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
    let (r, _) = run_once(&sim, args, &solvers, sigma, &limits)?;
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
