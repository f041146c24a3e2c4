//! Needle segmentation per B-scan (thesis §3.3.1, §4.3.2) and the point-cloud stages after it.
//!
//! Per B-scan (in parallel): an adaptive threshold from the B-scan's own statistics, a 3×3 median
//! then a 3×3 Gaussian filter of the binary image, the topmost contour by scanning every column
//! top to bottom, contour groups (connected runs of the topmost contour), an ellipse fit per group
//! with the minor-axis filter m_e < m_t and the reflection filter of Eq. 3.1, and the groups'
//! bounding boxes. Then the whole volume: a point cloud (x, y, z, vote), a voxel grid with a fixed
//! origin, Euclidean clustering on a kd-tree (kiddo), the needle as the cluster with most votes,
//! the visual tip as the centroid of that cluster in its first B-scan (at the tip end), and the
//! retina as the remaining surface points.
//!
//! Speed: the binary image and its filters are never materialised. Each column is searched for
//! its first raw above-threshold voxel with a vectorisable chunked scan, and the filtered binary
//! is evaluated only around such candidates, so a column costs about one read of the voxels above
//! the first surface.

mod cloud;
mod contour;
mod groups;
mod stats;
#[cfg(test)]
mod tests;

pub use cloud::{cluster_from_votes, voxel_grid};
pub use contour::{topmost_columns, topmost_contour};
pub use stats::{bscan_stats, BscanStats};

use crate::distortion;
use crate::geometry::Ellipse;
use crate::volume::Volume;
use groups::{segment_bscan, BscanResult};
use nalgebra::Vector3;
use rayon::prelude::*;

/// Tuning of the segmentation. Lengths in metres.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentationOptions {
    /// Threshold = the 90th percentile of the vitreous' 3×3 medians + k × (that − their median)
    /// ([`bscan_stats`]): above the median-filtered noise by a multiple of its own spread,
    /// whatever the instrument's noise floor, log-compression range or speckle.
    pub threshold_spread: f64,
    /// … and at least this many grey levels above that percentile …
    pub min_margin: f64,
    /// … and at least this fraction of the way from the background to the brightest structures'
    /// level: on a clean, high-contrast volume the noise rule alone would put the threshold low on
    /// the surfaces' rising edges, where speckle moves the first voxel over it most.
    pub bright_fraction: f64,
    /// Largest depth step between neighbouring columns inside one contour group: this many
    /// metres, or `max_contour_slope` × the column spacing if that is more (a steep needle's
    /// cross-section is a tall ellipse whose top arc climbs faster than 20 µm per column on a
    /// coarse lateral grid).
    pub max_contour_step: f64,
    pub max_contour_slope: f64,
    /// Fewest columns for a contour group to be fitted.
    pub min_group_columns: usize,
    /// Minor-axis filter: accept an ellipse when m_e (full minor axis) < m_t …
    pub minor_axis_max: f64,
    /// … and m_e > this (rejects noise specks).
    pub minor_axis_min: f64,
    /// Reflection filter tolerance μ (Eq. 3.1): a box whose top edge is within μ of the top of the
    /// imaging range is the mirror artefact of a needle leaving the range.
    pub reflection_margin: f64,
    /// Voxel-grid leaf.
    pub leaf: f64,
    /// Euclidean clustering tolerance t (Eq. 4.2).
    pub cluster_tolerance: f64,
}

impl SegmentationOptions {
    /// Defaults for a needle of outer diameter `diameter` and thinnest diameter `thin`.
    pub fn for_needle(diameter: f64, thin: f64) -> Self {
        Self {
            threshold_spread: 2.0,
            min_margin: 3.0,
            bright_fraction: 0.2,
            max_contour_step: 20e-6,
            max_contour_slope: 2.0,
            min_group_columns: 6,
            minor_axis_max: 1.5 * diameter,
            minor_axis_min: 0.4 * thin,
            reflection_margin: 10e-6,
            leaf: 20e-6,
            cluster_tolerance: 50e-6,
        }
    }
}

/// A contour group's bounding box B = (Bx, By, Bz, w, h) in raw frame-O metres, with its ellipse.
#[derive(Debug, Clone, PartialEq)]
pub struct BoundingBox {
    pub bscan: usize,
    /// y of the B-scan.
    pub y: f64,
    pub x_min: f64,
    pub x_max: f64,
    /// Top edge (smallest z) and bottom edge of the contour.
    pub z_top: f64,
    pub z_bottom: f64,
    pub ellipse: Ellipse,
    /// Index of the group's first point in the raw cloud.
    pub first_point: usize,
}

impl BoundingBox {
    pub fn width(&self) -> f64 {
        self.x_max - self.x_min
    }
    /// Middle of the top border, p_i of Eq. 3.2 (raw coordinates).
    pub fn top_middle(&self) -> Vector3<f64> {
        Vector3::new(0.5 * (self.x_min + self.x_max), self.y, self.z_top)
    }
}

/// One surface point of the cloud P = (x, y, z, b).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    pub position: Vector3<f64>,
    pub vote: bool,
    pub bscan: u32,
}

