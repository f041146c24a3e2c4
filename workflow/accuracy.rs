//! Perception accuracy on the OCT simulator's volumes (SPEC §5, §12): the
//! thesis's Table 3.1 (tip above the retina by LM SR-ICP, grid SR-ICP, plain 6-DOF ICP and the
//! visual tip, with depth and roll errors), Table 5.1 (needle calibration against truth), the tip
//! and depth under the retina by Eq. 5.7, and the error-vs-noise curve (thesis Fig. 4.11).
//!
//! Why here and not in `perception`: perception must not depend on the simulator (`devices`);
//! the root package sees both, so this is where the pipeline meets the renderer it faces in
//! closed-loop runs (speckle, galvanometer distortion, mirror ghost, shadows), not only
//! perception's own fixture. `tests/perception_accuracy.rs` asserts the goals on it and
//! `subretinal bench perception` writes the same tables and plots as a report.
//!
//! Every volume is seeded and the case set is a deterministic low-discrepancy walk, so every run
//! on every machine sees the same volumes and prints the same figures.

use devices::oct::{render, NeedleState, OctError, OctFault, OctScanner, RenderOptions, SCAN_RANGE_3MM, SCAN_RANGE_4MM};
use devices::{EyeModel, EyeParams};
use nalgebra::Vector3;
use perception::pose::PoseMethod;
use perception::{calibrate_needle, localize, GroundTruth, LocalizeOptions, NeedleModel, Rejection, Volume};
use serde::Serialize;
use std::fmt::Write as _;

mod cannula;
mod deformed;
mod deformed_eval;
mod noise;
mod randomized;
mod worst_case;

pub use cannula::*;
pub use deformed::*;
pub use deformed_eval::*;
pub use noise::*;
pub use randomized::*;
pub use worst_case::*;

/// Half resolution (SPEC §3 allows lower resolutions): 256 A-scans × 64 B-scans × 512 px.
pub const HALF: [usize; 3] = [256, 64, 512];
/// Full resolution (SPEC §3): 512 × 128 × 1024.
pub const FULL: [usize; 3] = [512, 128, 1024];

