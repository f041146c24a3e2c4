//! Deformed 41G needles under the retina (SPEC §5 step 8, thesis Ch. 6) on seeded
//! simulated volumes (`devices::oct::render`, speckle, noise and Eq. 4.1 distortion): the MSAC
//! curve of Eq. 6.1 against the simulator's true (bent) centreline, and the ROI detector's
//! per-class AP / recall and box IoU at the thesis's IoU threshold 0.55 (Tables 6.2 / 6.3).
//!
//! `cargo test --release --test perception_deformed -- --nocapture`
//!
//! The detector is classical (see `perception::deformed`), not the thesis's RetinaNet.

use devices::oct::{needle_contact, render, NeedleBend, NeedleState, OctScanner, RenderOptions, SCAN_RANGE_3MM};
use devices::{EyeModel, EyeParams};
use nalgebra::Vector3;
use perception::deformed::{detect_deformed, iou, DeformedOptions, PixelBox, RoiClass};
use perception::geometry::SplitMix64;
use perception::{stats, NeedleModel};
use std::collections::BTreeMap;
use std::time::Instant;

/// The thesis's 512 A-scans × 1024 px B-scans over 3 × 3 × 2 mm; 64 of its 128 B-scans.
const DIMS: [usize; 3] = [512, 64, 1024];
const VOLUMES: u64 = 32;
const IOU_THRESHOLD: f64 = 0.55;

