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

/// The microcannula with a 1.5 mm thin part and a 0.4 mm joint (perception's own Ch. 5 test
/// uses the same): with the built-in 3 mm thin part the main body leaves a 4 mm field at the
/// half-resolution poses used here, and Eq. 5.7 needs the body in view.
pub fn short_cannula() -> Result<NeedleModel, AccuracyError> {
    let base = NeedleModel::builtin("microcannula").ok_or_else(|| AccuracyError::UnknownNeedle("microcannula".into()))?;
    Ok(NeedleModel { thin_length: Some(1.5e-3), taper_length: Some(0.4e-3), ..base })
}

fn render_model(scene: &Scene, case: &Case, model: &NeedleModel, tip_o: &Vector3<f64>, seed: u64) -> Result<Volume, AccuracyError> {
    let axis_w = scene.scanner.pose_wo.rotation * Scene::axis_o(case);
    let state = NeedleState::new(scene.scanner.w_from_o(tip_o), axis_w, case.roll);
    Ok(render(&scene.eye, model, Some(&state), &scene.scanner, &RenderOptions::default(), seed)?)
}

/// Where the bench experiment of Table 5.1 / Eq. 5.7 puts the needle and the field.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct BenchSetup {
    pub field: [f64; 3],
    /// The undeformed ILM at the target at this fraction of the depth range.
    pub ilm_fraction: f64,
    /// Tip above the retina (fractions of the field's x and y), its height above the ILM (m).
    pub tip_xy: [f64; 2],
    pub height: f64,
    pub tilt_deg: f64,
}

/// The 1.5 mm cannula: the 4 × 4 × 2 mm field of thesis Ch. 5, tilt 12°.
pub const BENCH_SHORT: BenchSetup = BenchSetup { field: SCAN_RANGE_4MM, ilm_fraction: 0.6, tip_xy: [0.5, 0.375], height: 120e-6, tilt_deg: 12.0 };

/// The built-in cannula (3 mm thin part + 0.5 mm joint): Eq. 5.7 needs its main body in view
/// both above the retina and with the tip 200 µm under the ILM, in the same field. In a 4 mm
/// field that is impossible: with the tip in the field the body starts 3.5 mm·cos(tilt) behind
/// it, at or beyond the field's edge, and at the 12° of the short cannula's bench it also rises
/// 0.74 mm + its 0.45 mm radius above the tip, out of the 2 mm depth range. So, as a bench
/// experiment like the thesis's (a micromanipulator over a phantom, Ch. 5.5.1), a 6 × 6 × 2 mm
/// field (11.7 µm × 47 µm × 2 µm at 512 × 128 × 1024, iOCT engines scan up to 16 mm), the ILM at
/// 0.75 of the depth range and a shallower approach of 10°: then the tip starts 100 µm above
/// the ILM at y = 1.9 mm with C2 at y ≈ 5.3 mm, and 1.7 mm of advance along the axis take it
/// 200 µm under the ILM at y ≈ 0.2 mm with the body still above the retina and in the range.
/// The closed loop cannot use such a pose: the workflow approaches at ~62° (trocar to target),
/// where the body is 3.1 mm above the tip; microcannula_image runs without the calibration.
pub const BENCH_BUILTIN: BenchSetup = BenchSetup { field: [6e-3, 6e-3, 2e-3], ilm_fraction: 0.75, tip_xy: [0.5, 0.317], height: 100e-6, tilt_deg: 10.0 };

/// Table 5.1: the needle calibration against the truth (µm).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Table51 {
    /// (truth, calibrated) thin-part diameter d1, body diameter d2, tip→C2 length l.
    pub d1: (f64, f64),
    pub d2: (f64, f64),
    pub l: (f64, f64),
    /// Calibrated tip's distance from the truth.
    pub tip_error: f64,
}

