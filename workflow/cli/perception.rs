//! `subretinal sim-volume` and `subretinal perceive`: render a simulated OCT volume with
//! its ground truth, and run the perception pipeline (SPEC §5) on a volume file.
//!
//! Frame O of a simulated volume is the scanner's own frame (SPEC §1: origin at voxel (0,0,0), +x
//! along the A-scans, +y along the B-scan index, +z along depth). Its B-scans are turned so that
//! the needle runs along the B-scan index, tip first, as the thesis sets the scanner (§3.3.1,
//! §4.3.2) and as the image estimator does in a run ([`crate::image_estimator`]). All CLI
//! lengths are mm (tip, axis point, ILM height) or µm where the key says so.

use crate::control_core::engine::oct_frame;
use crate::control_core::scan_plan::{nominal_approach, scan_pattern_in_o};
use anyhow::{Context, Result};
use devices::oct::{render, NeedleState, OctResolution, OctScanner, RenderOptions, SCAN_RANGE_3MM};
use devices::oct_device::MOUNTED_NEEDLE_ROLL as NEEDLE_ROLL;
use devices::{EyeModel, EyeParams};
use nalgebra::Vector3;
use perception::{localize, LocalizeOptions, NeedleCalibration, NeedleModel, PerceptionResult, StageTimings, Volume};
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, clap::Args)]
pub struct SimVolumeArgs {
    /// Scenario file or built-in name (default: nominal): eye, retina, needle and `[oct]` size.
    #[arg(long)]
    pub scenario: Option<String>,
    /// Seed of the eye's retina and of the speckle and noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Needle pose in the volume's frame O (mm): tip_x,tip_y,tip_z,axis_x,axis_y,axis_z (axis
    /// base → tip). Default: 150 µm above the ILM at the target along the nominal approach.
    #[arg(long, allow_hyphen_values = true)]
    pub pose: Option<String>,
    /// Needle model: a built-in name (30g, microcannula, 41g) or specs/needles/NAME.toml
    /// (default: the scenario's needle).
    #[arg(long)]
    pub needle: Option<String>,
    /// full (512 × 128 × 1024), half or quarter (128 × 32 × 256); default: the scenario's `[oct]`.
    #[arg(long)]
    pub resolution: Option<Resolution>,
    /// Output `.nii` or `.nii.gz`; the sidecar `<name>.json` is written beside it.
    #[arg(long)]
    pub out: PathBuf,
    /// Instead: volume INDEX of the randomized set (`bench perception --randomized`, drawn with
    /// `--seed` from specs/randomized_volumes.toml), at full resolution unless `--resolution
    /// half`; its needle model (the drawn bevel) is written beside it as `<name>.needle.toml`.
    #[arg(long, value_name = "INDEX", conflicts_with_all = ["scenario", "pose", "needle"])]
    pub randomized: Option<u64>,
    /// With `--randomized`: the volume of the in-tissue set (the needle's tip in the retina,
    /// as `bench perception --randomized --in-tissue` draws it).
    #[arg(long, requires = "randomized")]
    pub in_tissue: bool,
}

/// A progress bar over `len` volumes.
fn volume_bar(len: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} volumes {elapsed_precise} (eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}

/// Write `volume` and its sidecar to `out`, creating its folder.
fn write_volume(out: &Path, volume: &perception::Volume) -> Result<()> {
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    perception::io::write_nifti(out, volume).with_context(|| format!("writing {}", out.display()))
}