/// Undeformed ILM depth (O z) at O (x, y), by bisection on the eye model.
fn ilm_z(eye: &EyeModel, s: &OctScanner, x: f64, y: f64) -> f64 {
    let f = |z: f64| eye.depth_below_ilm(&s.w_from_o(&Vector3::new(x, y, z)));
    let (mut lo, mut hi) = (-2e-3, 4e-3);
    assert!(f(lo) < 0.0 && f(hi) > 0.0, "ILM not in the column");
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if f(mid) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Ground truth per B-scan: class and the needle's cross-section box (raw pixels).
struct Truth {
    per_bscan: Vec<(RoiClass, Option<PixelBox>, Option<Vector3<f64>>)>,
}

/// The simulator's centreline (devices::oct::needle_geometry::NeedleGeometry::build, restated):
/// straight shaft r above the sharp point, displaced by ½κ(u_in − u)² along the bend direction
/// for u < u_in (length in tissue, capped at the flexible length).
fn truth(eye: &EyeModel, s: &OctScanner, model: &NeedleModel, state: &NeedleState, options: &RenderOptions) -> Truth {
    let contact = needle_contact(eye, state).expect("contact");
    let axis = state.axis.normalize();
    let up = s.up_w();
    let reference = (up - axis * axis.dot(&up)).normalize();
    let side = axis.cross(&reference);
    let face = reference * state.roll.cos() + side * state.roll.sin();
    let bend_dir = reference * state.bend.direction.cos() + side * state.bend.direction.sin();
    let r = model.radius_at(0.0);
    let u_in = if state.bend.curvature != 0.0 { contact.length_in_tissue.clamp(0.0, model.thin_length.unwrap_or(20e-3)) } else { 0.0 };
    let centre = |u: f64| {
        let d = if u < u_in { 0.5 * state.bend.curvature * (u_in - u).powi(2) } else { 0.0 };
        state.tip + face * r - axis * u + bend_dir * d
    };
    let [nx, ny, nz] = s.dims;
    let samples: Vec<(Vector3<f64>, Vector3<f64>)> =
        (0..3000).map(|i| i as f64 * 2e-6).map(|u| (centre(u), s.voxel_of_w(&centre(u), options.distortion.as_ref()))).collect();
    let per_bscan = (0..ny)
        .map(|iy| {
            let y = iy as f64;
            let hit = samples.windows(2).find(|w| (w[0].1.y - y) * (w[1].1.y - y) <= 0.0 && w[0].1.y != w[1].1.y);
            let Some(w) = hit else { return (RoiClass::Nn, None, None) };
            let t = (y - w[0].1.y) / (w[1].1.y - w[0].1.y);
            let voxel = w[0].1 + (w[1].1 - w[0].1) * t;
            let centre_w = w[0].0 + (w[1].0 - w[0].0) * t;
            if voxel.x < 0.0 || voxel.x >= nx as f64 || voxel.z < 0.0 || voxel.z >= nz as f64 {
                return (RoiClass::Nn, None, None);
            }
            // The visible cross-section: the circle of radius r about the centreline, less what
            // the bevel (plane through the sharp point and the top edge 2r/tan(bevel) behind it,
            // needle material where (face − back·tan)·(p − c) ≤ −r) has cut away.
            let tan = model.bevel_deg.to_radians().tan();
            let c_bevel = state.tip + face * r + bend_dir * (0.5 * state.bend.curvature * u_in * u_in);
            let normal = face + axis * tan;
            let visible: Vec<(Vector3<f64>, Vector3<f64>)> = (0..72)
                .map(|k| k as f64 * std::f64::consts::TAU / 72.0)
                .map(|a| centre_w + (face * a.cos() + side * a.sin()) * r)
                .filter(|p| normal.dot(&(p - c_bevel)) <= -r)
                .map(|p| (p, s.voxel_of_w(&p, options.distortion.as_ref())))
                .collect();
            if visible.is_empty() {
                return (RoiClass::Nn, None, None);
            }
            let nur = visible.iter().any(|(p, _)| eye.depth_below_ilm(p) > 0.0);
            let class = if nur { RoiClass::Nur } else { RoiClass::Nar };
            let fold = |f: fn(&Vector3<f64>) -> f64, lo: bool| {
                visible.iter().map(|(_, v)| f(v)).fold(if lo { f64::INFINITY } else { f64::NEG_INFINITY }, |m, v| if lo { m.min(v) } else { m.max(v) })
            };
            let b = [fold(|v| v.x, true), fold(|v| v.z, true), fold(|v| v.x, false), fold(|v| v.z, false)];
            (class, Some(b), Some(voxel))
        })
        .collect();
    Truth { per_bscan }
}

/// VOC all-point average precision of (score, true positive) pairs against `positives`.
fn average_precision(mut detections: Vec<(f64, bool)>, positives: usize) -> f64 {
    if positives == 0 {
        return f64::NAN;
    }
    detections.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut tp, mut fp) = (0.0, 0.0);
    let mut curve = Vec::new();
    for (_, ok) in &detections {
        if *ok {
            tp += 1.0;
        } else {
            fp += 1.0;
        }
        curve.push((tp / positives as f64, tp / (tp + fp)));
    }
    let mut ap = 0.0;
    let mut prev_recall = 0.0;
    for i in 0..curve.len() {
        let precision = curve[i..].iter().map(|c| c.1).fold(0.0, f64::max);
        ap += (curve[i].0 - prev_recall) * precision;
        prev_recall = curve[i].0;
    }
    ap
}

#[derive(Default)]
struct Tally {
    scored: BTreeMap<RoiClass, Vec<(f64, bool)>>,
    positives: BTreeMap<RoiClass, usize>,
    confusion: BTreeMap<(RoiClass, RoiClass), usize>,
    ious: BTreeMap<RoiClass, Vec<f64>>,
    curve_err_um: BTreeMap<RoiClass, Vec<f64>>,
    failures: usize,
    rois: usize,
    detect_ms: Vec<f64>,
}

