//! The tip end's sections, which the tip-end fit of [`localize`](super::localize) matches
//! (`pose::fit_tip_end`).

use crate::geometry::Line3;
use crate::needle::NeedleModel;
use crate::pose::SectionObservation;
use crate::segmentation::{topmost_columns, Segmentation};
use crate::surface::SurfaceGrid;
use crate::volume::{Distortion, Volume};
use nalgebra::Vector3;

/// Where a section's lateral edge lies past the centre of its outermost needle column, in
/// A-scans (`tip_end_observations`). Half a column would be right for a column counted when its
/// centre lies inside the section; the topmost-above-threshold test also counts the column just
/// outside a blurred edge, so a little less. The tip-end fit's error along the axis is a sawtooth
/// in where the tip falls between the B-scans and columns (its estimate stays put over a few µm of
/// true motion, then jumps); an axial track averages it over that phase, so the pad is set by the
/// error's mean over the phase, which `tests/perception_image.rs` holds within ±2 µm, and by the
/// workflow's final depths (BENCHMARKS.md has the sweeps and runs).
const SECTION_EDGE_PAD: f64 = 0.45;

/// Length along the axis (m) over which the full cross-section's visible half-width is measured,
/// behind the bevel.
const FULL_SECTION_SPAN: f64 = 250e-6;

/// B-scans cut at the tip end of the needle: from 3 ahead of the visual tip's B-scan to 8 behind
/// it, the lateral extent of the needle's top surface seen in each (the topmost contour's
/// columns that lie on the fitted cylinder of `line`, on its microscope side and above the ILM
/// where they are), in true frame O. Also the half-width that the needle's full cross-section
/// shows (its flanks may be too oblique to be seen; `pose::Visibility`), measured behind the
/// bevel; where no full section is in view there, the candidates for it: the widest section at
/// the tip end (a lower bound) and infinity (all of it seen).
pub fn tip_end_observations(
    volume: &Volume,
    seg: &Segmentation,
    line: &Line3,
    model: &NeedleModel,
    ilm: &SurfaceGrid,
    k: usize,
    distortion: Option<&Distortion>,
) -> (Vec<SectionObservation>, Vec<f64>) {
    let [nx, ny, nz] = volume.dims;
    let [sx, sy, sz] = volume.voxel_size;
    let r = model.tip_diameter() / 2.0;
    let Some(tb) = seg.tip_bscan else { return (Vec::new(), Vec::new()) };
    let n = line.direction;
    if n.y.abs() < 0.05 {
        return (Vec::new(), Vec::new());
    }
    let correct = |p: Vector3<f64>| distortion.map_or(p, |d| crate::distortion::correct(d, &p));
    let tol = 10e-6 + 2.0 * sz;
    let ahead: isize = if seg.tip_at_low_y { -1 } else { 1 };
    let mut top = Vec::with_capacity(nx);
    let mut observe = |j: usize| -> Option<SectionObservation> {
        let y_raw = j as f64 * sy;
        let t = (line.point.y - y_raw) / n.y;
        let centre = line.point - n * t;
        let c_true = correct(centre);
        // The ILM's tangent plane under the section's centre, evaluated at each column: a
        // curved or tilted retina beside the centre may lie higher than the ILM at the centre.
        let ilm_z_at = ilm.tangent_height(c_true.x, c_true.y, k)?;
        let threshold = seg.stats.get(j)?.threshold;
        let x0 = ((centre.x - r - 4.0 * sx) / sx).floor().max(0.0) as usize;
        let x1 = (((centre.x + r + 4.0 * sx) / sx).ceil().max(0.0) as usize).min(nx - 1);
        topmost_columns(volume.bscan(j), nx, nz, threshold, x0, x1, &mut top);
        let on_needle = |x: usize| -> Option<Vector3<f64>> {
            let z = top[x]? as f64 * sz;
            let p = correct(Vector3::new(x as f64 * sx, y_raw, z));
            let foot = line.project(&p);
            (line.distance(&p) <= r + tol && p.z - foot.z <= tol && p.z < ilm_z_at(p.x, p.y) - 20e-6).then_some(p)
        };
        // The run of needle columns nearest the section's centre.
        let mut best: Option<(usize, usize, f64)> = None;
        let mut x = x0;
        while x <= x1 {
            if on_needle(x).is_none() {
                x += 1;
                continue;
            }
            let start = x;
            while x < x1 && on_needle(x + 1).is_some() {
                x += 1;
            }
            let mid = 0.5 * (start + x) as f64 * sx;
            let d = (mid - centre.x).abs();
            if best.is_none_or(|b| d < b.2) {
                best = Some((start, x, d));
            }
            x += 1;
        }
        let extent = best.and_then(|(a, b, _)| {
            let (pa, pb) = (on_needle(a)?, on_needle(b)?);
            Some((pa.x - SECTION_EDGE_PAD * sx, pb.x + SECTION_EDGE_PAD * sx))
        });
        Some(SectionObservation { y: c_true.y, extent })
    };
    let at = |offset: isize| -> Option<usize> {
        let j = tb as isize + offset;
        (j >= 0 && (j as usize) < ny).then_some(j as usize)
    };
    let observations: Vec<SectionObservation> = (-8..=3).filter_map(|o| at(o * ahead)).filter_map(&mut observe).collect();
    // Behind the bevel (its length d / tan β along the axis, plus a radius for where the visual
    // tip lies) the section is the whole cylinder, whatever the roll — where it lies wholly in
    // the imaging range (above it the B-scan shows the shaft's mirror ghost or a part of it).
    let per_bscan = sy / n.y.abs();
    let first_far = ((model.bevel_length() + r) / per_bscan).ceil() as isize;
    let last_far = first_far + ((FULL_SECTION_SPAN / per_bscan).ceil() as isize).max(1);
    let in_range = |j: &usize| {
        let t = (line.point.y - *j as f64 * sy) / n.y;
        (line.point - n * t).z - r >= 0.0
    };
    let mut widths: Vec<f64> = (first_far..=last_far)
        .filter_map(|o| at(-o * ahead))
        .filter(in_range)
        .filter_map(&mut observe)
        .filter_map(|o| o.extent.map(|(a, b)| 0.5 * (b - a)))
        .collect();
    widths.sort_by(f64::total_cmp);
    let half_widths = match widths.get(widths.len() / 2) {
        Some(&full) => vec![full],
        // Without a full section in view, the widest section at the tip end bounds it from
        // below; the fit tries that and all of it.
        None => observations.iter().filter_map(|o| o.extent.map(|(a, b)| 0.5 * (b - a))).reduce(f64::max).into_iter().chain([f64::INFINITY]).collect(),
    };
    (observations, half_widths)
}