/// Table 5.1 and the tip under the retina by Eq. 5.7 for one microcannula model.
#[derive(Debug, Clone, Serialize)]
pub struct UnderRetina {
    pub label: String,
    pub bench: BenchSetup,
    /// None: the calibration from the volumes above the retina failed (its reason in `text`).
    pub table_5_1: Option<Table51>,
    pub errors: Errors,
    /// Whether every volume under the retina was declined (`TipUndetermined`) without the
    /// calibration: a needle in the tissue is never guessed.
    pub undetermined_without_calibration: bool,
    /// Table 5.1 and the per-depth lines, Markdown.
    pub text: String,
}

/// Table 5.1 and the tip/depth under the retina by Eq. 5.7: calibrate from 5 full-resolution
/// volumes above the retina, advance the needle along its axis to 80…200 µm under the ILM,
/// localize with the calibration. (At half resolution — 62.5 µm between B-scans in the 4 mm
/// field — the main body's axis n2 is 0.35° off, and Eq. 5.7's 1.9 mm lever arm turns that into
/// ~15 µm.)
pub fn cannula_under_retina(model: &NeedleModel, label: &str, bench: &BenchSetup) -> Result<UnderRetina, AccuracyError> {
    let case = Case {
        needle: "microcannula",
        eye_seed: 77,
        render_seed: 500,
        height: bench.height,
        tilt_deg: bench.tilt_deg,
        yaw_deg: 1.7,
        roll: 0.05,
        offset: [0.0, 0.0],
        noise_sigma: 0.0,
        fault: OctFault::None,
    };
    // The scene is placed as for the half-resolution sweep, then scanned at full resolution.
    let mut scene = Scene::with_field(&case, HALF, bench.field, bench.ilm_fraction)?;
    scene.scanner.dims = FULL;
    let f = bench.field;
    let (x, y) = (bench.tip_xy[0] * f[0], bench.tip_xy[1] * f[1]);
    let above = Vector3::new(x, y, scene.ilm_z(x, y) - case.height);
    let volumes = (0..5).map(|k| render_model(&scene, &case, model, &above, 500 + k)).collect::<Result<Vec<_>, _>>()?;
    let truth = truth_of(&volumes[0], &|| label.to_string())?;
    let opts = LocalizeOptions::default();
    let mut out = UnderRetina {
        label: label.to_string(),
        bench: *bench,
        table_5_1: None,
        errors: Errors::default(),
        undetermined_without_calibration: true,
        text: String::new(),
    };
    let s = &mut out.text;
    let cal = match calibrate_needle(&volumes, model, &opts) {
        Ok(c) => c,
        Err(e) => {
            let _ = writeln!(s, "{label}: calibration from 5 volumes above the retina FAILED: {e}");
            return Ok(out);
        }
    };
    let d1 = model.tip_diameter() * 1e6;
    let d2 = model.diameter * 1e6;
    // l: tip to the main body's start C2 (truth: thin part + joint along the axis).
    let l_truth = (model.thin_length.unwrap_or(0.0) + model.taper_length.unwrap_or(0.0)) * 1e6;
    let l_est = (cal.tip - cal.body_start).norm() * 1e6;
    out.table_5_1 = Some(Table51 {
        d1: (d1, cal.thin_diameter * 1e6),
        d2: (d2, cal.body_diameter * 1e6),
        l: (l_truth, l_est),
        tip_error: (cal.tip - truth.tip).norm() * 1e6,
    });
    let _ = writeln!(
        s,
        "Table 5.1 ({label}; 5 volumes above the retina, {:.0} × {:.0} × {:.0} mm at 512 × 128 × 1024, tilt {:.0}°):\n",
        f[0] * 1e3,
        f[1] * 1e3,
        f[2] * 1e3,
        bench.tilt_deg
    );
    let _ = writeln!(s, "| quantity | truth | calibrated | error |\n|---|---|---|---|");
    let _ = writeln!(s, "| d1 thin Ø µm | {d1:.1} | {:.1} | {:+.1} |", cal.thin_diameter * 1e6, cal.thin_diameter * 1e6 - d1);
    let _ = writeln!(s, "| d2 body Ø µm | {d2:.1} | {:.1} | {:+.1} |", cal.body_diameter * 1e6, cal.body_diameter * 1e6 - d2);
    let _ = writeln!(s, "| l tip→C2 µm | {l_truth:.1} | {l_est:.1} | {:+.1} |", l_est - l_truth);
    let _ = writeln!(s, "| tip T µm | — | spread {:.1} | {:.1} |", cal.tip_spread * 1e6, (cal.tip - truth.tip).norm() * 1e6);
    let _ = writeln!(s, "| thin axis n1 ° | — | — | {:.3} |", cal.thin_axis.angle(&truth.axis).to_degrees());
    let _ = writeln!(s, "| body axis n2 ° | — | — | {:.3} |", cal.body_axis.angle(&truth.axis).to_degrees());
    let _ = writeln!(s, "| bevel angle ° | {:.1} | {} | |\n", model.bevel_deg, cal.bevel_angle.map(|a| format!("{:.1}", a.to_degrees())).unwrap_or("—".into()));
    let axis = Scene::axis_o(&case);
    for (k, target_depth) in [80e-6, 100e-6, 120e-6, 150e-6, 180e-6, 200e-6].into_iter().enumerate() {
        // Advance along the axis until the tip is `target_depth` under the (undeformed) ILM, by
        // bisection (the depth grows monotonically with the advance; a Newton step on axis.z
        // alone diverges at a shallow tilt where the ILM's own slope matters).
        let depth_at = |a: f64| {
            let t = above + axis * a;
            t.z - scene.ilm_z(t.x, t.y)
        };
        let (mut lo, mut hi) = (0.0, 6e-3);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if depth_at(mid) < target_depth {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let tip = above + axis * (0.5 * (lo + hi));
        let v = render_model(&scene, &case, model, &tip, 900 + k as u64)?;
        let gt = truth_of(&v, &|| format!("{label} at {target_depth}"))?;
        let l = localize(&v, model, Some(&cal), &opts);
        match (l.result.tip, l.result.depth) {
            (Some(t), Some(d)) if l.result.rejected.is_none() => {
                let roll = l.result.roll.map(|r| roll_error_deg(r, gt.roll));
                out.errors.push((t - gt.tip).norm() * 1e6, (d - vertical_depth(&gt)).abs() * 1e6, roll);
                let e = (t - gt.tip) * 1e6;
                let _ = writeln!(
                    s,
                    "- {label} at {:.0} µm: tip error ({:+.1}, {:+.1}, {:+.1}) µm, depth {:.1} vs {:.1} µm, ILM z {:.1} vs {:.1} µm",
                    target_depth * 1e6,
                    e.x,
                    e.y,
                    e.z,
                    d * 1e6,
                    vertical_depth(&gt) * 1e6,
                    l.result.ilm_z_at_tip.unwrap_or(f64::NAN) * 1e6,
                    gt.ilm_z_at_tip * 1e6
                );
            }
            _ => {
                out.errors.rejected += 1;
                let _ = writeln!(s, "- {label} under the retina at {:.0} µm: {:?}", target_depth * 1e6, l.result.rejected);
            }
        }
        // Without the calibration the tip in tissue is declined, never guessed.
        out.undetermined_without_calibration &= localize(&v, model, None, &opts).result.rejected == Some(Rejection::TipUndetermined);
    }
    let _ = writeln!(s, "\nTip under the retina by Eq. 5.7 ({label}):\n\n{HEADER}\n{}\n", row("Eq. 5.7", &out.errors));
    let _ = writeln!(s, "- {}", goal_line(label, &out.errors));
    Ok(out)
}

/// One point of the noise curve: (σ, mean tip error µm, max µm, accepted, total).
pub type NoisePoint = (f64, f64, f64, usize, usize);

/// The noise curve twice over the same volumes: `raw` with the TooNoisy gate off (what the
/// pipeline itself makes of the volume, the thesis's Fig. 4.11 view) and `gated` with the
/// default gates (what a caller receives).
#[derive(Debug, Clone, Serialize)]
pub struct NoiseCurve {
    pub raw: Vec<NoisePoint>,
    pub gated: Vec<NoisePoint>,
    /// Measured noise σ (the gate's quantity) per added σ: (min, max) over the volumes.
    pub measured: Vec<(f64, f64)>,
}

/// Error vs additive noise (thesis Fig. 4.11): σ = 0…40 in steps of 4 over `per_sigma` 30G and
/// 41G volumes each; `progress` is called once per volume.
pub fn noise_curve(per_sigma: usize, dims: [usize; 3], progress: &mut dyn FnMut()) -> Result<NoiseCurve, AccuracyError> {
    let base: Vec<Case> = above_cases(3 * per_sigma).into_iter().filter(|c| !is_cannula(c.needle)).take(per_sigma).collect();
    let gated_options = LocalizeOptions::default();
    let mut raw_options = LocalizeOptions::default();
    raw_options.gates.max_noise_sigma = f64::INFINITY;
    let mut curve = NoiseCurve { raw: Vec::new(), gated: Vec::new(), measured: Vec::new() };
    for k in 0..=10 {
        let sigma = 4.0 * k as f64;
        let (mut raw, mut gated) = (Vec::new(), Vec::new());
        let mut measured = (f64::INFINITY, f64::NEG_INFINITY);
        for c in &base {
            let case = Case { noise_sigma: sigma, ..c.clone() };
            let (v, gt) = render_case(&case, dims)?;
            let model = model_of(c.needle)?;
            for (options, errors) in [(&raw_options, &mut raw), (&gated_options, &mut gated)] {
                let l = localize(&v, &model, None, options);
                if let Some(q) = &l.quality {
                    measured = (measured.0.min(q.noise_sigma), measured.1.max(q.noise_sigma));
                }
                if let (Some(t), None) = (l.result.tip, &l.result.rejected) {
                    errors.push((t - gt.tip).norm() * 1e6);
                }
            }
            progress();
        }
        let point = |e: &[f64]| {
            let s = summary(e);
            (sigma, s.ae, s.me, e.len(), base.len())
        };
        curve.raw.push(point(&raw));
        curve.gated.push(point(&gated));
        curve.measured.push(measured);
    }
    Ok(curve)
}

/// A hand-written SVG of a noise curve (no plotting crate in Cargo.lock): mean and max tip
/// error and the accepted fraction against σ, for a person to look at.
pub fn noise_svg(curve: &[NoisePoint], title: &str) -> String {
    let (w, h, l, b) = (640.0, 400.0, 60.0, 50.0);
    let ymax = curve.iter().map(|c| if c.2.is_finite() { c.2 } else { 0.0 }).fold(10.0f64, f64::max).ceil();
    let px = |s: f64| l + (s / 40.0) * (w - l - 20.0);
    let py = |e: f64| h - b - (e / ymax) * (h - b - 30.0);
    let mut svg = format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{}\" y=\"18\" text-anchor=\"middle\">{title}</text>\n", w / 2.0);
    let _ = writeln!(
        svg,
        "<line x1=\"{l}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"black\"/><line x1=\"{l}\" y1=\"30\" x2=\"{l}\" y2=\"{}\" stroke=\"black\"/>",
        h - b,
        w - 20.0,
        h - b,
        h - b
    );
    for k in 0..=10 {
        let s = 4.0 * k as f64;
        let _ = writeln!(svg, "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{s:.0}</text>", px(s), h - b + 16.0);
    }
    for k in 0..=5 {
        let e = ymax * k as f64 / 5.0;
        let _ = writeln!(
            svg,
            "<text x=\"{}\" y=\"{}\" text-anchor=\"end\">{e:.1}</text><line x1=\"{l}\" y1=\"{y}\" x2=\"{}\" y2=\"{y}\" stroke=\"#ddd\"/>",
            l - 6.0,
            py(e) + 4.0,
            w - 20.0,
            y = py(e)
        );
    }
    let _ = writeln!(svg, "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">σ (grey levels)</text><text x=\"16\" y=\"{}\" transform=\"rotate(-90 16 {})\" text-anchor=\"middle\">tip error (µm)</text>", w / 2.0, h - 12.0, h / 2.0, h / 2.0);
    let line = |f: &dyn Fn(&NoisePoint) -> f64, colour: &str| {
        let pts: Vec<String> = curve.iter().filter(|c| f(c).is_finite()).map(|c| format!("{:.1},{:.1}", px(c.0), py(f(c)))).collect();
        format!("<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\" points=\"{}\"/>\n", pts.join(" "))
    };
    svg += &line(&|c| c.1, "#1f77b4");
    svg += &line(&|c| c.2, "#d62728");
    svg += &line(&|c| ymax * c.3 as f64 / c.4.max(1) as f64, "#999");
    let _ = writeln!(svg, "<line x1=\"{}\" y1=\"{y}\" x2=\"{}\" y2=\"{y}\" stroke=\"#1f77b4\" stroke-dasharray=\"4\"/><line x1=\"{}\" y1=\"{y2}\" x2=\"{}\" y2=\"{y2}\" stroke=\"#d62728\" stroke-dasharray=\"4\"/>", l, w - 20.0, l, w - 20.0, y = py(3.0), y2 = py(10.0));
    let _ = writeln!(svg, "<text x=\"{x}\" y=\"124\" fill=\"#1f77b4\">mean</text><text x=\"{x}\" y=\"138\" fill=\"#d62728\">max</text><text x=\"{x}\" y=\"152\" fill=\"#999\">accepted fraction (× y-range)</text><text x=\"{x}\" y=\"166\">dashed: goals 3 / 10 µm</text>", x = l + 12.0);
    svg += "</svg>\n";
    svg
}

