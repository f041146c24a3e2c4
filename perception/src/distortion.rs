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
//! what the calibration measures (fit a circle per B-scan, average).
//!
//! For a fixed raw A-scan (x, y) the map is affine in the raw depth z, so whole A-scans can be
//! corrected (and, by the test fixture, distorted) as straight rays.

use crate::geometry::fit_shallow_arc;
use crate::volume::{Distortion, Volume};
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
}

/// Pivot from the circle fitted to one raw profile of a flat surface: returns (lateral centre,
/// pivot distance). The raw profile is an arch (edges deeper), so the circle's centre lies ρ below
/// its apex at depth c; the model gives ρ = z_p²/(c + z_p).
fn pivot_from_circle(center: [f64; 2], radius: f64) -> (f64, f64) {
    let apex = center[1] - radius;
    let z_p = 0.5 * (radius + (radius * radius + 4.0 * radius * apex.max(0.0)).sqrt());
    (center[0], z_p)
}

/// Sub-voxel depth of the first bright crossing along an A-scan (half-way between the vitreous
/// level and the surface peak), in voxels.
fn surface_crossing(column: &[u8], threshold: u8) -> Option<f64> {
    let k = column.iter().position(|&v| v >= threshold)?;
    let peak = column[k..column.len().min(k + 6)].iter().copied().max().unwrap_or(threshold) as f64;
    let floor = column[..k].iter().rev().take(8).map(|&v| v as f64).sum::<f64>() / (k.clamp(1, 8)) as f64;
    let half = 0.5 * (peak + floor);
    // Walk back/forward to the half-maximum crossing and interpolate linearly.
    let mut j = k;
    while j > 0 && column[j] as f64 > half {
        j -= 1;
    }
    while j + 1 < column.len() && (column[j + 1] as f64) < half {
        j += 1;
    }
    let (a, b) = (column[j] as f64, column.get(j + 1).copied().unwrap_or(column[j]) as f64);
    let frac = if (b - a).abs() > 1e-9 { ((half - a) / (b - a)).clamp(0.0, 1.0) } else { 0.0 };
    Some(j as f64 + frac)
}

