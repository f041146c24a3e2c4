//! The ILM registration (`perception::retina_motion`) on rendered volumes: a reference volume of a
//! seeded eye with the 30G needle above the target, then the eye rotated about its centre (about
//! W's y, as the `eye.rotate` fault) and the needle held in the room; each rotated volume's ILM is
//! registered against the reference's and compared with the true motion of the retinal point at
//! the registration's centre. Prints one line per (seed, angle) and the time per registration.
//!
//! ```text
//! cargo run --release --example retina_registration -- [SEEDS] [ANGLES_DEG,...] [half|full] [nodistortion]
//! ```

use anyhow::{Context, Result};
use devices::oct::{render, NeedleState, OctScanner, RenderOptions, SCAN_RANGE_3MM};
use devices::{EyeModel, EyeParams};
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use perception::retina_motion::{register, NeedleFootprint, ReferenceSurface, RegistrationOptions};
use perception::{localize, LocalizeOptions, NeedleModel};
use subretinal::image_retina::{true_translation, RetinaTracker};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let seeds: u64 = args.first().map(|s| s.parse()).transpose().context("SEEDS")?.unwrap_or(4);
    let angles: Vec<f64> = args
        .get(1)
        .map(|s| s.split(',').map(|a| a.parse::<f64>()).collect::<Result<_, _>>())
        .transpose()
        .context("ANGLES")?
        .unwrap_or(vec![0.0, 0.2, 0.5, 1.0, 2.0, -2.0]);
    let dims = if args.get(2).is_some_and(|a| a == "full") { [512, 128, 1024] } else { [256, 64, 512] };
    let distortion = !args.iter().any(|a| a == "nodistortion");
    let model = NeedleModel::builtin("30g").context("30g")?;
    let options = LocalizeOptions::default();
    let reg = RegistrationOptions { height_resolution: SCAN_RANGE_3MM[2] / dims[2] as f64, ..RegistrationOptions::default() };
    let mut times = Vec::new();
    for seed in 1..=seeds {
        let eye = EyeModel::new(EyeParams::builtin(), seed);
        let t_wo = subretinal::control_core::engine::oct_frame(&eye, SCAN_RANGE_3MM);
        let target = eye.target_on_ilm();
        let axis_w = (target - eye.trocar()).normalize();
        let tip_w = target - axis_w * 300e-6;
        let render_at = |rotation: &UnitQuaternion<f64>, k: u64| -> Result<perception::Volume> {
            // The eye turned by `rotation` about its centre: the room-fixed OCT and needle, seen
            // from the eye.
            let oct_in_eye = Isometry3::from_parts(Default::default(), rotation.inverse()) * t_wo;
            let scanner = OctScanner::new(dims, SCAN_RANGE_3MM, oct_in_eye)?;
            let state = NeedleState::new(rotation.inverse() * tip_w, rotation.inverse() * axis_w, std::f64::consts::PI);
            let mut opts = RenderOptions::default();
            if !distortion {
                opts.distortion = None;
            }
            Ok(render(&eye, &model, Some(&state), &scanner, &opts, seed * 1000 + k)?)
        };
        let reference_volume = render_at(&UnitQuaternion::identity(), 0)?;
        let l0 = localize(&reference_volume, &model, None, &options);
        let Some(ilm0) = l0.ilm.as_deref() else {
            println!("seed {seed}: no reference ILM ({:?})", l0.result.rejected);
            continue;
        };
        let fp0 = RetinaTracker::footprints(&l0, &l0.result, None);
        if args.iter().any(|a| a == "truth") {
            surface_truth(&eye, &t_wo, ilm0, &fp0);
        }
        let reference = ReferenceSurface::new(ilm0, &fp0, &reg)?;
        for (k, &angle) in angles.iter().enumerate() {
            let rotation = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), angle.to_radians());
            let volume = render_at(&rotation, k as u64 + 1)?;
            let l = localize(&volume, &model, None, &options);
            let Some(ilm) = l.ilm.as_deref() else {
                println!("seed {seed} angle {angle}: no ILM ({:?})", l.result.rejected);
                continue;
            };
            let fp: Vec<NeedleFootprint> = RetinaTracker::footprints(&l, &l.result, None);
            let start = std::time::Instant::now();
            let fit = register(ilm, &fp, &reference, None, &reg);
            times.push(start.elapsed().as_secs_f64() * 1e3);
            let oct_in_eye = Isometry3::from_parts(Default::default(), rotation.inverse()) * t_wo;
            let truth = true_translation(&t_wo, &oct_in_eye, &reference.centre());
            match fit {
                Ok(r) => {
                    let t = r.translation;
                    let err = ((t.x - truth.x).powi(2) + (t.y - truth.y).powi(2)).sqrt();
                    println!(
                        "seed {seed} angle {angle:5.2}: est ({:7.1}, {:7.1}, {:6.1}) true ({:7.1}, {:7.1}, {:6.1}) um  lateral err {:6.1} um  sigma {:5.1} um  ({:.1} sigma)  res {:.2} um infl {:.2} cells {} it {} coverage {:.2}",
                        t.x * 1e6, t.y * 1e6, t.z * 1e6, truth.x * 1e6, truth.y * 1e6, truth.z * 1e6, err * 1e6, r.lateral_sigma() * 1e6,
                        err / r.lateral_sigma().max(1e-12), r.residual_sigma * 1e6, r.correlation_inflation, r.cells, r.iterations, ilm.coverage()
                    );
                }
                Err(e) => println!("seed {seed} angle {angle:5.2}: refused: {e} (true ({:.1}, {:.1}) um)", truth.x * 1e6, truth.y * 1e6),
            }
        }
    }
    times.sort_by(f64::total_cmp);
    if !times.is_empty() {
        println!("registration: median {:.2} ms, max {:.2} ms over {}", times[times.len() / 2], times[times.len() - 1], times.len());
    }
    Ok(())
}

