//! Perception accuracy on volumes of the product's OCT simulator (issue 5 "Show" and "Measure",
//! SPEC §5, §12): the thesis's Table 3.1 (tip above the retina by LM SR-ICP, grid SR-ICP, plain
//! 6-DOF ICP and the visual tip), Table 5.1 (needle calibration vs truth), the tip/depth under the
//! retina by Eq. 5.7, the error-vs-noise curve (Fig. 4.11) and the rejection of unusable volumes.
//!
//! Why here and not in `perception`: perception must not depend on the simulator (`devices`);
//! the root package sees both, so this is where the pipeline meets the renderer it will face in
//! closed-loop runs (speckle, galvanometer distortion, mirror ghost, shadows), not only
//! perception's own fixture.
//!
//! Every volume is seeded; every figure printed here is reproducible with
//! `cargo test --release --test perception_accuracy -- --nocapture`. The SPEC §12 goals are
//! asserted where they hold; where one does not, the gap is printed (and listed in the report),
//! never hidden by a weaker bound. The extended sweep is `#[ignore]`d.

use devices::oct::{render, NeedleState, OctFault, OctScanner, RenderOptions, SCAN_RANGE_3MM, SCAN_RANGE_4MM};
use devices::{EyeModel, EyeParams};
use nalgebra::Vector3;
use perception::pose::PoseMethod;
use perception::{calibrate_needle, localize, GroundTruth, LocalizeOptions, NeedleModel, Rejection, Volume};
use std::fmt::Write as _;
use std::path::PathBuf;

/// Half resolution (SPEC §3 allows lower resolutions): 256 A-scans × 64 B-scans × 512 px.
const HALF: [usize; 3] = [256, 64, 512];

/// `PERCEPTION_ACCURACY_DIMS=full` renders the sweep at full resolution (512 × 128 × 1024; for
/// the `#[ignore]`d extended run — the default suite stays within its time budget at half).
fn dims() -> [usize; 3] {
    match std::env::var("PERCEPTION_ACCURACY_DIMS").as_deref() {
        Ok("full") => [512, 128, 1024],
        _ => HALF,
    }
}

/// One simulated acquisition.
#[derive(Debug, Clone)]
struct Case {
    needle: &'static str,
    eye_seed: u64,
    render_seed: u64,
    /// Tip height above the ILM (m); negative: under it.
    height: f64,
    /// Descent of the axis below the horizontal (deg), its yaw off the B-scan direction (deg),
    /// its roll (rad).
    tilt_deg: f64,
    yaw_deg: f64,
    roll: f64,
    /// Lateral offset of the tip from its nominal place (m).
    offset: [f64; 2],
    /// Extra Gaussian noise on every B-scan (grey levels), 0 for none.
    noise_sigma: f64,
    fault: OctFault,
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
struct Scene {
    eye: EyeModel,
    scanner: OctScanner,
}

impl Scene {
    fn new(case: &Case) -> Scene {
        Self::with_field(case, case.field(), 0.6)
    }

    /// The scene in a `field` with the undeformed ILM at the target at `ilm_fraction` of the
    /// depth range.
    fn with_field(case: &Case, field: [f64; 3], ilm_fraction: f64) -> Scene {
        let eye = EyeModel::new(EyeParams::builtin(), case.eye_seed);
        // The ILM is put at 0.6 of the depth range (the scanner's default is a third): a needle
        // 100–400 µm above the ILM has its top surface 0.16–0.9 mm higher still (its diameter
        // plus the rise of the bevel or the microcannula's thin part), and that top surface — the
        // arcs SR-ICP fits — must stay inside the range, not only its mirror ghost.
        let target = eye.target_on_ilm();
        let up = Vector3::new(0.0, 0.0, 1.0) * (ilm_fraction - 1.0 / 3.0) * field[2];
        let scanner = OctScanner::centred_on(&(target + up), dims(), field).unwrap();
        Scene { eye, scanner }
    }

    /// z (frame O) of the undeformed ILM on the O column (x, y), by bisection of the eye model.
    fn ilm_z(&self, x: f64, y: f64) -> f64 {
        let at = |z: f64| -self.eye.depth_below_ilm(&self.scanner.w_from_o(&Vector3::new(x, y, z)));
        let (mut lo, mut hi) = (-2e-3, 4e-3);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if at(mid) > 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 * (lo + hi)
    }

