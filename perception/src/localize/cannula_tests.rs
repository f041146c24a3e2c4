//! A microcannula: its calibration above the retina, then its tip under the retina by Eq. 5.7.

use super::*;
use crate::shape::NeedlePose;
use crate::synthetic::{Background, Scene};

/// A microcannula with a shortened thin part (1.5 mm) so that the tip, the joint and the main
/// body fit in a 4 × 4 × 2 mm field both above and under the retina.
fn cannula() -> NeedleModel {
    NeedleModel { thin_length: Some(1.5e-3), taper_length: Some(0.4e-3), ..NeedleModel::builtin("microcannula").unwrap() }
}

fn scene(tip: Vector3<f64>, axis: Vector3<f64>, seed: u64) -> Scene {
    Scene {
        dims: [512, 128, 512],
        scan_range: [4e-3, 4e-3, 2e-3],
        background: Background::Retina { ilm_depth: 1.5e-3, thickness: 250e-6, bump_amplitude: 10e-6, eye_radius: 11e-3 },
        needle: Some((cannula(), NeedlePose { tip, axis, roll: 0.05 })),
        ..Scene::needle_above_retina([512, 128, 512], seed)
    }
}

#[test]
fn microcannula_calibration_then_tip_under_the_retina() {
    let axis = Vector3::new(0.03, -0.978, 0.208).normalize();
    let probe = scene(Vector3::zeros(), axis, 30);
    let (x0, y0) = (2.0e-3, 1.5e-3);
    let above = Vector3::new(x0, y0, probe.ilm_z(x0, y0).unwrap() - 100e-6);
    let volumes: Vec<Volume> = (0..3).map(|s| scene(above, axis, 30 + s).render().0).collect();
    let model = cannula();
    let opts = LocalizeOptions::default();
    let cal = calibrate_needle(&volumes, &model, &opts).unwrap();
    let tip_err = (cal.tip - above).norm();
    println!(
        "calibration: tip error {:.1} µm, body Ø {:.1} µm, thin Ø {:.1} µm, bevel {:?}°, spread {:.1} µm",
        tip_err * 1e6,
        cal.body_diameter * 1e6,
        cal.thin_diameter * 1e6,
        cal.bevel_angle.map(f64::to_degrees),
        cal.tip_spread * 1e6
    );
    println!("calibration n2 error {:.3}°, n1 error {:.3}°", cal.body_axis.angle(&axis).to_degrees(), cal.thin_axis.angle(&axis).to_degrees());
    assert!(tip_err < 10e-6, "calibrated tip error {} µm", tip_err * 1e6);
    assert!((cal.body_diameter - 0.908e-3).abs() < 40e-6 && (cal.thin_diameter - 0.235e-3).abs() < 30e-6);
    // Above the retina localize finds the same tip without the calibration.
    let l = localize(&volumes[0], &model, None, &opts);
    assert!(l.result.rejected.is_none(), "{:?}", l.result.rejected);
    assert!((l.result.tip.unwrap() - above).norm() < 10e-6);

    // Advance along the axis until the tip is 150 µm under the ILM.
    let probe_in = scene(Vector3::zeros(), axis, 77);
    let mut advance = 0.0;
    for _ in 0..20 {
        let t = above + axis * advance;
        let depth = t.z - probe_in.ilm_z(t.x, t.y).unwrap();
        advance += (150e-6 - depth) / axis.z;
    }
    let inside = above + axis * advance;
    let (volume, truth) = scene(inside, axis, 77).render();
    let truth = truth.unwrap();
    assert!((truth.depth - 150e-6).abs() < 1e-7);
    // Without a calibration: declined.
    let l = localize(&volume, &model, None, &opts);
    assert_eq!(l.result.rejected, Some(Rejection::TipUndetermined));
    // With it: Eq. 5.7.
    let l = localize(&volume, &model, Some(&cal), &opts);
    let r = &l.result;
    assert!(r.rejected.is_none(), "{:?}", r.rejected);
    assert!(l.from_calibration && l.in_tissue);
    let tip_err = (r.tip.unwrap() - truth.tip).norm();
    println!("reported axis error {:.3}°", r.axis.unwrap().angle(&axis).to_degrees());
    let depth_err = (r.depth.unwrap() - truth.depth).abs();
    let rpe_err = (r.rpe_margin.unwrap() - truth.rpe_margin).abs();
    println!(
        "under the retina: tip error {:.1} µm, depth error {:.1} µm (depth {:.1} µm), RPE margin error {:.1} µm, confidence {:.2}",
        tip_err * 1e6,
        depth_err * 1e6,
        truth.depth * 1e6,
        rpe_err * 1e6,
        r.confidence
    );
    // Measured here: tip ≈ 3 µm, depth ≈ 3 µm. The lever arm of Eq. 5.7 (T − C2 ≈ 1.9 mm)
    // makes the main body's direction the critical quantity; fitting it on the same stretch
    // of body in both volumes makes its bias cancel.
    assert!(depth_err < 10e-6, "depth error {} µm", depth_err * 1e6);
    assert!(tip_err < 10e-6, "tip error {} µm", tip_err * 1e6);
    assert!(r.axis.unwrap().angle(&axis) < 0.5f64.to_radians());
}