/// Why an accuracy sweep could not run.
#[derive(Debug, thiserror::Error)]
pub enum AccuracyError {
    #[error("OCT simulator: {0}")]
    Oct(#[from] OctError),
    #[error("needle `{0}` is not a built-in needle model")]
    UnknownNeedle(String),
    #[error("the simulator's volume for {0} carries no ground truth")]
    NoGroundTruth(String),
    #[error("case {0}: the tip must be above the ILM and the needle visible for Table 3.1")]
    CaseNotAbove(String),
    #[error("learned ROI detector: {0}")]
    Detector(String),
    #[error("bend fit: {0}")]
    Bend(#[from] perception::bend::BendError),
}

/// One simulated acquisition.
#[derive(Debug, Clone, Serialize)]
pub struct Case {
    pub needle: &'static str,
    pub eye_seed: u64,
    pub render_seed: u64,
    /// Tip height above the ILM (m); negative: under it.
    pub height: f64,
    /// Descent of the axis below the horizontal (deg), its yaw off the B-scan direction (deg),
    /// its roll (rad).
    pub tilt_deg: f64,
    pub yaw_deg: f64,
    pub roll: f64,
    /// Lateral offset of the tip from its nominal place (m).
    pub offset: [f64; 2],
    /// Extra Gaussian noise on every B-scan (grey levels), 0 for none.
    pub noise_sigma: f64,
    #[serde(skip)]
    pub fault: OctFault,
}

impl Case {
    fn field(&self) -> [f64; 3] {
        if is_cannula(self.needle) {
            SCAN_RANGE_4MM
        } else {
            SCAN_RANGE_3MM
        }
    }
}

/// The scene: eye, scanner and the needle's state in W (truth comes with the volume).
pub struct Scene {
    pub eye: EyeModel,
    pub scanner: OctScanner,
}

impl Scene {
    pub fn new(case: &Case, dims: [usize; 3]) -> Result<Scene, AccuracyError> {
        Self::with_field(case, dims, case.field(), 0.6)
    }

    /// The scene in a `field` with the undeformed ILM at the target at `ilm_fraction` of the
    /// depth range.
    pub fn with_field(case: &Case, dims: [usize; 3], field: [f64; 3], ilm_fraction: f64) -> Result<Scene, AccuracyError> {
        let eye = EyeModel::new(EyeParams::builtin(), case.eye_seed);
        // The ILM is put at 0.6 of the depth range (the scanner's default is a third): a needle
        // 100–400 µm above the ILM has its top surface 0.16–0.9 mm higher still (its diameter
        // plus the rise of the bevel or the microcannula's thin part), and that top surface — the
        // arcs SR-ICP fits — must stay inside the range, not only its mirror ghost.
        let target = eye.target_on_ilm();
        let up = Vector3::new(0.0, 0.0, 1.0) * (ilm_fraction - 1.0 / 3.0) * field[2];
        let scanner = OctScanner::centred_on(&(target + up), dims, field)?;
        Ok(Scene { eye, scanner })
    }

    /// z (frame O) of the undeformed ILM on the O column (x, y), as the ground truth measures it
    /// (NaN off the retina, which no case reaches).
    pub fn ilm_z(&self, x: f64, y: f64) -> f64 {
        devices::oct::ilm_z_in_o(&self.eye, &self.scanner, x, y).unwrap_or(f64::NAN)
    }

    /// Tip in O for a case: near the target laterally, `height` above the ILM.
    pub fn tip_o(&self, case: &Case) -> Vector3<f64> {
        let f = case.field();
        // Thin needles: the tip a little before the field centre. The built-in microcannula:
        // near the field's low-y corner, crossing the field at a yaw of ~30°, so that as much of
        // its 3 mm thin part and 0.5 mm joint as possible lies in the 4 mm field (its main body
        // still barely enters it). The 1.5 mm cannula: as in perception's own Ch. 5 test.
        let (x0, y0) = match case.needle {
            "microcannula" => (0.75 * f[0], 0.3e-3),
            "microcannula-1.5" => (0.5 * f[0], 0.375 * f[1]),
            _ => (0.5 * f[0], 0.42 * f[1]),
        };
        let (x, y) = (x0 + case.offset[0], y0 + case.offset[1]);
        Vector3::new(x, y, self.ilm_z(x, y) - case.height)
    }

    pub fn axis_o(case: &Case) -> Vector3<f64> {
        let (t, w) = (case.tilt_deg.to_radians(), case.yaw_deg.to_radians());
        // Base toward +y (the tip in the low-y B-scans), descending into +z (deeper).
        Vector3::new(w.sin() * t.cos(), -w.cos() * t.cos(), t.sin())
    }

    pub fn render_at(&self, case: &Case, tip_o: &Vector3<f64>, with_needle: bool) -> Result<Volume, AccuracyError> {
        let model = model_of(case.needle)?;
        let axis_w = self.scanner.pose_wo.rotation * Self::axis_o(case);
        let state = NeedleState::new(self.scanner.w_from_o(tip_o), axis_w, case.roll);
        let fault = match (case.fault, case.noise_sigma) {
            (OctFault::None, s) if s > 0.0 => OctFault::noise_burst(s),
            (f, _) => f,
        };
        let options = RenderOptions { fault, ..RenderOptions::default() };
        Ok(render(&self.eye, &model, with_needle.then_some(&state), &self.scanner, &options, case.render_seed)?)
    }
}

/// The needle of a case: the three built-ins, and "microcannula-1.5" ([`short_cannula`]).
pub fn model_of(name: &str) -> Result<NeedleModel, AccuracyError> {
    if name == "microcannula-1.5" {
        short_cannula()
    } else {
        NeedleModel::builtin(name).ok_or_else(|| AccuracyError::UnknownNeedle(name.to_string()))
    }
}

pub fn is_cannula(name: &str) -> bool {
    name.starts_with("microcannula")
}

fn truth_of(volume: &Volume, what: &dyn Fn() -> String) -> Result<GroundTruth, AccuracyError> {
    volume.meta.ground_truth.clone().ok_or_else(|| AccuracyError::NoGroundTruth(what()))
}

pub fn render_case(case: &Case, dims: [usize; 3]) -> Result<(Volume, GroundTruth), AccuracyError> {
    let scene = Scene::new(case, dims)?;
    let tip = scene.tip_o(case);
    let v = scene.render_at(case, &tip, true)?;
    let gt = truth_of(&v, &|| format!("{case:?}"))?;
    Ok((v, gt))
}

/// Depth truth as perception measures it: along O.z from the undeformed ILM to the tip.
pub fn vertical_depth(gt: &GroundTruth) -> f64 {
    gt.tip.z - gt.ilm_z_at_tip
}

/// Roll error (deg), wrapped to [0, 180].
fn roll_error_deg(estimate: f64, truth: f64) -> f64 {
    let d = (estimate - truth).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d).to_degrees()
}

/// `refine` releases the axis after the 2-DOF solve (the pipeline's default); without it each
/// method is what its name says, which is what Table 3.1 compares.
pub fn options(method: PoseMethod, refine: bool) -> LocalizeOptions {
    let mut o = LocalizeOptions::default();
    o.pose.method = method;
    o.pose.refine_axis = refine;
    o
}

/// The 50+ cases above the retina: three needles × eye seeds × heights × tilts × yaws × rolls ×
/// noise, deterministically spread (a low-discrepancy walk, not a random draw, so every run and
/// every machine sees the same set).
pub fn above_cases(n: usize) -> Vec<Case> {
    let needles = ["30g", "microcannula", "41g", "microcannula-1.5"];
    (0..n)
        .map(|i| {
            let f = |k: f64| ((i as f64 + 0.5) * k).fract();
            Case {
                needle: needles[i % 4],
                eye_seed: 100 + i as u64,
                render_seed: 1000 + 7 * i as u64,
                height: 100e-6 + 300e-6 * f(0.618_034),
                tilt_deg: [8.0 + 8.0 * f(0.414_214), 4.0 + 3.0 * f(0.414_214), 8.0 + 10.0 * f(0.414_214), 8.0 + 6.0 * f(0.414_214)][i % 4],
                yaw_deg: if i % 4 == 1 { 28.0 + 6.0 * f(0.732_051) } else { -8.0 + 16.0 * f(0.732_051) },
                roll: -0.6 + 1.2 * f(0.236_068),
                offset: [-200e-6 + 400e-6 * f(0.302_776), if i % 4 == 1 { 100e-6 * f(0.162_278) } else { -150e-6 + 300e-6 * f(0.162_278) }],
                noise_sigma: [0.0, 0.0, 4.0, 8.0, 0.0][i % 5],
                fault: OctFault::None,
            }
        })
        .collect()
}

/// Errors of one method over a set of volumes (µm, roll in degrees), and how many it rejected.
#[derive(Debug, Default, Clone, Serialize)]
pub struct Errors {
    pub tip: Vec<f64>,
    pub depth: Vec<f64>,
    pub roll_deg: Vec<f64>,
    pub rejected: usize,
}

impl Errors {
    fn push(&mut self, tip_um: f64, depth_um: f64, roll_deg: Option<f64>) {
        self.tip.push(tip_um);
        self.depth.push(depth_um);
        if let Some(r) = roll_deg {
            self.roll_deg.push(r);
        }
    }