/// The measured ILM against the eye model's (per cell): the error's rms, and the relief's rms (the
/// true surface minus its least-squares quadric) with its slope's rms.
fn surface_truth(eye: &EyeModel, t_wo: &Isometry3<f64>, ilm: &perception::surface::SurfaceGrid, fp: &[NeedleFootprint]) {
    let cells = perception::retina_motion::usable_cells(ilm, fp);
    let true_z = |x: f64, y: f64| {
        let above = |z: f64| eye.depth_below_ilm(&t_wo.transform_point(&nalgebra::Point3::new(x, y, z)).coords) < 0.0;
        let (mut lo, mut hi) = (-2e-3, 4e-3);
        for _ in 0..50 {
            let mid = 0.5 * (lo + hi);
            if above(mid) {
                lo = mid
            } else {
                hi = mid
            }
        }
        0.5 * (lo + hi)
    };
    let mut errs = Vec::new();
    let mut rows = Vec::new();
    let mut rhs = Vec::new();
    for c in &cells {
        let t = true_z(c[0], c[1]);
        errs.push(c[2] - t);
        let (x, y) = (c[0] - 1.5e-3, c[1] - 1.5e-3);
        rows.push([1.0, x, y, x * x, x * y, y * y]);
        rhs.push(t);
    }
    let n = rows.len();
    let a = nalgebra::DMatrix::from_fn(n, 6, |i, j| rows[i][j]);
    let b = nalgebra::DVector::from_vec(rhs.clone());
    let svd = a.clone().svd(true, true);
    let coef = svd.solve(&b, 1e-18).expect("lsq");
    let relief = &b - &a * &coef;
    let e = nalgebra::DVector::from_vec(errs.clone());
    let ecoef = svd.solve(&e, 1e-18).expect("lsq");
    let edet = &e - &a * &ecoef;
    // The detrended error smoothed over ~120 um (its part that a relief template would carry).
    let mut smooth_e = Vec::new();
    for i in 0..n {
        let (mut sw, mut s) = (0.0, 0.0);
        for j in 0..n {
            let d2 = (cells[i][0] - cells[j][0]).powi(2) + (cells[i][1] - cells[j][1]).powi(2);
            if d2 < (360e-6f64).powi(2) {
                let w = (-d2 / (2.0 * 120e-6f64.powi(2))).exp();
                sw += w;
                s += w * edet[j];
            }
        }
        smooth_e.push(s / sw);
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    println!("  detrended error rms {:.2} um, its smooth part rms {:.2} um", rms(edet.as_slice()) * 1e6, rms(&smooth_e) * 1e6);
    let mean_err = errs.iter().sum::<f64>() / n as f64;
    let rms_err = (errs.iter().map(|e| (e - mean_err).powi(2)).sum::<f64>() / n as f64).sqrt();
    let rms_relief = (relief.iter().map(|r| r * r).sum::<f64>() / n as f64).sqrt();
    println!(
        "  ILM vs model: {n} cells, mean err {:.2} um, rms err {:.2} um; relief rms {:.2} um (max {:.2})",
        mean_err * 1e6,
        rms_err * 1e6,
        rms_relief * 1e6,
        relief.amax() * 1e6
    );
}
