//! Galvanometer distortion (thesis §4.3.1, Eq. 4.1) and its calibration from a flat glass slide.
//!
//! Model (frame O, metres). The two scan mirrors pivot about virtual centres above the volume
//! (towards the microscope, i.e. at negative z): M_x at (x_c, −z_xc) in the XZ plane and M_y at
//! (y_c, −z_yc) in the YZ plane. A raw voxel's lateral position encodes a scan angle, its depth a
//! path length from the pivot:
//!   θ = (x − x_c)/z_xc,  R_x = z_xc + z,   x' = R_x sin θ + x_c,  z* = R_x cos θ − z_xc,
//!   φ = (y − y_c)/z_yc,  R_y = z_yc + z*,  y' = R_y sin φ + y_c,  z' = R_y cos φ − z_yc,
//! which is Eq. 4.1 with R and the polar angles expressed in the raw coordinates. A flat surface
//! therefore appears in every B-scan as a shallow concave-up arc whose apex is at x_c, which is
//! what the calibration measures: the thesis's per-B-scan circles (averaged) initialise a joint
//! least-squares fit of Eq. 4.1 to every A-scan's sub-voxel surface depth ([`fit_pivots`]). One
//! scan cannot separate the slide's own form from the pivots; four scans in the reversal
//! orientations can ([`calibrate_distortion_reversal`]; numbers in BENCHMARKS.md).
//!
//! For a fixed raw A-scan (x, y) the map is affine in the raw depth z, so whole A-scans can be
//! corrected (and, by the test fixture, distorted) as straight rays.

mod calibrate;
mod pivots;
mod slide_surface;
#[cfg(test)]
mod tests;

pub use calibrate::{calibrate_distortion, calibrate_distortion_reversal};
pub use pivots::{fit_pivots, fit_pivots_multi, PivotFit};
pub use slide_surface::{detect_slide_surface, line_edge, LineProfile};

use crate::volume::Distortion;
use nalgebra::Vector3;

/// Raw (distorted) position → true position, Eq. 4.1.
pub fn correct(d: &Distortion, raw: &Vector3<f64>) -> Vector3<f64> {
    let theta = (raw.x - d.x_c) / d.z_xc;
    let r_x = d.z_xc + raw.z;
    let x = r_x * theta.sin() + d.x_c;
    let z_star = r_x * theta.cos() - d.z_xc;
    let phi = (raw.y - d.y_c) / d.z_yc;
    let r_y = d.z_yc + z_star;
    Vector3::new(x, r_y * phi.sin() + d.y_c, r_y * phi.cos() - d.z_yc)
}

/// True position → raw (distorted) position: the exact inverse of [`correct`].
pub fn distort(d: &Distortion, true_p: &Vector3<f64>) -> Vector3<f64> {
    let r_y = ((true_p.y - d.y_c).powi(2) + (true_p.z + d.z_yc).powi(2)).sqrt();
    let phi = (true_p.y - d.y_c).atan2(true_p.z + d.z_yc);
    let y = d.y_c + d.z_yc * phi;
    let z_star = r_y - d.z_yc;
    let r_x = ((true_p.x - d.x_c).powi(2) + (z_star + d.z_xc).powi(2)).sqrt();
    let theta = (true_p.x - d.x_c).atan2(z_star + d.z_xc);
    Vector3::new(d.x_c + d.z_xc * theta, y, r_x - d.z_xc)
}

/// The true-space ray of raw A-scan (x, y): true(raw z = k·dz) = origin + k·step.
pub fn distort_column(d: &Distortion, x: f64, y: f64, dz: f64) -> (Vector3<f64>, Vector3<f64>) {
    let origin = correct(d, &Vector3::new(x, y, 0.0));
    let step = correct(d, &Vector3::new(x, y, dz)) - origin;
    (origin, step)
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CalibrationError {
    #[error("too few B-scans with a detectable slide surface ({found} of {needed} needed)")]
    TooFewProfiles { found: usize, needed: usize },
    #[error("the slide surface is not curved enough to locate the pivot (radius {radius_mm:.1} mm)")]
    Degenerate { radius_mm: f64 },
    #[error("the reversal scans differ in dimensions or voxel size")]
    MismatchedScans,
    #[error("unusable slide scan: {0}")]
    Unusable(String),
}

/// Raw depth (m) of a flat true plane at depth `c` seen through the pivots `d`, at raw lateral
/// position (x, y): Eq. 4.1 solved for z with z' = c. Every A-scan is a straight ray (unit
/// direction (sin θ, cos θ sin φ, cos θ cos φ), raw depth = path length), so
/// z = [(c + z_yc)/cos φ − z_yc + z_xc]/cos θ − z_xc.
pub fn plane_raw_depth(d: &Distortion, c: f64, x: f64, y: f64) -> f64 {
    let theta = (x - d.x_c) / d.z_xc;
    let phi = (y - d.y_c) / d.z_yc;
    ((c + d.z_yc) / phi.cos() - d.z_yc + d.z_xc) / theta.cos() - d.z_xc
}