    /// Tip in O for a case: near the target laterally, `height` above the ILM.
    fn tip_o(&self, case: &Case) -> Vector3<f64> {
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

    fn axis_o(case: &Case) -> Vector3<f64> {
        let (t, w) = (case.tilt_deg.to_radians(), case.yaw_deg.to_radians());
        // Base toward +y (the tip in the low-y B-scans), descending into +z (deeper).
        Vector3::new(w.sin() * t.cos(), -w.cos() * t.cos(), t.sin())
    }

    fn render_at(&self, case: &Case, tip_o: &Vector3<f64>, with_needle: bool) -> Volume {
        let model = model_of(case.needle);
        let axis_w = self.scanner.pose_wo.rotation * Self::axis_o(case);
        let state = NeedleState::new(self.scanner.w_from_o(tip_o), axis_w, case.roll);
        let fault = match (case.fault, case.noise_sigma) {
            (OctFault::None, s) if s > 0.0 => OctFault::noise_burst(s),
            (f, _) => f,
        };
        let options = RenderOptions { fault, ..RenderOptions::default() };
        render(&self.eye, &model, with_needle.then_some(&state), &self.scanner, &options, case.render_seed).unwrap()
    }
}

/// The needle of a case: the three built-ins, and "microcannula-1.5" ([`short_cannula`]).
fn model_of(name: &str) -> NeedleModel {
    if name == "microcannula-1.5" {
        short_cannula()
    } else {
        NeedleModel::builtin(name).unwrap()
    }
}

fn is_cannula(name: &str) -> bool {
    name.starts_with("microcannula")
}

fn render_case(case: &Case) -> (Volume, GroundTruth) {
    let scene = Scene::new(case);
    let tip = scene.tip_o(case);
    let v = scene.render_at(case, &tip, true);
    let gt = v.meta.ground_truth.clone().unwrap();
    (v, gt)
}

/// Depth truth as perception measures it: along O.z from the undeformed ILM to the tip.
fn vertical_depth(gt: &GroundTruth) -> f64 {
    gt.tip.z - gt.ilm_z_at_tip
}

/// `refine` releases the axis after the 2-DOF solve (the pipeline's default); without it each
/// method is what its name says, which is what Table 3.1 compares.
fn options(method: PoseMethod, refine: bool) -> LocalizeOptions {
    let mut o = LocalizeOptions::default();
    o.pose.method = method;
    o.pose.refine_axis = refine;
    o
}

/// The 50+ cases above the retina: three needles × eye seeds × heights × tilts × yaws × rolls ×
/// noise, deterministically spread (a low-discrepancy walk, not a random draw, so every run and
/// every machine sees the same set).
fn above_cases(n: usize) -> Vec<Case> {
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

/// Errors of one method over a set of volumes (µm), and how many it rejected.
#[derive(Default, Clone)]
struct Errors {
    tip: Vec<f64>,
    depth: Vec<f64>,
    rejected: usize,
}

#[derive(Clone, Copy)]
struct Summary {
    n: usize,
    ae: f64,
    me: f64,
    rmse: f64,
    /// Half-width of the 95 % confidence interval of the mean (normal approximation).
    ci95: f64,
    /// 95th percentile.
    p95: f64,
}

fn summary(v: &[f64]) -> Summary {
    let n = v.len();
    if n == 0 {
        return Summary { n, ae: f64::NAN, me: f64::NAN, rmse: f64::NAN, ci95: f64::NAN, p95: f64::NAN };
    }
    let ae = v.iter().sum::<f64>() / n as f64;
    let me = v.iter().copied().fold(0.0, f64::max);
    let rmse = (v.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
    let sd = if n > 1 { (v.iter().map(|e| (e - ae).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt() } else { 0.0 };
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let p95 = s[((0.95 * n as f64).ceil() as usize).clamp(1, n) - 1];
    Summary { n, ae, me, rmse, ci95: 1.96 * sd / (n as f64).sqrt(), p95 }
}

fn row(name: &str, e: &Errors) -> String {
    let t = summary(&e.tip);
    let d = summary(&e.depth);
    format!(
        "| {name:<14} | {:>3} | {:>3} | {:>6.2} | {:>6.2} | {:>6.2} | ±{:>5.2} | {:>6.2} | {:>6.2} | {:>6.2} | {:>6.2} |",
        t.n, e.rejected, t.ae, t.me, t.rmse, t.ci95, t.p95, d.ae, d.me, d.rmse
    )
}

const HEADER: &str =
    "| method         |   n | rej | AE µm  | ME µm  | RMSE µm| 95%CI  | P95 µm | dAE µm | dME µm |dRMSE µm|\n|---|---|---|---|---|---|---|---|---|---|---|";

struct Table31 {
    default: Errors,
    lm: Errors,
    grid: Errors,
    icp: Errors,
    visual: Errors,
    per_needle: Vec<(&'static str, Errors)>,
}

fn table_3_1(cases: &[Case]) -> Table31 {
    let mut t = Table31 {
        default: Errors::default(),
        lm: Errors::default(),
        grid: Errors::default(),
        icp: Errors::default(),
        visual: Errors::default(),
        per_needle: vec![("30g", Errors::default()), ("microcannula", Errors::default()), ("41g", Errors::default()), ("microcannula-1.5", Errors::default())],
    };
    for case in cases {
        let (volume, gt) = render_case(case);
        assert!(gt.depth < 0.0 && gt.needle_visible, "{case:?}: tip must be above the ILM and visible");
        let model = model_of(case.needle);
        let truth_depth = vertical_depth(&gt);
        for (method, refine, errs) in [
            (PoseMethod::SrIcpLm, true, &mut t.default),
            (PoseMethod::SrIcpLm, false, &mut t.lm),
            (PoseMethod::SrIcpGrid, false, &mut t.grid),
            (PoseMethod::Icp6Dof, false, &mut t.icp),
        ] {
            let l = localize(&volume, &model, None, &options(method, refine));
            let r = &l.result;
            match (r.tip, r.depth) {
                (Some(tip), Some(depth)) if r.rejected.is_none() => {
                    let e = (tip - gt.tip).norm() * 1e6;
                    errs.tip.push(e);
                    errs.depth.push((depth - truth_depth).abs() * 1e6);
                    if method == PoseMethod::SrIcpLm && refine {
                        let pn = t.per_needle.iter_mut().find(|(n, _)| *n == case.needle).unwrap();
                        pn.1.tip.push(e);
                        pn.1.depth.push((depth - truth_depth).abs() * 1e6);
                        if e > 10.0 {
                            println!("  LM outlier {e:.1} µm: {case:?}");
                        }
                    }
                    if method == PoseMethod::SrIcpLm && refine {
                        // The visual tip (centroid of the needle in its first B-scan), depth
                        // against the ILM the pipeline found under the estimated tip.
                        match (l.visual_tip, r.ilm_z_at_tip) {
                            (Some(v), Some(ilm)) => {
                                t.visual.tip.push((v - gt.tip).norm() * 1e6);
                                t.visual.depth.push(((v.z - ilm) - truth_depth).abs() * 1e6);
                            }
                            _ => t.visual.rejected += 1,
                        }
                    }
                }
                _ => {
                    errs.rejected += 1;
                    if method == PoseMethod::SrIcpLm && refine {
                        t.visual.rejected += 1;
                        t.per_needle.iter_mut().find(|(n, _)| *n == case.needle).unwrap().1.rejected += 1;
                        println!("  LM rejected {:?}: {case:?}", r.rejected);
                    }
                }
            }
        }
    }
    t
}

fn print_table_3_1(t: &Table31) {
    let [nx, ny, nz] = dims();
    println!("Table 3.1 (simulated, {nx}×{ny}×{nz}; microcannulas in 4 × 4 × 2 mm, the others 3 × 3 × 2 mm): tip error above the retina (AE, ME, RMSE, 95 % CI of the mean, P95) and depth error (dAE, dME, dRMSE)");
    println!("(perception's PoseMethod::Icp6Dof is plain 6-DOF ICP started from the Eq. 3.11 initial guess, independent of SR-ICP; benches/peer/localize_peer.py's Open3D ICP is the external baseline)");
    println!("{HEADER}");
    for (name, e) in [("LM+6DOF (dflt)", &t.default), ("LM SR-ICP", &t.lm), ("GS SR-ICP", &t.grid), ("Icp6Dof", &t.icp), ("visual tip", &t.visual)] {
        println!("{}", row(name, e));
    }
    println!("Pipeline default (LM SR-ICP + axis refinement) per needle:");
    for (name, e) in &t.per_needle {
        println!("{}", row(name, e));
    }
}

/// The microcannula with a 1.5 mm thin part and a 0.4 mm joint (perception's own Ch. 5 test
/// uses the same): with the built-in 3 mm thin part the main body leaves a 4 mm field at the
/// half-resolution poses used here, and Eq. 5.7 needs the body in view.
fn short_cannula() -> NeedleModel {
    NeedleModel { thin_length: Some(1.5e-3), taper_length: Some(0.4e-3), ..NeedleModel::builtin("microcannula").unwrap() }
}

/// Full resolution: at half resolution (62.5 µm between B-scans in the 4 mm field) the main
/// body's axis n2 is 0.35° off, and Eq. 5.7's 1.9 mm lever arm turns that into ~15 µm.
const FULL: [usize; 3] = [512, 128, 1024];

fn render_model(scene: &Scene, case: &Case, model: &NeedleModel, tip_o: &Vector3<f64>, seed: u64) -> Volume {
    let axis_w = scene.scanner.pose_wo.rotation * Scene::axis_o(case);
    let state = NeedleState::new(scene.scanner.w_from_o(tip_o), axis_w, case.roll);
    render(&scene.eye, model, Some(&state), &scene.scanner, &RenderOptions::default(), seed).unwrap()
}

/// Where the bench experiment of Table 5.1 / Eq. 5.7 puts the needle and the field.
struct BenchSetup {
    field: [f64; 3],
    /// The undeformed ILM at the target at this fraction of the depth range.
    ilm_fraction: f64,
    /// Tip above the retina (fractions of the field's x and y), its height above the ILM (m).
    tip_xy: [f64; 2],
    height: f64,
    tilt_deg: f64,
}

/// The 1.5 mm cannula: the 4 × 4 × 2 mm field of thesis Ch. 5, tilt 12°.
const BENCH_SHORT: BenchSetup = BenchSetup { field: SCAN_RANGE_4MM, ilm_fraction: 0.6, tip_xy: [0.5, 0.375], height: 120e-6, tilt_deg: 12.0 };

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
const BENCH_BUILTIN: BenchSetup = BenchSetup { field: [6e-3, 6e-3, 2e-3], ilm_fraction: 0.75, tip_xy: [0.5, 0.317], height: 100e-6, tilt_deg: 10.0 };

/// Table 5.1 and the tip/depth under the retina by Eq. 5.7: calibrate from 5 volumes above the
/// retina, advance the needle along its axis to 80…200 µm under the ILM, localize with the
/// calibration. Returns (tip errors, depth errors) in µm and whether the calibration was made.
fn cannula_under_retina(model: &NeedleModel, label: &str, bench: &BenchSetup, verbose: bool) -> (Errors, bool) {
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
    let mut scene = Scene::with_field(&case, bench.field, bench.ilm_fraction);
    scene.scanner.dims = FULL;
    let f = bench.field;
    let (x, y) = (bench.tip_xy[0] * f[0], bench.tip_xy[1] * f[1]);
    let above = Vector3::new(x, y, scene.ilm_z(x, y) - case.height);
    let volumes: Vec<Volume> = (0..5).map(|k| render_model(&scene, &case, model, &above, 500 + k)).collect();
    let truth = volumes[0].meta.ground_truth.clone().unwrap();
    let opts = LocalizeOptions::default();
    let mut errs = Errors::default();
    let cal = match calibrate_needle(&volumes, model, &opts) {
        Ok(c) => c,
        Err(e) => {
            println!("{label}: calibration from 5 volumes above the retina FAILED: {e}");
            return (errs, false);
        }
    };
    let d1 = model.tip_diameter() * 1e6;
    let d2 = model.diameter * 1e6;
    // l: tip to the main body's start C2 (truth: thin part + joint along the axis).
    let l_truth = (model.thin_length.unwrap_or(0.0) + model.taper_length.unwrap_or(0.0)) * 1e6;
    let l_est = (cal.tip - cal.body_start).norm() * 1e6;
    // Table 5.1 against the truth (thesis: within 5 µm on real needles).
    assert!((cal.thin_diameter * 1e6 - d1).abs() <= 10.0, "{label}: d1 {:.1} µm", cal.thin_diameter * 1e6);
    assert!((cal.body_diameter * 1e6 - d2).abs() <= 10.0, "{label}: d2 {:.1} µm", cal.body_diameter * 1e6);
    assert!((l_est - l_truth).abs() <= 15.0, "{label}: l {l_est:.1} µm");
    if verbose {
        println!(
            "Table 5.1 ({label}; 5 volumes above the retina, {:.0} × {:.0} × {:.0} mm at 512 × 128 × 1024, tilt {:.0}°):",
            f[0] * 1e3,
            f[1] * 1e3,
            f[2] * 1e3,
            bench.tilt_deg
        );
        println!("| quantity | truth | calibrated | error |\n|---|---|---|---|");
        println!("| d1 thin Ø µm | {d1:.1} | {:.1} | {:+.1} |", cal.thin_diameter * 1e6, cal.thin_diameter * 1e6 - d1);
        println!("| d2 body Ø µm | {d2:.1} | {:.1} | {:+.1} |", cal.body_diameter * 1e6, cal.body_diameter * 1e6 - d2);
        println!("| l tip→C2 µm | {l_truth:.1} | {l_est:.1} | {:+.1} |", l_est - l_truth);
        println!("| tip T µm | — | spread {:.1} | {:.1} |", cal.tip_spread * 1e6, (cal.tip - truth.tip).norm() * 1e6);
        println!("| thin axis n1 ° | — | — | {:.3} |", cal.thin_axis.angle(&truth.axis).to_degrees());
        println!("| body axis n2 ° | — | — | {:.3} |", cal.body_axis.angle(&truth.axis).to_degrees());
        println!("| bevel angle ° | {:.1} | {} | |", model.bevel_deg, cal.bevel_angle.map(|a| format!("{:.1}", a.to_degrees())).unwrap_or("—".into()));
    }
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
        let v = render_model(&scene, &case, model, &tip, 900 + k as u64);
        let gt = v.meta.ground_truth.clone().unwrap();
        let l = localize(&v, model, Some(&cal), &opts);
        match (l.result.tip, l.result.depth) {
            (Some(t), Some(d)) if l.result.rejected.is_none() => {
                errs.tip.push((t - gt.tip).norm() * 1e6);
                errs.depth.push((d - vertical_depth(&gt)).abs() * 1e6);
                if verbose {
                    let e = (t - gt.tip) * 1e6;
                    println!(
                        "  {label} at {:.0} µm: tip error ({:+.1}, {:+.1}, {:+.1}) µm, depth {:.1} vs {:.1} µm, ILM z {:.1} vs {:.1} µm",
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
            }
            _ => {
                errs.rejected += 1;
                println!("  {label} under the retina at {:.0} µm: {:?}", target_depth * 1e6, l.result.rejected);
            }
        }
        // Without the calibration the tip in tissue is declined, never guessed.
        assert_eq!(localize(&v, model, None, &opts).result.rejected, Some(Rejection::TipUndetermined));
    }
    (errs, true)
}

/// One point of the noise curve: (σ, mean tip error µm, max µm, accepted, total).
type NoisePoint = (f64, f64, f64, usize, usize);

/// Error vs additive noise (thesis Fig. 4.11): σ = 0…40 in steps of 4 over `per_sigma` 30G and
/// 41G volumes each. Returns (σ, mean tip error µm, max, accepted, total).
fn noise_curve(per_sigma: usize) -> Vec<NoisePoint> {
    let base: Vec<Case> = above_cases(3 * per_sigma).into_iter().filter(|c| !is_cannula(c.needle)).take(per_sigma).collect();
    (0..=10)
        .map(|k| {
            let sigma = 4.0 * k as f64;
            let mut e = Vec::new();
            for c in &base {
                let case = Case { noise_sigma: sigma, ..c.clone() };
                let (v, gt) = render_case(&case);
                let r = localize(&v, &model_of(c.needle), None, &LocalizeOptions::default()).result;
                if let (Some(t), None) = (r.tip, &r.rejected) {
                    e.push((t - gt.tip).norm() * 1e6);
                }
            }
            let s = summary(&e);
            (sigma, s.ae, s.me, e.len(), base.len())
        })
        .collect()
}

fn out_dir() -> PathBuf {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target").join("perception_accuracy");
    let _ = std::fs::create_dir_all(&d);
    d
}

/// A hand-written SVG of the noise curve (no plotting crate in Cargo.lock): mean and max tip
/// error and the accepted fraction against σ, for a person to look at.
fn noise_svg(curve: &[NoisePoint]) -> String {
    let (w, h, l, b) = (640.0, 400.0, 60.0, 50.0);
    let ymax = curve.iter().map(|c| if c.2.is_finite() { c.2 } else { 0.0 }).fold(10.0f64, f64::max).ceil();
    let px = |s: f64| l + (s / 40.0) * (w - l - 20.0);
    let py = |e: f64| h - b - (e / ymax) * (h - b - 30.0);
    let mut svg = format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{}\" y=\"18\" text-anchor=\"middle\">Tip error vs additive noise σ (accepted volumes; grey: fraction accepted)</text>\n", w / 2.0);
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
    let _ = writeln!(svg, "<text x=\"{}\" y=\"44\" fill=\"#1f77b4\">mean</text><text x=\"{}\" y=\"58\" fill=\"#d62728\">max</text><text x=\"{}\" y=\"72\" fill=\"#999\">accepted fraction (× y-range)</text><text x=\"{}\" y=\"86\">dashed: goals 3 / 10 µm</text>", w - 220.0, w - 220.0, w - 220.0, w - 220.0);
    svg += "</svg>\n";
    svg
}

fn print_noise(curve: &[NoisePoint]) {
    println!("Noise robustness (OctFault::noise_burst on every B-scan; localize with defaults):");
    println!("| σ | accepted | mean tip error µm | max µm |\n|---|---|---|---|");
    for (s, m, x, a, n) in curve {
        println!("| {s:.0} | {a}/{n} | {m:.2} | {x:.2} |");
    }
    let path = out_dir().join("noise_curve.svg");
    match std::fs::write(&path, noise_svg(curve)) {
        Ok(()) => println!("noise curve: {}", path.display()),
        Err(e) => println!("noise curve not written: {e}"),
    }
}

/// Tip above the retina (Table 3.1) over 60 volumes, with the SPEC §12 goals asserted for the
/// needles the pipeline localizes above the retina.
#[test]
fn table_3_1_tip_above_the_retina() {
    let cases = above_cases(60);
    let t = table_3_1(&cases);
    print_table_3_1(&t);
    let goal = |name: &str, e: &Errors| {
        let (tt, d) = (summary(&e.tip), summary(&e.depth));
        let ok = tt.ae <= 3.0 && tt.me <= 10.0 && d.ae <= 3.0 && d.me <= 10.0;
        println!("goal (tip mean ≤ 3, max ≤ 10; depth mean ≤ 3, max ≤ 10 µm) for {name}: {}", if ok { "MET" } else { "NOT MET" });
        ok
    };
    goal("pipeline default (all accepted)", &t.default);
    goal("LM SR-ICP 2-DOF", &t.lm);
    goal("GS SR-ICP 2-DOF", &t.grid);
    for (name, e) in &t.per_needle {
        goal(name, e);
    }
    // Asserted: what holds (see the report for the gaps). 30G, 41G and both microcannulas
    // (localized above the retina on their thin part, as straight needles): every volume
    // localized, tip max ≤ 10 µm and depth mean ≤ 3 µm / max ≤ 10 µm. The built-in microcannula
    // also meets the tip mean (measured 2.69 µm); the 1.5 mm variant does not (3.82 µm, its
    // thin part short of the joint is only 1.27 mm of cylinder for the axis; printed NOT MET).
    let cannula = &t.per_needle.iter().find(|(n, _)| *n == "microcannula").unwrap().1;
    assert!(summary(&cannula.tip).ae <= 3.0, "microcannula: mean tip error {:.2} µm", summary(&cannula.tip).ae);
    for name in ["30g", "41g", "microcannula", "microcannula-1.5"] {
        let e = &t.per_needle.iter().find(|(n, _)| *n == name).unwrap().1;
        let (tt, d) = (summary(&e.tip), summary(&e.depth));
        assert_eq!(e.rejected, 0, "{name}: volumes rejected above the retina");
        assert!(tt.me <= 10.0, "{name}: max tip error {:.2} µm", tt.me);
        assert!(d.ae <= 3.0 && d.me <= 10.0, "{name}: depth mean {:.2} max {:.2} µm", d.ae, d.me);
    }
    // SR-ICP beats the visual tip by far (the reason it exists).
    assert!(summary(&t.default.tip).ae * 3.0 < summary(&t.visual.tip).ae);
}

/// Table 5.1 and Eq. 5.7 for both microcannulas: the built-in one (3 mm thin part) on the
/// 6 × 6 × 2 mm, 10° bench of [`BENCH_BUILTIN`] (its body cannot be in a 4 mm field with the
/// tip), the 1.5 mm variant in the thesis's 4 × 4 × 2 mm field. Asserted, as measured: the
/// calibration made, d1 and d2 within 10 µm and l within 15 µm of the truth (built-in: −4.4,
/// −5.1, −8.3 µm; 1.5 mm: −1.1, −3.8, −9.8 µm); every volume under the retina localized, tip
/// mean ≤ 3 / max ≤ 10 µm, depth mean ≤ 3 / max ≤ 10 µm (built-in: tip 2.92 / 5.04, depth
/// 1.11 / 1.84; 1.5 mm: tip 2.37 / 3.45, depth 0.67 / 1.15).
#[test]
fn microcannula_calibration_and_depth_under_the_retina() {
    for (model, label, bench) in [
        (NeedleModel::builtin("microcannula").unwrap(), "built-in microcannula (3 mm thin part)", &BENCH_BUILTIN),
        (short_cannula(), "microcannula with 1.5 mm thin part", &BENCH_SHORT),
    ] {
        let (e, calibrated) = cannula_under_retina(&model, label, bench, true);
        assert!(calibrated, "{label}: calibration failed");
        println!("Tip under the retina by Eq. 5.7 ({label}):\n{HEADER}\n{}", row("Eq. 5.7", &e));
        let (t, d) = (summary(&e.tip), summary(&e.depth));
        let ok = e.rejected == 0 && t.ae <= 3.0 && t.me <= 10.0 && d.ae <= 3.0 && d.me <= 10.0;
        println!("goal (under the retina: mean ≤ 3, max ≤ 10 µm) for {label}: {}", if ok { "MET" } else { "NOT MET" });
        assert_eq!(e.rejected, 0, "{label}: volumes under the retina declined");
        assert!(t.ae <= 3.0 && t.me <= 10.0, "{label}: tip mean {:.2} max {:.2} µm", t.ae, t.me);
        assert!(d.ae <= 3.0 && d.me <= 10.0, "{label}: depth mean {:.2} max {:.2} µm", d.ae, d.me);
    }
}

#[test]
fn noise_robustness_curve() {
    let curve = noise_curve(3);
    print_noise(&curve);
    // Low noise: every volume localized within the goal.
    for c in curve.iter().filter(|c| c.0 <= 8.0) {
        assert_eq!(c.3, c.4, "σ {}: rejected volumes", c.0);
        assert!(c.2 <= 10.0, "σ {}: max tip error {:.2} µm", c.0, c.2);
    }
    // The strongest noise is refused (TooNoisy), never turned into a confident guess.
    let last = curve.last().unwrap();
    assert_eq!(last.3, 0, "σ 40 must be rejected");
}

#[test]
fn unusable_volumes_are_rejected() {
    let base = above_cases(1).remove(0);
    let model = NeedleModel::builtin(base.needle).unwrap();
    let opts = LocalizeOptions::default();
    let scene = Scene::new(&base);
    let tip = scene.tip_o(&base);
    for (fault, expected) in
        [(OctFault::Blank, Rejection::Blank), (OctFault::Saturated, Rejection::Saturated), (OctFault::NeedleAbsent, Rejection::NeedleAbsent)]
    {
        let v = scene.render_at(&Case { fault, ..base.clone() }, &tip, true);
        let r = localize(&v, &model, None, &opts).result;
        println!("{fault:?}: {:?}", r.rejected);
        assert_eq!(r.rejected, Some(expected));
        assert!(r.tip.is_none() && r.depth.is_none() && r.confidence == 0.0);
    }
    let free = scene.render_at(&base, &tip, false);
    let r = localize(&free, &model, None, &opts).result;
    println!("needle-free: {:?}", r.rejected);
    assert_eq!(r.rejected, Some(Rejection::NeedleAbsent));
}

/// Extended sweep: 150 volumes, noise curve over 9 volumes per σ. For full resolution:
/// `PERCEPTION_ACCURACY_DIMS=full cargo test --release --test perception_accuracy -- --ignored --nocapture`.
#[test]
#[ignore]
fn extended_sweep() {
    let t = table_3_1(&above_cases(150));
    print_table_3_1(&t);
    print_noise(&noise_curve(9));
}

