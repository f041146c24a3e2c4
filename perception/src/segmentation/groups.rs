//! One B-scan's contour groups (thesis §3.3.1, §4.3.2): the connected runs of its topmost
//! contour, an ellipse per group with the filters of Eq. 3.1, the accepted groups' boxes.

use super::contour::topmost_contour;
use super::{BoundingBox, BscanStats, SegmentationOptions, SurfacePoint};
use crate::geometry::fit_ellipse;
use crate::volume::Volume;
use nalgebra::Vector3;

/// Result of one B-scan.
pub(super) struct BscanResult {
    pub points: Vec<SurfacePoint>,
    pub boxes: Vec<BoundingBox>,
    /// Contour groups dropped as the mirror ghost of a needle above the range.
    pub mirror_ghosts: usize,
}

/// Segment B-scan `y`: its topmost contour cut into contour groups, an ellipse fitted to each group
/// wide enough; the points of every group (voted when the group is accepted) and the accepted
/// groups' boxes, in raw coordinates. A needle-sized arc that opens upward is dropped.
pub(super) fn segment_bscan(volume: &Volume, y: usize, stats: BscanStats, opts: &SegmentationOptions) -> BscanResult {
    let [nx, _, nz] = volume.dims;
    let [sx, sy, sz] = volume.voxel_size;
    let bscan = volume.bscan(y);
    let mut top = Vec::with_capacity(nx);
    let max_step = (opts.max_contour_step / sz).max(opts.max_contour_slope * sx / sz).max(1.0);
    topmost_contour(bscan, nx, nz, stats.threshold, (4.0 * max_step).ceil() as usize + 4, &mut top);
    let mut points = Vec::with_capacity(nx);
    let mut boxes = Vec::new();
    let mut mirror_ghosts = 0;
    let mut x = 0;
    let mut fit_buf: Vec<[f64; 2]> = Vec::with_capacity(nx);
    while x < nx {
        let Some(z0) = top[x] else {
            x += 1;
            continue;
        };
        // Contour group: connected run of topmost pixels.
        let start = x;
        let mut prev = z0 as f64;
        let mut end = x + 1;
        while end < nx {
            match top[end] {
                Some(z) if (z as f64 - prev).abs() <= max_step => {
                    prev = z as f64;
                    end += 1;
                }
                _ => break,
            }
        }
        let first_point = points.len();
        let mut zmin = u32::MAX;
        let mut zmax = 0;
        fit_buf.clear();
        for (xx, z) in (start..end).filter_map(|xx| top[xx].map(|z| (xx, z))) {
            zmin = zmin.min(z);
            zmax = zmax.max(z);
            fit_buf.push([xx as f64 * sx, z as f64 * sz]);
            points.push(SurfacePoint { position: Vector3::new(xx as f64 * sx, y as f64 * sy, z as f64 * sz), vote: false, bscan: y as u32 });
        }
        let columns = end - start;
        let width = columns as f64 * sx;
        if columns >= opts.min_group_columns && width < 2.0 * opts.minor_axis_max {
            if let Some(e) = fit_ellipse(&fit_buf) {
                let m_e = 2.0 * e.semi_minor;
                let z_top = zmin as f64 * sz;
                let mean_z = fit_buf.iter().map(|p| p[1]).sum::<f64>() / fit_buf.len() as f64;
                // Eq. 3.1: minor-axis filter and reflection filter; plus the arc must be the top of
                // the ellipse (the needle's half-ellipse opens downward, the retina's arcs do not).
                let needle_sized = m_e < opts.minor_axis_max && m_e > opts.minor_axis_min;
                let accepted = needle_sized && z_top > opts.reflection_margin && e.center[1] > mean_z;
                // The mirror ghost of a needle above the imaging range (thesis Fig. 3.1b) is the
                // needle's top arc upside down: a needle-sized arc that opens upward. It is an
                // artefact, neither needle nor retina: dropped from the cloud, so that the
                // needle's cluster does not grow along it into the retina where the ghost, deeper
                // in the B-scans farther from the tip, reaches the ILM.
                if needle_sized && e.center[1] < mean_z {
                    points.truncate(first_point);
                    mirror_ghosts += 1;
                    x = end;
                    continue;
                }
                if accepted {
                    for p in &mut points[first_point..] {
                        p.vote = true;
                    }
                    boxes.push(BoundingBox {
                        bscan: y,
                        y: y as f64 * sy,
                        x_min: start as f64 * sx,
                        x_max: (end - 1) as f64 * sx,
                        z_top,
                        z_bottom: zmax as f64 * sz,
                        ellipse: e,
                        first_point,
                    });
                }
            }
        }
        x = end;
    }
    BscanResult { points, boxes, mirror_ghosts }
}