/// Calibrate the galvanometer pivots from a raw scan of a flat glass slide (§4.3.1): in every
/// B-scan the slide's top surface is detected per A-scan (threshold, sub-voxel), a circle is
/// fitted, and the pivot (x_c, z_xc) is the average over B-scans; then the profiles along Y at
/// fixed X — after correcting the X mirror — give (y_c, z_yc) the same way.
pub fn calibrate_distortion(volume: &Volume) -> Result<Distortion, CalibrationError> {
    let [nx, ny, nz] = volume.dims;
    let [sx, sy, sz] = volume.voxel_size;
    let max = volume.data.iter().copied().max().unwrap_or(0);
    if max < 100 {
        return Err(CalibrationError::TooFewProfiles { found: 0, needed: 3 });
    }
    let threshold = ((max as u16 + 40) / 2).min(255) as u8;
    // Raw surface depth per A-scan (m), NaN where none.
    let mut depth = vec![f64::NAN; nx * ny];
    for y in 0..ny {
        for x in 0..nx {
            let col = &volume.data[volume.index(x, y, 0)..volume.index(x, y, 0) + nz];
            if let Some(k) = surface_crossing(col, threshold) {
                depth[y * nx + x] = k * sz;
            }
        }
    }
    let needed = 3;
    let mut x_fits = Vec::new();
    for y in 0..ny {
        let pts: Vec<[f64; 2]> = (0..nx)
            .filter_map(|x| {
                let d = depth[y * nx + x];
                d.is_finite().then_some([x as f64 * sx, d])
            })
            .collect();
        if pts.len() >= nx / 2 {
            if let Some((c, r)) = fit_shallow_arc(&pts) {
                x_fits.push(pivot_from_circle(c, r));
            }
        }
    }
    if x_fits.len() < needed {
        return Err(CalibrationError::TooFewProfiles { found: x_fits.len(), needed });
    }
    let x_c = x_fits.iter().map(|f| f.0).sum::<f64>() / x_fits.len() as f64;
    let z_xc = x_fits.iter().map(|f| f.1).sum::<f64>() / x_fits.len() as f64;
    if !(z_xc.is_finite() && z_xc > 0.0 && z_xc < 100.0) {
        return Err(CalibrationError::Degenerate { radius_mm: z_xc * 1e3 });
    }
    // Y profiles on X-corrected depths z*.
    let mut y_fits = Vec::new();
    for x in 0..nx {
        let pts: Vec<[f64; 2]> = (0..ny)
            .filter_map(|y| {
                let d = depth[y * nx + x];
                if !d.is_finite() {
                    return None;
                }
                let theta = (x as f64 * sx - x_c) / z_xc;
                let z_star = (z_xc + d) * theta.cos() - z_xc;
                Some([y as f64 * sy, z_star])
            })
            .collect();
        if pts.len() >= ny / 2 {
            if let Some((c, r)) = fit_shallow_arc(&pts) {
                y_fits.push(pivot_from_circle(c, r));
            }
        }
    }
    if y_fits.len() < needed {
        return Err(CalibrationError::TooFewProfiles { found: y_fits.len(), needed });
    }
    let y_c = y_fits.iter().map(|f| f.0).sum::<f64>() / y_fits.len() as f64;
    let z_yc = y_fits.iter().map(|f| f.1).sum::<f64>() / y_fits.len() as f64;
    if !(z_yc.is_finite() && z_yc > 0.0 && z_yc < 100.0) {
        return Err(CalibrationError::Degenerate { radius_mm: z_yc * 1e3 });
    }
    Ok(Distortion { x_c, z_xc, y_c, z_yc })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{Background, Scene};

    #[test]
    fn correct_and_distort_are_inverse() {
        let d = Distortion::THESIS;
        for p in [Vector3::new(0.0, 0.0, 0.0), Vector3::new(3e-3, 1e-3, 2e-3), Vector3::new(0.2e-3, 2.9e-3, 0.7e-3)] {
            let back = correct(&d, &distort(&d, &p));
            assert!((back - p).norm() < 1e-12, "{p} {back}");
        }
        // A flat true surface appears deeper at the edges of the field (concave-up arc).
        let centre = distort(&d, &Vector3::new(d.x_c, d.y_c, 1e-3));
        let edge = distort(&d, &Vector3::new(0.0, d.y_c, 1e-3));
        assert!(edge.z - centre.z > 5e-6, "{}", edge.z - centre.z);
    }

    #[test]
    fn calibrate_from_flat_slide_recovers_pivots() {
        let scene = Scene {
            background: Background::FlatSlide { depth: 0.8e-3 },
            needle: None,
            distortion: Some(Distortion::THESIS),
            ..Scene::needle_above_retina([256, 64, 1024], 11)
        };
        let (volume, _) = scene.render();
        let d = calibrate_distortion(&volume).unwrap();
        let t = Distortion::THESIS;
        assert!((d.x_c - t.x_c).abs() < 0.1e-3, "{d:?}");
        assert!((d.z_xc / t.z_xc - 1.0).abs() < 0.15, "{d:?}");
        assert!((d.y_c - t.y_c).abs() < 0.3e-3, "{d:?}");
        assert!((d.z_yc / t.z_yc - 1.0).abs() < 0.4, "{d:?}");
        // What matters: correcting with the calibration flattens the slide to within a few µm.
        let mut worst: f64 = 0.0;
        for (x, y) in [(0.1e-3, 0.1e-3), (2.9e-3, 2.9e-3), (1.5e-3, 1.5e-3), (0.1e-3, 2.9e-3)] {
            let raw = distort(&t, &Vector3::new(x, y, 0.8e-3));
            worst = worst.max((correct(&d, &raw).z - 0.8e-3).abs());
        }
        assert!(worst < 3e-6, "{worst}");
    }

    #[test]
    fn blank_volume_gives_typed_error() {
        let scene = Scene { background: Background::Empty, needle: None, ..Scene::needle_above_retina([64, 16, 128], 1) };
        let (volume, _) = scene.render();
        assert!(calibrate_distortion(&volume).is_err());
    }
}
