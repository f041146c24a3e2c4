//! The needle calibration above the retina (thesis Ch. 5), on the front end of
//! [`localize`](super::localize).

use super::front_end::front_end;
use super::{LocalizeOptions, StageTimings};
use crate::calibration::{average, bevel_from_points, body_features, NeedleCalibration};
use crate::estimate::Rejection;
use crate::needle::{NeedleKind, NeedleModel};
use crate::pose::estimate_pose;
use crate::volume::Volume;
use nalgebra::Vector3;

/// Largest relative deviation of a calibrated main-body diameter d2 or thin-part length l from
/// the needle model's nominal value (manufacturing spread and deformation are a few per cent;
/// thesis Table 5.1 measures both within 5 µm of the caliper).
pub const BODY_DIMENSION_TOLERANCE: f64 = 0.15;

/// Whether a main body of diameter `d2` whose start C2 lies `l` behind the tip is the needle's
/// (see [`BODY_DIMENSION_TOLERANCE`]).
fn check_body_dimensions(model: &NeedleModel, d2: f64, l: f64) -> Result<(), Rejection> {
    let tol = BODY_DIMENSION_TOLERANCE;
    if !((d2 - model.diameter).abs() <= tol * model.diameter) {
        return Err(Rejection::BodyDiameterMismatch { fitted: d2, model: model.diameter });
    }
    if let Some(thin) = model.thin_length {
        let nominal = thin + model.taper_length.unwrap_or(0.0);
        if !((l - nominal).abs() <= tol * nominal) {
            return Err(Rejection::BodyStartMismatch { measured: l, model: nominal });
        }
    }
    Ok(())
}

/// Calibrate a microcannula above the retina from several volumes of it (thesis: 5), averaging
/// the per-volume results (Ch. 5, Eq. 5.2–5.6).
pub fn calibrate_needle(volumes: &[Volume], model: &NeedleModel, options: &LocalizeOptions) -> Result<NeedleCalibration, Rejection> {
    if model.kind != NeedleKind::Microcannula {
        return Err(Rejection::NoCalibrationFeature { needle: model.name.as_str().into() });
    }
    let mut parts = Vec::new();
    let mut last_err = Rejection::NeedleAbsent;
    for volume in volumes {
        let mut t = StageTimings::default();
        let seg = match front_end(volume, model, options, &mut t) {
            Ok((s, _)) => s,
            Err((r, _)) => {
                last_err = r;
                continue;
            }
        };
        let distortion = volume.meta.distortion.as_ref();
        let Some(f) = body_features(&seg, model, distortion, true, options.seed) else {
            last_err = Rejection::BodyAxisNotFound;
            continue;
        };
        let (Some(thin), Some(visual_tip)) = (f.thin_axis, seg.visual_tip) else {
            last_err = Rejection::ThinPartNotFound;
            continue;
        };
        let pts: Vec<Vector3<f64>> = seg.needle.iter().map(|p| p.position).collect();
        let Some(pose) = estimate_pose(&pts, &thin, &visual_tip, model, &options.pose) else {
            last_err = Rejection::CalibrationFitNotConverged;
            continue;
        };
        // Bevel plane from the tip segment's points (those ahead of the thin part's start).
        let tip_end = f.profile.tip_end.unwrap_or(f.profile.thin_end);
        let bevel_pts: Vec<Vector3<f64>> = seg
            .needle
            .iter()
            .filter(|p| {
                let t = if seg.tip_at_low_y { p.position.y } else { -p.position.y };
                t < tip_end
            })
            .map(|p| p.position)
            .collect();
        // The main body must really be in view: a width profile fitted to a needle whose body is
        // out of the field (or above the imaging range) still returns four segments, but its
        // "body" is the thin part or the joint. d2 and l = |T − C2| far from the needle's
        // nominal dimensions (Table 5.1: within 5 µm of them on real needles) mark that case.
        if let Err(reason) = check_body_dimensions(model, f.body_diameter, (pose.pose.tip - f.body_start).norm()) {
            last_err = reason;
            continue;
        }
        let bevel = bevel_from_points(&bevel_pts, &pose.pose.axis, options.seed);
        parts.push(NeedleCalibration {
            needle: model.name.clone(),
            body_axis: f.body_axis.direction,
            body_start: f.body_start,
            body_diameter: f.body_diameter,
            thin_axis: pose.pose.axis,
            thin_diameter: f.thin_diameter.unwrap_or(model.tip_diameter()),
            bevel_roll: bevel.map(|b| b.0),
            bevel_angle: bevel.map(|b| b.1),
            tip: pose.pose.tip,
            roll: pose.pose.roll,
            volumes: 1,
            tip_spread: 0.0,
        });
    }
    average(&parts).ok_or(last_err)
}