pub fn noise_markdown(curve: &NoiseCurve) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Noise robustness (OctFault::noise_burst on every B-scan): raw = TooNoisy gate off, gated = default gates (max measured σ {})\n",
        LocalizeOptions::default().gates.max_noise_sigma
    );
    let _ = writeln!(
        s,
        "| added σ | measured σ | raw accepted | raw mean µm | raw max µm | gated accepted | gated mean µm | gated max µm |\n|---|---|---|---|---|---|---|---|"
    );
    for ((r, g), m) in curve.raw.iter().zip(&curve.gated).zip(&curve.measured) {
        let _ = writeln!(s, "| {:.0} | {:.1}–{:.1} | {}/{} | {:.2} | {:.2} | {}/{} | {:.2} | {:.2} |", r.0, m.0, m.1, r.3, r.4, r.1, r.2, g.3, g.4, g.1, g.2);
    }
    s
}

/// The SVG files of a noise curve: (file name, content).
pub fn noise_svgs(curve: &NoiseCurve) -> [(&'static str, String); 2] {
    [
        ("noise_curve_raw.svg", noise_svg(&curve.raw, "Tip error vs additive noise σ, TooNoisy gate off (grey: fraction localized)")),
        ("noise_curve.svg", noise_svg(&curve.gated, "Tip error vs additive noise σ, default gates (grey: fraction accepted)")),
    ]
}

/// The blank, saturated, needle-absent and needle-free volumes of the first case, each with the
/// rejection it must give and the one it got.
pub fn unusable_volume_rejections(dims: [usize; 3]) -> Result<Vec<(String, Rejection, Option<Rejection>, bool)>, AccuracyError> {
    let base = above_cases(1).remove(0);
    let model = model_of(base.needle)?;
    let opts = LocalizeOptions::default();
    let scene = Scene::new(&base, dims)?;
    let tip = scene.tip_o(&base);
    let mut out = Vec::new();
    for (fault, expected) in
        [(OctFault::Blank, Rejection::Blank), (OctFault::Saturated, Rejection::Saturated), (OctFault::NeedleAbsent, Rejection::NeedleAbsent)]
    {
        let v = scene.render_at(&Case { fault, ..base.clone() }, &tip, true)?;
        let r = localize(&v, &model, None, &opts).result;
        let empty = r.tip.is_none() && r.depth.is_none() && r.confidence == 0.0;
        out.push((format!("{fault:?}"), expected, r.rejected, empty));
    }
    let free = scene.render_at(&base, &tip, false)?;
    let r = localize(&free, &model, None, &opts).result;
    let empty = r.tip.is_none() && r.depth.is_none() && r.confidence == 0.0;
    out.push(("needle-free".into(), Rejection::NeedleAbsent, r.rejected, empty));
    Ok(out)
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
