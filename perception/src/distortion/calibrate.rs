//! Calibration of the galvanometer pivots from one slide scan, or from four in the reversal
//! orientations (§4.3.1, Eq. 4.1).

use super::pivots::{circle_pivots, fit_multi};
use super::{detect_slide_surface, fit_pivots, fit_pivots_multi, plane_raw_depth, CalibrationError};
use crate::stats::upper_median_in_place;
use crate::volume::{Distortion, Volume};
use nalgebra::Vector3;

/// Raw surface depth grid (NaN where none) from detected points on the volume's lateral grid.
fn depth_grid(points: &[Vector3<f64>], dims: [usize; 3], voxel: [f64; 3]) -> Vec<f64> {
    let [nx, ny, _] = dims;
    let mut depth = vec![f64::NAN; nx * ny];
    for p in points {
        let (ix, iy) = ((p.x / voxel[0]).round() as usize, (p.y / voxel[1]).round() as usize);
        if ix < nx && iy < ny {
            depth[iy * nx + ix] = p.z;
        }
    }
    depth
}

/// Calibrate the galvanometer pivots from one raw scan of a flat glass slide (§4.3.1, Eq. 4.1):
/// detect the top surface per A-scan with a sub-voxel line fit ([`detect_slide_surface`]),
/// initialise with the thesis's per-B-scan circle fits, then fit Eq. 4.1 jointly to all A-scans
/// ([`fit_pivots`]).
///
/// Accuracy limit: the slide's own form error enters one-to-one. The Y mirror's sag over a 3 mm
/// field is only Δy²/(2·z_yc) ≈ 2.6 µm, so a slide bow of 26 nm over the field moves z_yc by 1 %;
/// a ±3 µm slide gives 3–38 % in y_c or z_yc (BENCHMARKS.md). Use [`calibrate_distortion_reversal`] with
/// such a slide.
pub fn calibrate_distortion(volume: &Volume) -> Result<Distortion, CalibrationError> {
    if let Some(reason) = crate::slide_scan::unusable_slide_scan(volume) {
        return Err(CalibrationError::Unusable(reason));
    }
    let points = detect_slide_surface(volume);
    if points.len() < 50 {
        return Err(CalibrationError::TooFewProfiles { found: 0, needed: 3 });
    }
    let init = circle_pivots(&depth_grid(&points, volume.dims, volume.voxel_size), volume.dims, volume.voxel_size)?;
    Ok(fit_pivots(&points, &init)?.distortion)
}

/// Calibrate from four scans of the same slide in the four reversal orientations, in this order:
/// as placed; turned 180° about O.z; turned over about the O.y axis (x mirrored, face down); turned
/// over about the O.x axis (y mirrored, face down), each centred on the field. A surface term
/// xⁱyʲ of the slide's form appears with signs +1, (−1)^(i+j), −(−1)^i, −(−1)^j in the four scans
/// (a turned-over plate of uniform thickness shows its form inverted), so the average of the
/// four raw depth maps keeps only the terms with i and j both odd (twist xy, x³y, …), which are
/// orthogonal on the centred grid to everything Eq. 4.1 produces, while the distortion's
/// signature is the same in all four. The circle fits on the averaged map initialise a joint
/// fit of Eq. 4.1 to all four scans ([`fit_pivots_multi`]: shared pivots, one plane depth each;
/// on a common set of A-scans its normal equations see exactly the averaged map), which is
/// refitted on the A-scans that are inliers in all four scans. This is the
/// classical reversal technique of flatness metrology; it cancels the slide's bending, not a
/// thickness variation between its two faces (half of which remains).
pub fn calibrate_distortion_reversal(volumes: &[Volume]) -> Result<Distortion, CalibrationError> {
    if volumes.len() != 4 {
        return Err(CalibrationError::TooFewProfiles { found: volumes.len(), needed: 4 });
    }
    let (dims, voxel) = (volumes[0].dims, volumes[0].voxel_size);
    if volumes.iter().any(|v| v.dims != dims || v.voxel_size != voxel) {
        return Err(CalibrationError::MismatchedScans);
    }
    for (i, volume) in volumes.iter().enumerate() {
        if let Some(reason) = crate::slide_scan::unusable_slide_scan(volume) {
            return Err(CalibrationError::Unusable(format!("scan {}: {reason}", i + 1)));
        }
    }
    let scans: Vec<Vec<Vector3<f64>>> = volumes.iter().map(detect_slide_surface).collect();
    let grids: Vec<Vec<f64>> = scans.iter().map(|s| depth_grid(s, dims, voxel)).collect();
    let mean: Vec<f64> = (0..grids[0].len()).map(|i| grids.iter().map(|g| g[i]).sum::<f64>() / 4.0).collect();
    let init = circle_pivots(&mean, dims, voxel)?;
    let refs: Vec<&[Vector3<f64>]> = scans.iter().map(|s| s.as_slice()).collect();
    let first = fit_pivots_multi(&refs, &init)?.distortion;
    // Balance: keep only the A-scans that are present and inliers (4·1.4826·MAD about the scan's
    // median residual) in all four scans, so the form cancels point by point; refit untrimmed.
    let [nx, ny, _] = dims;
    let mut good = vec![0u8; nx * ny];
    for scan in &scans {
        let mut r: Vec<f64> = scan.iter().map(|q| q.z - plane_raw_depth(&first, 0.0, q.x, q.y)).collect();
        let centre = upper_median_in_place(&mut r.clone()).unwrap_or(f64::NAN);
        let mut abs: Vec<f64> = r.iter().map(|v| (v - centre).abs()).collect();
        let limit = 4.0 * 1.4826 * upper_median_in_place(&mut abs).unwrap_or(f64::NAN);
        for (q, v) in scan.iter().zip(r.iter_mut()) {
            let (ix, iy) = ((q.x / voxel[0]).round() as usize, (q.y / voxel[1]).round() as usize);
            if ix < nx && iy < ny && (*v - centre).abs() <= limit {
                good[iy * nx + ix] += 1;
            }
        }
    }
    let balanced: Vec<Vec<Vector3<f64>>> = scans
        .iter()
        .map(|scan| {
            scan.iter()
                .copied()
                .filter(|q| {
                    let (ix, iy) = ((q.x / voxel[0]).round() as usize, (q.y / voxel[1]).round() as usize);
                    ix < nx && iy < ny && good[iy * nx + ix] == 4
                })
                .collect()
        })
        .collect();
    let refs: Vec<&[Vector3<f64>]> = balanced.iter().map(|s| s.as_slice()).collect();
    Ok(fit_multi(&refs, &first, 0)?.distortion)
}