    /// The SPEC §12 goal: every volume accepted, tip and depth mean ≤ 3 µm and max ≤ 10 µm.
    pub fn goal_met(&self) -> bool {
        let (t, d) = (summary(&self.tip), summary(&self.depth));
        self.rejected == 0 && t.n > 0 && t.ae <= 3.0 && t.me <= 10.0 && d.ae <= 3.0 && d.me <= 10.0
    }
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct Summary {
    pub n: usize,
    pub ae: f64,
    pub me: f64,
    pub rmse: f64,
    /// Half-width of the 95 % confidence interval of the mean (normal approximation).
    pub ci95: f64,
    /// 95th percentile.
    pub p95: f64,
}

pub fn summary(v: &[f64]) -> Summary {
    let n = v.len();
    if n == 0 {
        return Summary { n, ae: f64::NAN, me: f64::NAN, rmse: f64::NAN, ci95: f64::NAN, p95: f64::NAN };
    }
    let ae = v.iter().sum::<f64>() / n as f64;
    let me = v.iter().copied().fold(0.0, f64::max);
    let rmse = (v.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
    let sd = if n > 1 { (v.iter().map(|e| (e - ae).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt() } else { 0.0 };
    let p95 = perception::stats::quantile(v, 0.95).unwrap_or(f64::NAN);
    Summary { n, ae, me, rmse, ci95: 1.96 * sd / (n as f64).sqrt(), p95 }
}

pub fn row(name: &str, e: &Errors) -> String {
    let t = summary(&e.tip);
    let d = summary(&e.depth);
    let r = summary(&e.roll_deg);
    format!(
        "| {name:<16} | {:>3} | {:>3} | {:>6.2} | {:>6.2} | {:>6.2} | ±{:>5.2} | {:>6.2} | {:>6.2} | {:>6.2} | {:>6.2} | {:>5.2} | {:>5.2} |",
        t.n, e.rejected, t.ae, t.me, t.rmse, t.ci95, t.p95, d.ae, d.me, d.rmse, r.ae, r.me
    )
}

pub const HEADER: &str = "| method           |   n | rej | AE µm  | ME µm  | RMSE µm| 95%CI  | P95 µm | dAE µm | dME µm |dRMSE µm| roll AE ° | roll ME ° |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|";

/// Table 3.1: errors per method over the same volumes, and the default per needle.
#[derive(Debug, Clone, Serialize)]
pub struct Table31 {
    pub dims: [usize; 3],
    pub default: Errors,
    pub lm: Errors,
    pub grid: Errors,
    pub icp: Errors,
    pub visual: Errors,
    pub per_needle: Vec<(&'static str, Errors)>,
    /// Outliers and rejections of the default method, one line each, with their case.
    pub notes: Vec<String>,
}

impl Table31 {
    pub fn needle(&self, name: &str) -> Option<&Errors> {
        self.per_needle.iter().find(|(n, _)| *n == name).map(|(_, e)| e)
    }
}

/// Localize every case with each method; `progress` is called once per case.
pub fn table_3_1(cases: &[Case], dims: [usize; 3], progress: &mut dyn FnMut()) -> Result<Table31, AccuracyError> {
    let mut t = Table31 {
        dims,
        default: Errors::default(),
        lm: Errors::default(),
        grid: Errors::default(),
        icp: Errors::default(),
        visual: Errors::default(),
        per_needle: vec![("30g", Errors::default()), ("microcannula", Errors::default()), ("41g", Errors::default()), ("microcannula-1.5", Errors::default())],
        notes: Vec::new(),
    };
    for case in cases {
        let (volume, gt) = render_case(case, dims)?;
        if !(gt.depth < 0.0 && gt.needle_visible) {
            return Err(AccuracyError::CaseNotAbove(format!("{case:?}")));
        }
        let model = model_of(case.needle)?;
        let truth_depth = vertical_depth(&gt);
        for (method, refine) in [(PoseMethod::SrIcpLm, true), (PoseMethod::SrIcpLm, false), (PoseMethod::SrIcpGrid, false), (PoseMethod::Icp6Dof, false)] {
            let is_default = method == PoseMethod::SrIcpLm && refine;
            let l = localize(&volume, &model, None, &options(method, refine));
            let r = &l.result;
            let errs = match (method, refine) {
                (PoseMethod::SrIcpLm, true) => &mut t.default,
                (PoseMethod::SrIcpLm, false) => &mut t.lm,
                (PoseMethod::SrIcpGrid, _) => &mut t.grid,
                _ => &mut t.icp,
            };
            match (r.tip, r.depth) {
                (Some(tip), Some(depth)) if r.rejected.is_none() => {
                    let e = (tip - gt.tip).norm() * 1e6;
                    let de = (depth - truth_depth).abs() * 1e6;
                    let roll = r.roll.map(|roll| roll_error_deg(roll, gt.roll));
                    errs.push(e, de, roll);
                    if is_default {
                        if let Some((_, pn)) = t.per_needle.iter_mut().find(|(n, _)| *n == case.needle) {
                            pn.push(e, de, roll);
                        }
                        if e > 10.0 {
                            t.notes.push(format!("LM outlier {e:.1} µm: {case:?}"));
                        }
                        // The visual tip (centroid of the needle in its first B-scan), depth
                        // against the ILM the pipeline found under the estimated tip.
                        match (l.visual_tip, r.ilm_z_at_tip) {
                            (Some(v), Some(ilm)) => t.visual.push((v - gt.tip).norm() * 1e6, ((v.z - ilm) - truth_depth).abs() * 1e6, None),
                            _ => t.visual.rejected += 1,
                        }
                    }
                }
                _ => {
                    errs.rejected += 1;
                    if is_default {
                        t.visual.rejected += 1;
                        if let Some((_, pn)) = t.per_needle.iter_mut().find(|(n, _)| *n == case.needle) {
                            pn.rejected += 1;
                        }
                        t.notes.push(format!("LM rejected {:?}: {case:?}", r.rejected));
                    }
                }
            }
        }
        progress();
    }
    Ok(t)
}

fn goal_line(name: &str, e: &Errors) -> String {
    format!("goal (tip mean ≤ 3, max ≤ 10; depth mean ≤ 3, max ≤ 10 µm; all accepted) for {name}: {}", if e.goal_met() { "MET" } else { "NOT MET" })
}

pub fn table_3_1_markdown(t: &Table31) -> String {
    let [nx, ny, nz] = t.dims;
    let mut s = String::new();
    let _ = writeln!(s, "Table 3.1 (simulated, {nx}×{ny}×{nz}; microcannulas in 4 × 4 × 2 mm, the others 3 × 3 × 2 mm): tip error above the retina (AE, ME, RMSE, 95 % CI of the mean, P95), depth error (dAE, dME, dRMSE) and roll error");
    let _ = writeln!(s, "(perception's PoseMethod::Icp6Dof is plain 6-DOF ICP started from the Eq. 3.11 initial guess, independent of SR-ICP; benches/peer/localize_peer.py's Open3D ICP is the external baseline; the visual tip has no roll)\n");
    let _ = writeln!(s, "{HEADER}");
    for (name, e) in [("LM+6DOF (dflt)", &t.default), ("LM SR-ICP", &t.lm), ("GS SR-ICP", &t.grid), ("Icp6Dof", &t.icp), ("visual tip", &t.visual)] {
        let _ = writeln!(s, "{}", row(name, e));
    }
    let _ = writeln!(s, "\nPipeline default (LM SR-ICP + axis refinement) per needle:\n\n{HEADER}");
    for (name, e) in &t.per_needle {
        let _ = writeln!(s, "{}", row(name, e));
    }
    let _ = writeln!(s);
    for (name, e) in [("pipeline default", &t.default), ("LM SR-ICP 2-DOF", &t.lm), ("GS SR-ICP 2-DOF", &t.grid)] {
        let _ = writeln!(s, "- {}", goal_line(name, e));
    }
    for (name, e) in &t.per_needle {
        let _ = writeln!(s, "- {}", goal_line(name, e));
    }
    s
}

/// What `subretinal bench perception` sweeps.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct AccuracyConfig {
    pub dims: [usize; 3],
    /// Volumes above the retina for Table 3.1 (≥ 50 for the table).
    pub volumes: usize,
    /// 30G / 41G volumes per noise level (σ = 0…40 in steps of 4).
    pub noise_volumes: usize,
}

/// The whole report: Table 3.1, Table 5.1 / Eq. 5.7 for both microcannulas, the noise curve and
/// the rejections of unusable volumes.
#[derive(Debug, Clone, Serialize)]
pub struct AccuracyReport {
    pub config: AccuracyConfig,
    pub table_3_1: Table31,
    pub under_retina: Vec<UnderRetina>,
    pub noise: NoiseCurve,
    /// (volume, expected rejection, got, result empty).
    pub unusable: Vec<(String, Rejection, Option<Rejection>, bool)>,
}

/// Volumes the report renders, for a progress bar.
pub fn report_volumes(config: &AccuracyConfig) -> u64 {
    (config.volumes + 11 * config.noise_volumes) as u64
}

pub fn accuracy_report(config: AccuracyConfig, progress: &mut dyn FnMut()) -> Result<AccuracyReport, AccuracyError> {
    let table = table_3_1(&above_cases(config.volumes), config.dims, progress)?;
    let mut under_retina = Vec::new();
    for (model, label, bench) in [
        (NeedleModel::builtin("microcannula"), "built-in microcannula (3 mm thin part)", &BENCH_BUILTIN),
        (short_cannula().ok(), "microcannula with 1.5 mm thin part", &BENCH_SHORT),
    ] {
        let model = model.ok_or_else(|| AccuracyError::UnknownNeedle("microcannula".into()))?;
        under_retina.push(cannula_under_retina(&model, label, bench)?);
    }
    let noise = noise_curve(config.noise_volumes, config.dims, progress)?;
    let unusable = unusable_volume_rejections(config.dims)?;
    Ok(AccuracyReport { config, table_3_1: table, under_retina, noise, unusable })
}

impl AccuracyReport {
    pub fn markdown(&self) -> String {
        let mut s = String::from("# Perception accuracy on the OCT simulator's volumes\n\n");
        let _ = writeln!(s, "Generated by `subretinal bench perception` (commit volumes are seeded: the same figures on every machine).\n");
        s += &table_3_1_markdown(&self.table_3_1);
        if !self.table_3_1.notes.is_empty() {
            let _ = writeln!(s, "\nRejected or > 10 µm off (default method):\n");
            for n in &self.table_3_1.notes {
                let _ = writeln!(s, "- {n}");
            }
        }
        for u in &self.under_retina {
            let _ = writeln!(s, "\n## {}\n\n{}", u.label, u.text);
        }
        let _ = writeln!(s, "\n## Noise\n\n{}\n![raw](noise_curve_raw.svg) ![gated](noise_curve.svg)\n", noise_markdown(&self.noise));
        let _ = writeln!(s, "## Unusable volumes\n\n| volume | expected | got | no estimate |\n|---|---|---|---|");
        for (name, expected, got, empty) in &self.unusable {
            let _ = writeln!(s, "| {name} | {expected:?} | {got:?} | {empty} |");
        }
        s
    }
}
