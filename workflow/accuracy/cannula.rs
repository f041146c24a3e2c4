//! The microcannula under the retina (thesis Ch. 5, Table 5.1, Eq. 5.7): the needle calibration
//! from volumes above the retina and the tip and depth it gives in the tissue.

use super::*;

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
    write_table_5_1(s, label, bench, model, &cal, &truth);
    let axis = Scene::axis_o(&case);
    for (k, target_depth) in [80e-6, 100e-6, 120e-6, 150e-6, 180e-6, 200e-6].into_iter().enumerate() {
        let tip = advance_to_depth(&scene, &above, &axis, target_depth);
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

/// The Table 5.1 rows of calibration `cal` of `model` against the truth, as Markdown.
fn write_table_5_1(s: &mut String, label: &str, bench: &BenchSetup, model: &NeedleModel, cal: &perception::NeedleCalibration, truth: &GroundTruth) {
    let f = bench.field;
    let d1 = model.tip_diameter() * 1e6;
    let d2 = model.diameter * 1e6;
    // l: tip to the main body's start C2 (truth: thin part + joint along the axis).
    let l_truth = (model.thin_length.unwrap_or(0.0) + model.taper_length.unwrap_or(0.0)) * 1e6;
    let l_est = (cal.tip - cal.body_start).norm() * 1e6;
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
}

/// The tip advanced along `axis` from `above` until it is `target_depth` under the
/// (undeformed) ILM, by bisection: the depth grows monotonically with the advance, while a
/// Newton step on axis.z alone diverges at a shallow tilt where the ILM's own slope matters.
fn advance_to_depth(scene: &Scene, above: &Vector3<f64>, axis: &Vector3<f64>, target_depth: f64) -> Vector3<f64> {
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
    above + axis * (0.5 * (lo + hi))
}