/// `sim-volume --randomized INDEX`: the randomized volume, its sidecar and its needle model.
fn sim_randomized_volume(args: &SimVolumeArgs, index: u64) -> Result<()> {
    let scale = match args.resolution {
        None | Some(Resolution::Full) => 1.0,
        Some(Resolution::Half) => 0.5,
        Some(Resolution::Quarter) => 0.25,
    };
    let drawn = devices::oct::RandomizedRanges::builtin().draw(args.seed, index, scale);
    let draw = if args.in_tissue { drawn.in_tissue() } else { drawn };
    let volume = draw.render().context("rendering the randomized volume")?;
    write_volume(&args.out, &volume)?;
    let stem = args.out.to_string_lossy().trim_end_matches(".gz").trim_end_matches(".nii").to_string();
    let needle_path = PathBuf::from(format!("{stem}.needle.toml"));
    let needle_toml = toml::to_string(&draw.needle).context("needle model as TOML")?;
    std::fs::write(&needle_path, needle_toml).with_context(|| format!("writing {}", needle_path.display()))?;
    let [nx, ny, nz] = volume.dims;
    println!(
        "wrote {} ({nx} × {ny} × {nz}, {:?}), {} and {}",
        args.out.display(),
        draw.kind,
        perception::io::sidecar_path(&args.out).display(),
        needle_path.display()
    );
    Ok(())
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Resolution {
    Full,
    Half,
    Quarter,
}

impl Resolution {
    fn dims(self) -> [usize; 3] {
        match self {
            Resolution::Full => OctResolution::Full.dims(),
            Resolution::Half => OctResolution::Half.dims(),
            Resolution::Quarter => OctResolution::Quarter.dims(),
        }
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct PerceiveArgs {
    /// A `.nii`, `.nii.gz` (with its sidecar JSON if present) or raw Cirrus `.img` volume.
    pub file: PathBuf,
    /// Needle model: specs/needles/NAME.toml or a built-in name (default: the sidecar's ground
    /// truth needle, else 30g).
    #[arg(long)]
    pub needle: Option<String>,
    /// A needle calibration made above the retina (JSON, Ch. 5), for a microcannula in tissue.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Dimensions nx,ny,nz of a raw `.img` (default 512,128,1024).
    #[arg(long)]
    pub dims: Option<String>,
    /// Print the result as JSON.
    #[arg(long)]
    pub json: bool,
    /// Deformed thin needle (thesis Ch. 6, 41G): the MSAC needle curve (Eq. 6.1), the ROIs
    /// (Eq. 6.5) and the NN / NAR / NUR detector instead of the rigid-needle pipeline.
    #[arg(long)]
    pub deformed: bool,
    /// The ROI detector of `--deformed`: the learned one (thesis §6.3.2; the shipped weights,
    /// or --weights) or the classical rule.
    #[arg(long, value_enum, default_value_t = DetectorChoice::Learned, requires = "deformed")]
    pub detector: DetectorChoice,
    /// Learned-detector weights (safetensors, as `train-detector` writes).
    #[arg(long, value_name = "FILE", requires = "deformed")]
    pub weights: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DetectorChoice {
    Learned,
    Classical,
}

/// `perceive --deformed`: the Ch. 6 curve and detections.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DeformedReport {
    /// x(s) = a2 s² + a1 s + a0 and z(s) = b2 s² + b1 s + b0, s along O.y (all mm).
    pub curve_a: [f64; 3],
    pub curve_b: [f64; 3],
    pub curve_inliers: usize,
    pub points: usize,
    /// Per class: NN, NAR, NUR.
    pub counts: [usize; 3],
    pub detections: Vec<DeformedDetection>,
    pub elapsed_ms: f64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct DeformedDetection {
    pub bscan: usize,
    pub class: &'static str,
    pub score: f64,
    /// [x_min, z_min, x_max, z_max] in B-scan pixels.
    pub bbox: Option<[f64; 4]>,
}

fn deformed_cli(args: &PerceiveArgs, volume: &perception::Volume, needle: &NeedleModel) -> Result<()> {
    use perception::deformed::{detect_deformed, DeformedOptions, RoiDetector};
    let learned = match args.detector {
        DetectorChoice::Learned => Some(crate::cli::detector::learned_detector(args.weights.as_deref())?),
        DetectorChoice::Classical => None,
    };
    let detector = learned.as_ref().map_or(RoiDetector::Classical, RoiDetector::Learned);
    let r = detect_deformed(volume, needle, &DeformedOptions::default(), detector)
        .with_context(|| format!("deformed-needle detection in {}", args.file.display()))?;
    let mm = |c: [f64; 3], scale: [f64; 3]| [c[0] * scale[0], c[1] * scale[1], c[2] * scale[2]];
    // Coefficients of a quadratic in metres → the same curve in millimetres.
    let scale = [1e-3, 1.0, 1e3];
    use crate::accuracy::{roi_class_name, ROI_CLASSES};
    let mut counts = [0usize; 3];
    for d in &r.detections {
        counts[ROI_CLASSES.iter().position(|&c| c == d.class).unwrap_or(0)] += 1;
    }
    let report = DeformedReport {
        curve_a: mm(r.curve.a, scale),
        curve_b: mm(r.curve.b, scale),
        curve_inliers: r.curve.inliers,
        points: r.points.len(),
        counts,
        detections: r
            .detections
            .iter()
            .map(|d| DeformedDetection { bscan: d.roi.bscan, class: roi_class_name(d.class), score: d.score, bbox: d.bbox })
            .collect(),
        elapsed_ms: r.elapsed_ms,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "{} ({:?}, needle {}): deformed-needle detection (thesis Ch. 6; {} ROI detector)",
        args.file.display(),
        volume.dims,
        needle.name,
        if learned.is_some() { "the learned" } else { "the classical" }
    );
    println!("  curve x(s) = {:.4e} s² + {:.4} s + {:.4} mm", report.curve_a[0], report.curve_a[1], report.curve_a[2]);
    println!(
        "  curve z(s) = {:.4e} s² + {:.4} s + {:.4} mm ({} of {} points inliers)",
        report.curve_b[0], report.curve_b[1], report.curve_b[2], report.curve_inliers, report.points
    );
    println!("  ROIs: {} NN, {} NAR, {} NUR; {:.1} ms", counts[0], counts[1], counts[2], report.elapsed_ms);
    for d in report.detections.iter().filter(|d| d.class != "NN") {
        let b = d.bbox.map(|b| format!("[{:.0}, {:.0}, {:.0}, {:.0}] px", b[0], b[1], b[2], b[3])).unwrap_or_else(|| "-".into());
        println!("  B-scan {:>4}: {:<3} score {:.2} box {b}", d.bscan, d.class, d.score);
    }
    Ok(())
}

/// Load a needle model from a file path or a built-in name.
pub fn load_needle(arg: &str) -> Result<NeedleModel> {
    let path = Path::new(arg);
    if path.exists() || arg.ends_with(".toml") {
        return NeedleModel::load(path).with_context(|| format!("needle model {}", path.display()));
    }
    NeedleModel::builtin(arg).with_context(|| format!("no needle file or built-in needle named {arg:?} (30g, microcannula, 41g)"))
}

/// The scanner a simulated volume is taken with: the engine's `T_WO` (the field centred on the
/// target, ILM at 0.6 of the depth range, +y toward the trocar), its B-scans turned along the
/// nominal approach (a no-op turn now that `T_WO` is set up that way).
pub fn sim_scanner(eye: &EyeModel, dims: [usize; 3]) -> Result<OctScanner> {
    let t_wo = oct_frame(eye, SCAN_RANGE_3MM);
    let approach_o = t_wo.inverse_transform_vector(&nominal_approach(eye));
    let pattern = scan_pattern_in_o(&-approach_o, SCAN_RANGE_3MM);
    OctScanner::new(dims, SCAN_RANGE_3MM, t_wo * pattern).context("OCT scanner")
}

/// The default needle pose (frame W): tip 150 µm above the ILM at the target (measured along
/// the retina's normal), axis along the nominal approach from the trocar.
pub fn default_pose(eye: &EyeModel) -> (Vector3<f64>, Vector3<f64>) {
    let target = eye.target_on_ilm();
    let axis = nominal_approach(eye);
    let cos = axis.dot(&target.normalize()).abs().max(0.2);
    (target - axis * (150e-6 / cos), axis)
}

pub fn sim_volume_cli(args: &SimVolumeArgs) -> Result<()> {
    if let Some(index) = args.randomized {
        return sim_randomized_volume(args, index);
    }
    let (scenario, _, _) = crate::cli::run::load_scenario(args.scenario.as_deref())?;
    let eye = EyeModel::new(scenario.eye_params(&EyeParams::builtin()), args.seed);
    let needle = load_needle(args.needle.as_deref().unwrap_or(&scenario.needle))?;
    let dims = args.resolution.map(Resolution::dims).unwrap_or([scenario.oct.a_scans, scenario.oct.b_scans, scenario.oct.depth_px]);
    let scanner = sim_scanner(&eye, dims)?;
    let (tip_w, axis_w) = match &args.pose {
        Some(text) => {
            let v: [f64; 6] = crate::cli::support::parse_vector(text).context("--pose tip_x,tip_y,tip_z,axis_x,axis_y,axis_z (mm, frame O)")?;
            let tip_o = Vector3::new(v[0], v[1], v[2]) * 1e-3;
            let axis_o = Vector3::new(v[3], v[4], v[5]);
            let Some(axis_o) = axis_o.try_normalize(1e-12) else { crate::bail_input!("--pose: the needle axis must not be zero") };
            (scanner.w_from_o(&tip_o), scanner.pose_wo.rotation * axis_o)
        }
        None => default_pose(&eye),
    };
    let volume = render(&eye, &needle, Some(&NeedleState::new(tip_w, axis_w, NEEDLE_ROLL)), &scanner, &RenderOptions::default(), args.seed)
        .context("rendering the volume")?;
    if let (Some(text), Some(gt)) = (&args.pose, &volume.meta.ground_truth) {
        if !gt.ilm_z_at_tip.is_finite() {
            let [sx, sy, _] = volume.meta.scan_range;
            crate::bail_input!(
                "--pose {text}: no retina under the tip: its (x, y) must lie in the scanned field [0, {:.3}] × [0, {:.3}] mm (frame O)",
                sx * 1e3,
                sy * 1e3
            );
        }
    }
    write_volume(&args.out, &volume)?;
    let [nx, ny, nz] = volume.dims;
    println!("wrote {} ({nx} × {ny} × {nz}) and {}", args.out.display(), perception::io::sidecar_path(&args.out).display());
    if let Some(gt) = &volume.meta.ground_truth {
        let mm = |v: &Vector3<f64>| format!("({:.4}, {:.4}, {:.4})", v.x * 1e3, v.y * 1e3, v.z * 1e3);
        println!(
            "  ground truth (frame O, mm): tip {}, axis ({:.4}, {:.4}, {:.4}), ILM z at tip {:.4}, depth {:.1} um, RPE margin {:.1} um, visible {}",
            mm(&gt.tip),
            gt.axis.x,
            gt.axis.y,
            gt.axis.z,
            gt.ilm_z_at_tip * 1e3,
            gt.depth * 1e6,
            gt.rpe_margin * 1e6,
            gt.needle_visible
        );
    }
    Ok(())
}

/// `perceive --json` output: frame O, mm (µm where the key says so).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct PerceiveReport {
    pub tip: Option<[f64; 3]>,
    pub axis: Option<[f64; 3]>,
    pub roll_deg: Option<f64>,
    pub ilm_z_at_tip: Option<f64>,
    pub depth_um: Option<f64>,
    pub rpe_margin_um: Option<f64>,
    pub confidence: f64,
    /// The rejection reason, or null.
    pub rejected: Option<String>,
    pub timings_ms: StageTimingsMs,
}

#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct StageTimingsMs {
    pub quality: f64,
    pub segmentation: f64,
    pub axis: f64,
    pub pose: f64,
    pub surface: f64,
    pub rpe: f64,
    pub total: f64,
}

impl PerceiveReport {
    pub fn new(r: &PerceptionResult, t: &StageTimings) -> Self {
        let mm = |v: Vector3<f64>| [v.x * 1e3, v.y * 1e3, v.z * 1e3];
        Self {
            tip: r.tip.map(mm),
            axis: r.axis.map(|a| [a.x, a.y, a.z]),
            roll_deg: r.roll.map(f64::to_degrees),
            ilm_z_at_tip: r.ilm_z_at_tip.map(|z| z * 1e3),
            depth_um: r.depth.map(|d| d * 1e6),
            rpe_margin_um: r.rpe_margin.map(|d| d * 1e6),
            confidence: r.confidence,
            rejected: r.rejected.as_ref().map(|j| j.to_string()),
            timings_ms: StageTimingsMs {
                quality: t.quality_ms,
                segmentation: t.segmentation_ms,
                axis: t.axis_ms,
                pose: t.pose_ms,
                surface: t.surface_ms,
                rpe: t.rpe_ms,
                total: t.total_ms,
            },
        }
    }
}

/// Read a volume file by its extension.
pub fn read_volume(path: &Path, dims: Option<&str>) -> Result<Volume> {
    let name = path.to_string_lossy();
    if name.ends_with(".img") {
        let dims: [usize; 3] = match dims {
            Some(text) => {
                let v: [f64; 3] = crate::cli::support::parse_vector(text).context("--dims nx,ny,nz")?;
                if v.iter().any(|x| *x < 1.0 || x.fract() != 0.0) {
                    crate::bail_input!("--dims {text}: dimensions must be positive integers");
                }
                [v[0] as usize, v[1] as usize, v[2] as usize]
            }
            None => OctResolution::Full.dims(),
        };
        return Ok(perception::io::read_cirrus_img(path, dims, SCAN_RANGE_3MM)?);
    }
    if dims.is_some() {
        crate::bail_input!("{}: --dims applies to raw .img volumes only (a NIfTI file carries its dimensions)", path.display());
    }
    // The I/O errors name the file themselves.
    Ok(perception::io::read_nifti(path)?)
}

pub fn perceive_cli(args: &PerceiveArgs) -> Result<()> {
    let volume = read_volume(&args.file, args.dims.as_deref())?;
    let needle_name = args.needle.clone().or_else(|| volume.meta.ground_truth.as_ref().map(|g| g.needle.clone())).unwrap_or_else(|| "30g".into());
    let needle = load_needle(&needle_name).with_context(|| format!("perceiving {}", args.file.display()))?;
    let calibration = match &args.calibration {
        Some(p) => Some(NeedleCalibration::load(p).with_context(|| format!("needle calibration for {}", args.file.display()))?),
        None => None,
    };
    if args.deformed {
        return deformed_cli(args, &volume, &needle);
    }
    let l = localize(&volume, &needle, calibration.as_ref(), &LocalizeOptions::default());
    let report = PerceiveReport::new(&l.result, &l.timings);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    let opt = |v: Option<f64>, unit: &str, digits: usize| v.map(|x| format!("{x:.digits$} {unit}")).unwrap_or_else(|| "-".into());
    let vec3 =
        |v: Option<[f64; 3]>, digits: usize| v.map(|a| format!("({:.digits$}, {:.digits$}, {:.digits$})", a[0], a[1], a[2])).unwrap_or_else(|| "-".into());
    println!(
        "{} ({:?}, needle {}): {}",
        args.file.display(),
        volume.dims,
        needle.name,
        report.rejected.as_deref().map(|r| format!("REJECTED: {r}")).unwrap_or_else(|| "estimate".into())
    );
    println!("  tip (frame O)      {} mm", vec3(report.tip, 4));
    println!("  axis               {}", vec3(report.axis, 4));
    println!("  roll               {}", opt(report.roll_deg, "deg", 1));
    println!("  ILM z at tip       {}", opt(report.ilm_z_at_tip, "mm", 4));
    println!("  depth              {}", opt(report.depth_um, "um", 1));
    println!("  RPE margin         {}", opt(report.rpe_margin_um, "um", 1));
    println!("  confidence         {:.2}", report.confidence);
    let t = &report.timings_ms;
    println!(
        "  timings (ms)       quality {:.2}, segmentation {:.2}, axis {:.2}, pose {:.2}, surface {:.2} (rpe {:.2}), total {:.2}",
        t.quality, t.segmentation, t.axis, t.pose, t.surface, t.rpe, t.total
    );
    if let (Some(gt), Some(tip)) = (&volume.meta.ground_truth, l.result.tip) {
        println!(
            "  vs ground truth    tip error {:.1} um, depth error {}",
            (tip - gt.tip).norm() * 1e6,
            opt(l.result.depth.map(|d| (d - gt.depth) * 1e6), "um", 1)
        );
    }
    Ok(())
}

#[derive(Debug, Clone, clap::Args)]
pub struct BenchPerceptionArgs {
    /// Volumes above the retina for Table 3.1 (three needles and a short microcannula in turn;
    /// default 60), or with `--randomized` the randomized volumes (default 200).
    #[arg(long)]
    pub volumes: Option<usize>,
    /// 30G / 41G volumes per noise level σ = 0, 4, …, 40.
    #[arg(long, default_value_t = 3)]
    pub noise_volumes: usize,
    /// full (512 × 128 × 1024, the thesis's) or half (256 × 64 × 512, the runs' size).
    #[arg(long, value_enum, default_value_t = Resolution::Full)]
    pub resolution: Resolution,
    /// Directory for accuracy.md, accuracy.json and the noise-curve SVGs.
    #[arg(long, default_value = "out/perception")]
    pub out: PathBuf,
    /// Only the worst-case volumes (blank, saturated, noise only, heavy noise, no needle): what
    /// the pipeline answers and its time over this many runs each (worst_case.md, .json).
    #[arg(long, value_name = "RUNS")]
    pub worst_case: Option<usize>,
    /// Randomized volumes instead (appearance, noise, bevel, pose and scan drawn from
    /// specs/randomized_volumes.toml or `--ranges`): the pipeline's answers and errors against
    /// the goals (randomized.md, .json).
    #[arg(long)]
    pub randomized: bool,
    /// Ranges of the randomized volumes (default: the built-in specs/randomized_volumes.toml).
    #[arg(long, requires = "randomized")]
    pub ranges: Option<PathBuf>,
    /// Seed of the randomized set.
    #[arg(long, default_value_t = 1, requires = "randomized")]
    pub seed: u64,
    /// The randomized set with each needle's tip in the retina instead (its depth, band and
    /// shadow drawn from the ranges' `needle.depth_in_tissue_fraction`, `in_tissue_*_db`).
    #[arg(long, requires = "randomized")]
    pub in_tissue: bool,
}

/// `bench perception --randomized`: the randomized set's answers, errors and times.
fn bench_randomized_cli(args: &BenchPerceptionArgs) -> Result<()> {
    use crate::accuracy::{randomized_markdown, randomized_rows, randomized_summary};
    let volumes = args.volumes.unwrap_or(200);
    if !(1..=100_000).contains(&volumes) {
        crate::bail_input!("--volumes {volumes}: must be in 1..=100000");
    }
    let ranges = match &args.ranges {
        Some(path) => devices::oct::RandomizedRanges::load(path)?,
        None => devices::oct::RandomizedRanges::builtin(),
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let (scale, full) = match args.resolution {
        Resolution::Full => (1.0, true),
        _ => (0.5, false),
    };
    let bar = volume_bar(volumes as u64);
    let rows = randomized_rows(&ranges, args.seed, volumes, scale, args.in_tissue, &mut || bar.inc(1)).context("randomized volumes")?;
    bar.finish_and_clear();
    let summary = randomized_summary(&rows, full, args.in_tissue);
    let markdown = randomized_markdown(&rows, &summary, args.seed);
    let json = serde_json::json!({ "summary": summary, "rows": rows });
    for (name, content) in [("randomized.md", markdown.clone()), ("randomized.json", serde_json::to_string_pretty(&json)?)] {
        let path = args.out.join(name);
        std::fs::write(&path, content).with_context(|| format!("writing {}", path.display()))?;
    }
    println!("{markdown}");
    println!("written: {}/randomized.md, randomized.json", args.out.display());
    Ok(())
}

/// `bench perception --worst-case RUNS`: the worst-case volumes' answers and times.
fn bench_worst_case_cli(args: &BenchPerceptionArgs, runs: usize) -> Result<()> {
    if !(1..=1000).contains(&runs) {
        crate::bail_input!("--worst-case {runs}: must be in 1..=1000 runs");
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let dims = args.resolution.dims();
    let bar = volume_bar(crate::accuracy::WORST_CASE_VOLUMES as u64);
    let rows = crate::accuracy::worst_case_timings(dims, runs, &mut || bar.inc(1)).context("worst-case volumes")?;
    bar.finish_and_clear();
    let markdown = crate::accuracy::worst_case_markdown(&rows, dims);
    for (name, content) in [("worst_case.md", markdown.clone()), ("worst_case.json", serde_json::to_string_pretty(&rows)?)] {
        let path = args.out.join(name);
        std::fs::write(&path, content).with_context(|| format!("writing {}", path.display()))?;
    }
    println!("{markdown}");
    println!("written: {}/worst_case.md, worst_case.json", args.out.display());
    Ok(())
}

/// `subretinal bench perception`: the accuracy report of [`crate::accuracy`] on the simulator's
/// volumes (Table 3.1, Table 5.1 / Eq. 5.7, the noise curve, unusable volumes), with a progress
/// bar; written as Markdown, JSON and SVG, the Markdown also printed.
pub fn bench_perception_cli(args: &BenchPerceptionArgs) -> Result<()> {
    use crate::accuracy::{accuracy_report, noise_svgs, report_volumes, AccuracyConfig};
    if args.randomized {
        return bench_randomized_cli(args);
    }
    let volumes = args.volumes.unwrap_or(60);
    if !(1..=2000).contains(&volumes) {
        crate::bail_input!("--volumes {volumes}: must be in 1..=2000");
    }
    if !(1..=100).contains(&args.noise_volumes) {
        crate::bail_input!("--noise-volumes {}: must be in 1..=100", args.noise_volumes);
    }
    if args.resolution == Resolution::Quarter {
        crate::bail_input!("--resolution quarter: the pipeline does not localize the needle at 128 × 32 × 256 (too few A-scans across it); use half or full");
    }
    if let Some(runs) = args.worst_case {
        return bench_worst_case_cli(args, runs);
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let config = AccuracyConfig { dims: args.resolution.dims(), volumes, noise_volumes: args.noise_volumes };
    let bar = volume_bar(report_volumes(&config));
    let report = accuracy_report(config, &mut || bar.inc(1)).context("perception accuracy sweep")?;
    bar.finish_and_clear();
    let markdown = report.markdown();
    let write = |name: &str, content: &str| -> Result<()> {
        let path = args.out.join(name);
        std::fs::write(&path, content).with_context(|| format!("writing {}", path.display()))
    };
    write("accuracy.md", &markdown)?;
    write("accuracy.json", &serde_json::to_string_pretty(&report)?)?;
    for (name, svg) in noise_svgs(&report.noise) {
        write(name, &svg)?;
    }
    println!("{markdown}");
    println!("written: {}/accuracy.md, accuracy.json, noise_curve.svg, noise_curve_raw.svg", args.out.display());
    Ok(())
}