impl Tally {
    /// Score one volume's detection against its truth: the curve error per B-scan and each
    /// ROI's class, box and score. `voxel`: the volume's voxel size; `r`: the needle's radius.
    fn add(&mut self, gt: &Truth, result: &perception::deformed::DeformedResult, voxel: [f64; 3], r: f64) {
        let [dx, dy, dz] = voxel;
        self.detect_ms.push(result.elapsed_ms);
        // Curve error against the true centreline (the curve follows the top edge: + r in z).
        for (iy, (class, _, voxel)) in gt.per_bscan.iter().enumerate() {
            let Some(v) = voxel else { continue };
            let s = iy as f64 * dy;
            let e = ((result.curve.x(s) - v.x * dx).powi(2) + (result.curve.z(s) + r - v.z * dz).powi(2)).sqrt() * 1e6;
            self.curve_err_um.entry(*class).or_default().push(e);
        }
        for d in &result.detections {
            let (gt_class, gt_box, _) = gt.per_bscan[d.roi.bscan];
            self.rois += 1;
            *self.positives.entry(gt_class).or_default() += 1;
            *self.confusion.entry((gt_class, d.class)).or_default() += 1;
            let overlap = match (d.bbox, gt_box) {
                (Some(a), Some(b)) => iou(&a, &b),
                _ => 0.0,
            };
            let ok = d.class == gt_class && (gt_class == RoiClass::Nn || overlap >= IOU_THRESHOLD);
            if d.class == gt_class && gt_class != RoiClass::Nn {
                self.ious.entry(gt_class).or_default().push(overlap);
            }
            self.scored.entry(d.class).or_default().push((d.score, ok));
        }
    }
}