/// What segmentation hands to the later stages (frame O, metres, distortion-corrected).
#[derive(Debug, Clone, Default)]
pub struct Segmentation {
    /// Voxelised needle cluster.
    pub needle: Vec<SurfacePoint>,
    /// Voxelised remaining surface points (the retina).
    pub retina: Vec<SurfacePoint>,
    /// Accepted (voted) bounding boxes that belong to the needle cluster, in raw coordinates.
    pub boxes: Vec<BoundingBox>,
    /// All voted boxes of the volume before clustering (raw), for diagnostics.
    pub voted_boxes: usize,
    /// Needle-sized arcs that open upward, dropped from the cloud: the mirror ghost of a needle
    /// whose shaft is above the imaging range (thesis Fig. 3.1b), so evidence of a needle in view.
    pub mirror_ghosts: usize,
    pub visual_tip: Option<Vector3<f64>>,
    /// B-scan of the visual tip, and whether the tip end is at the low-y end of the cluster.
    pub tip_bscan: Option<usize>,
    pub tip_at_low_y: bool,
    pub needle_votes: usize,
    /// The needle's cluster was joined to the retina's (contact or in tissue).
    pub merged_with_retina: bool,
    pub stats: Vec<BscanStats>,
}

/// Run segmentation on a volume. `stats` are the per-B-scan threshold statistics (from
/// [`bscan_stats`], computed once for the quality gates too).
pub fn segment(volume: &Volume, stats: &[BscanStats], opts: &SegmentationOptions) -> Segmentation {
    let [_, ny, _] = volume.dims;
    let results: Vec<BscanResult> = (0..ny).into_par_iter().map(|y| segment_bscan(volume, y, stats[y], opts)).collect();
    let mut raw = Vec::with_capacity(results.iter().map(|r| r.points.len()).sum());
    let mut boxes = Vec::new();
    let mirror_ghosts = results.iter().map(|r| r.mirror_ghosts).sum();
    for r in results {
        let offset = raw.len();
        raw.extend(r.points);
        boxes.extend(r.boxes.into_iter().map(|mut b| {
            b.first_point += offset;
            b
        }));
    }
    if let Some(d) = &volume.meta.distortion {
        for p in &mut raw {
            p.position = distortion::correct(d, &p.position);
        }
    }
    let (voxels, voxel_of) = voxel_grid(&raw, opts.leaf);
    let tolerance = opts.cluster_tolerance.max(1.6 * volume.voxel_size[1]);
    let (label, votes) = cluster_from_votes(&voxels, tolerance);
    let voted_boxes = boxes.len();
    let mut seg = Segmentation { voted_boxes, mirror_ghosts, stats: stats.to_vec(), ..Default::default() };
    let Some((needle_id, &needle_votes)) = votes.iter().enumerate().max_by_key(|(i, v)| (**v, usize::MAX - *i)) else {
        seg.retina = voxels;
        return seg;
    };
    seg.needle_votes = needle_votes;
    let needle_id = needle_id as u32;
    // A needle touching the retina (in contact or in the tissue) joins the retina's cluster; then
    // keep only the voted voxels of that cluster as the needle. The retina spans the field while
    // the needle is narrow in x about its own voted boxes — its unvoted bevel slices and the
    // mirror ghost where it leaves the range (Eq. 3.1) stay near them. The test is against the
    // voted boxes' own x-span, not the field alone: a microcannula crossing the B-scans at a yaw
    // of 30° spans half a 4 mm field with its 3 mm thin part and 0.9 mm body while well above the
    // retina, and its bevel (d1 / tan β ≈ 0.9 mm long, flat in every B-scan it cuts, so never
    // voted) must stay in its cluster for the visual tip to be at the tip.
    let (xmin, xmax) =
        voxels.iter().zip(&label).filter(|(_, l)| **l == needle_id).fold((f64::MAX, f64::MIN), |a, (p, _)| (a.0.min(p.position.x), a.1.max(p.position.x)));
    let (bxmin, bxmax) =
        boxes.iter().filter(|b| label[voxel_of[b.first_point] as usize] == needle_id).fold((f64::MAX, f64::MIN), |a, b| (a.0.min(b.x_min), a.1.max(b.x_max)));
    let field_x = volume.dims[0] as f64 * volume.voxel_size[0];
    let box_span = (bxmax - bxmin).max(0.0);
    seg.merged_with_retina = xmax - xmin > (0.5 * field_x).max((box_span + 0.25 * field_x).min(0.9 * field_x));
    for (p, l) in voxels.iter().zip(&label) {
        if *l == needle_id && (!seg.merged_with_retina || p.vote) {
            seg.needle.push(*p);
        } else {
            seg.retina.push(*p);
        }
    }
    seg.boxes = boxes.into_iter().filter(|b| label[voxel_of[b.first_point] as usize] == needle_id).collect();
    // Visual tip: centroid of the cluster in its first B-scan at the tip end. The tip end is the
    // end of the cluster that does not touch the edge of the scan (the needle enters the field
    // from outside); if undecidable, the lowest B-scan as in the thesis.
    let (bmin, bmax) = seg.needle.iter().fold((u32::MAX, 0), |a, p| (a.0.min(p.bscan), a.1.max(p.bscan)));
    let low_touches = bmin == 0;
    let high_touches = bmax as usize + 1 >= ny;
    seg.tip_at_low_y = !low_touches || high_touches;
    let tip_bscan = if seg.tip_at_low_y { bmin } else { bmax };
    let slice: Vec<&SurfacePoint> = seg.needle.iter().filter(|p| p.bscan == tip_bscan).collect();
    if !slice.is_empty() {
        seg.visual_tip = Some(slice.iter().fold(Vector3::zeros(), |a, p| a + p.position) / slice.len() as f64);
        seg.tip_bscan = Some(tip_bscan as usize);
    }
    seg
}