#[test]
fn deformed_41g_needles_curve_and_roi_detection() {
    let eye = EyeModel::new(EyeParams::builtin(), 3);
    let scanner = OctScanner::centred_on_retina(&eye, DIMS, SCAN_RANGE_3MM).expect("scanner");
    let model = NeedleModel::builtin("41g").expect("41g model");
    let options = RenderOptions::default();
    let opts = DeformedOptions::default();
    let r = model.radius_at(0.0);
    let mut tally = Tally::default();
    let mut render_s = 0.0;
    for seed in 0..VOLUMES {
        let mut rng = SplitMix64::new(0xdef0 + seed);
        // Needle along +O.y (across the B-scans, thesis §6.3.1), descending 20–35°, tip 1.7–2.3 mm
        // into the field; 1 in 4 above the ILM, the others 60–220 µm under it and bent.
        let pitch = (20.0 + 15.0 * rng.uniform()).to_radians();
        let yaw = (rng.uniform() - 0.5) * 0.3;
        let axis_o = Vector3::new(yaw.sin() * pitch.cos(), yaw.cos() * pitch.cos(), pitch.sin());
        let (x, y) = (1.2e-3 + 0.6e-3 * rng.uniform(), 1.7e-3 + 0.6e-3 * rng.uniform());
        let under = seed % 4 != 3;
        let depth = if under { 60e-6 + 160e-6 * rng.uniform() } else { -(60e-6 + 100e-6 * rng.uniform()) };
        let tip_o = Vector3::new(x, y, ilm_z(&eye, &scanner, x, y) + depth);
        let bend = NeedleBend { curvature: if under { 150.0 + 450.0 * rng.uniform() } else { 0.0 }, direction: std::f64::consts::TAU * rng.uniform() };
        let state = NeedleState::new(scanner.w_from_o(&tip_o), scanner.pose_wo.rotation * axis_o, 0.0).with_bend(bend);
        let t = Instant::now();
        let volume = render(&eye, &model, Some(&state), &scanner, &options, seed).expect("render");
        render_s += t.elapsed().as_secs_f64();
        let gt = truth(&eye, &scanner, &model, &state, &options);
        let result = match detect_deformed(&volume, &model, &opts) {
            Ok(r) => r,
            Err(e) => {
                println!("volume {seed}: {e}");
                tally.failures += 1;
                continue;
            }
        };
        tally.add(&gt, &result, scanner.voxel_size(), r);
    }
    let classes = [RoiClass::Nn, RoiClass::Nar, RoiClass::Nur];
    println!("{VOLUMES} volumes {DIMS:?}, {} ROIs, {} volumes without a curve; render {:.2} s/volume", tally.rois, tally.failures, render_s / VOLUMES as f64);
    let ms = &tally.detect_ms;
    let (median_ms, max_ms) = (stats::median(ms).unwrap_or(f64::NAN), stats::quantile(ms, 1.0).unwrap_or(f64::NAN));
    println!("detect_deformed: median {median_ms:.1} ms, max {max_ms:.1} ms per volume");
    println!("confusion (rows: truth NN/NAR/NUR, columns: detected NN/NAR/NUR):");
    for g in classes {
        println!("  {:?}: {:?}", g, classes.map(|d| tally.confusion.get(&(g, d)).copied().unwrap_or(0)));
    }
    let mut ap = BTreeMap::new();
    let mut recall = BTreeMap::new();
    for c in classes {
        let positives = tally.positives.get(&c).copied().unwrap_or(0);
        let scored = tally.scored.get(&c).cloned().unwrap_or_default();
        let tp = scored.iter().filter(|s| s.1).count();
        ap.insert(c, average_precision(scored, positives));
        recall.insert(c, tp as f64 / positives.max(1) as f64);
        let ious = tally.ious.get(&c).cloned().unwrap_or_default();
        let mean_iou = ious.iter().sum::<f64>() / ious.len().max(1) as f64;
        let iou_text = if c == RoiClass::Nn { "n/a".to_string() } else { format!("{mean_iou:.3}") };
        println!("  {c:?}: {positives} ROIs, AP {:.3}, recall {:.3}, mean IoU (correct class) {iou_text}", ap[&c], recall[&c]);
    }
    println!("  mAP {:.3}", classes.iter().map(|c| ap[c]).sum::<f64>() / 3.0);
    let mut curve_median = BTreeMap::new();
    for c in [RoiClass::Nar, RoiClass::Nur] {
        let mut e = tally.curve_err_um.get(&c).cloned().unwrap_or_default();
        e.sort_by(f64::total_cmp);
        assert!(e.len() >= 50, "too few {c:?} B-scans with a true needle: {}", e.len());
        let mean = e.iter().sum::<f64>() / e.len() as f64;
        println!(
            "  curve error vs true centreline, {c:?} B-scans: mean {mean:.1} µm, median {:.1}, p90 {:.1}, max {:.1} ({} B-scans)",
            stats::quantile_sorted(&e, 0.5).unwrap_or(f64::NAN),
            stats::quantile_sorted(&e, 0.9).unwrap_or(f64::NAN),
            e[e.len() - 1],
            e.len()
        );
        curve_median.insert(c, stats::quantile_sorted(&e, 0.5).unwrap_or(f64::NAN));
    }
    let nur_class_recall = tally.confusion.get(&(RoiClass::Nur, RoiClass::Nur)).copied().unwrap_or(0) as f64 / tally.positives[&RoiClass::Nur] as f64;
    println!("  NUR classified as NUR (any IoU): {nur_class_recall:.3}");

    // Minimums from the measured run (BENCHMARKS.md, 2026-12-14): curve median 11.7 µm above and
    // 9.6 µm under the retina (extrapolated); AP/recall NN 0.917/0.997, NAR 0.625/0.706 (mean
    // IoU 0.715); NUR classified 0.49, but AP_NUR at IoU 0.55 only 0.04 — the small bevel spots
    // under the ILM are the classical detector's weak point (thesis Table 6.2: RetinaNet 0.97 mAP).
    assert!(tally.failures <= 1, "{} volumes without a curve", tally.failures);
    assert!(curve_median[&RoiClass::Nar] <= 20.0, "curve median above the retina {:.1} µm", curve_median[&RoiClass::Nar]);
    assert!(curve_median[&RoiClass::Nur] <= 20.0, "extrapolated curve median under the retina {:.1} µm", curve_median[&RoiClass::Nur]);
    assert!(ap[&RoiClass::Nn] >= 0.85 && recall[&RoiClass::Nn] >= 0.95, "NN AP {:.3} recall {:.3}", ap[&RoiClass::Nn], recall[&RoiClass::Nn]);
    assert!(ap[&RoiClass::Nar] >= 0.5 && recall[&RoiClass::Nar] >= 0.6, "NAR AP {:.3} recall {:.3}", ap[&RoiClass::Nar], recall[&RoiClass::Nar]);
    let nar_iou = tally.ious[&RoiClass::Nar].iter().sum::<f64>() / tally.ious[&RoiClass::Nar].len() as f64;
    assert!(nar_iou >= 0.6, "NAR mean IoU {nar_iou:.3}");
    assert!(nur_class_recall >= 0.4, "NUR classified {nur_class_recall:.3}");
}
