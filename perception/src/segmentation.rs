//! Needle segmentation per B-scan (thesis §3.3.1, §4.3.2) and the point-cloud stages after it.
//!
//! Per B-scan (in parallel): an adaptive threshold from the B-scan's own statistics, a 3×3 median
//! then a 3×3 Gaussian filter of the binary image, the topmost contour by scanning every column
//! top to bottom, contour groups (connected runs of the topmost contour), an ellipse fit per group
//! with the minor-axis filter m_e < m_t and the reflection filter of Eq. 3.1, and the groups'
//! bounding boxes. Then the whole volume: a point cloud (x, y, z, vote), a voxel grid with a fixed
//! origin, Euclidean clustering on a grid of cells the tolerance wide, the needle as the cluster
//! with most votes, the visual tip as the centroid of that cluster in its first B-scan (at the
//! tip end), and the retina as the remaining surface points.
//!
//! A needle-sized arc that opens upward is the mirror ghost of a needle above the range (thesis
//! Fig. 3.1b): counted and left out of the cloud, or, assembled again with [`Ghosts::MirroredBack`]
//! where the range shows too little of the needle, mirrored back to where the needle is.
//!
//! Speed: the binary image and its filters are never materialised. Each column is searched for
//! its first raw above-threshold voxel with a vectorisable chunked scan, and the filtered binary
//! is evaluated only around such candidates, so a column costs about one read of the voxels above
//! the first surface.

mod cloud;
mod contour;
mod groups;
mod split;
mod stats;
#[cfg(test)]
mod tests;

pub use cloud::{cluster_from_votes, voxel_grid};
pub use contour::{topmost_columns, topmost_contour};
pub use split::RetinaSplit;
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
    /// The clustering tolerance on a volume whose B-scans are `bscan_spacing` apart: t, or 1.6
    /// spacings where that is more, so that a needle's sections in neighbouring B-scans chain.
    pub fn clustering_tolerance(&self, bscan_spacing: f64) -> f64 {
        self.cluster_tolerance.max(1.6 * bscan_spacing)
    }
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
    /// Whether the box is a mirror ghost mirrored back above the range (its top is above zero
    /// delay), not a section seen directly.
    pub fn is_mirrored(&self) -> bool {
        self.z_top < 0.0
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
/// [`bscan_stats`], computed once for the quality gates too). Mirror ghosts are counted and
/// dropped.
pub fn segment(volume: &Volume, stats: &[BscanStats], opts: &SegmentationOptions) -> Segmentation {
    segment_bscans(volume, stats, opts).assemble(volume, opts, Ghosts::Dropped)
}

/// What to do with the mirror ghosts of a needle whose shaft is above the imaging range.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ghosts {
    /// Counted, and left out of the cloud: the needle in range is seen directly.
    Dropped,
    /// Mirrored back above the range and voted as the needle's shaft: for a needle of which the
    /// range shows the bevel face alone, the ghost is the only view of the shaft, and so of its
    /// axis.
    MirroredBack,
}

/// Every B-scan's contour groups, before the volume's cloud is assembled from them.
pub struct BscanSegments<'a> {
    results: Vec<BscanResult>,
    stats: &'a [BscanStats],
}

/// The contour groups of every B-scan, in parallel.
pub fn segment_bscans<'a>(volume: &Volume, stats: &'a [BscanStats], opts: &SegmentationOptions) -> BscanSegments<'a> {
    let [_, ny, _] = volume.dims;
    let results = (0..ny).into_par_iter().map(|y| segment_bscan(volume, y, stats[y], opts)).collect();
    BscanSegments { results, stats }
}

impl BscanSegments<'_> {
    /// The volume's cloud, its clusters, the needle and its visual tip, with the mirror ghosts
    /// as `ghosts` says.
    pub fn assemble(&self, volume: &Volume, opts: &SegmentationOptions, ghosts: Ghosts) -> Segmentation {
        let mirrored = ghosts == Ghosts::MirroredBack;
        let count = |r: &BscanResult| r.points.len() + if mirrored { r.ghost_points.len() } else { 0 };
        let mut raw = Vec::with_capacity(self.results.iter().map(count).sum());
        let mut boxes = Vec::new();
        let mirror_ghosts = self.results.iter().map(|r| r.mirror_ghosts).sum();
        for r in &self.results {
            let offset = raw.len();
            if mirrored && !r.ghost_flank.is_empty() {
                // The flank's points, mirrored among the ghost points, leave the direct ones.
                let flank = &r.ghost_flank;
                raw.extend(r.points.iter().enumerate().filter(|(i, _)| flank.binary_search(&(*i as u32)).is_err()).map(|(_, p)| *p));
                let kept_before = |i: usize| i - flank.partition_point(|&f| (f as usize) < i);
                boxes.extend(r.boxes.iter().map(|b| BoundingBox { first_point: kept_before(b.first_point) + offset, ..b.clone() }));
            } else {
                raw.extend_from_slice(&r.points);
                boxes.extend(r.boxes.iter().map(|b| BoundingBox { first_point: b.first_point + offset, ..b.clone() }));
            }
            if mirrored {
                let offset = raw.len();
                raw.extend_from_slice(&r.ghost_points);
                boxes.extend(r.ghost_boxes.iter().map(|b| BoundingBox { first_point: b.first_point + offset, ..b.clone() }));
            }
        }
        assemble_cloud(volume, raw, boxes, mirror_ghosts, self.stats, opts, mirrored)
    }
}

/// Clustering and the needle from a volume's raw points and voted boxes (`ghosts_mirrored`: with
/// the mirror ghosts mirrored back among them).
fn assemble_cloud(
    volume: &Volume,
    mut raw: Vec<SurfacePoint>,
    boxes: Vec<BoundingBox>,
    mirror_ghosts: usize,
    stats: &[BscanStats],
    opts: &SegmentationOptions,
    ghosts_mirrored: bool,
) -> Segmentation {
    let ny = volume.dims[1];
    // Mirrored ghosts that do not join the needle (another needle's, or the retina's upturned
    // arcs taken for ghosts) are left out: nothing of the retina lies above zero delay.
    let is_retina = |p: &SurfacePoint| !ghosts_mirrored || p.position.z >= 0.0;
    if let Some(d) = &volume.meta.distortion {
        for p in &mut raw {
            p.position = distortion::correct(d, &p.position);
        }
    }
    let (voxels, voxel_of) = voxel_grid(&raw, opts.leaf);
    let tolerance = opts.clustering_tolerance(volume.voxel_size[1]);
    let (label, votes) = cluster_from_votes(&voxels, tolerance);
    let voted_boxes = boxes.len();
    let mut seg = Segmentation { voted_boxes, mirror_ghosts, stats: stats.to_vec(), ..Default::default() };
    let Some((needle_id, &needle_votes)) = votes.iter().enumerate().max_by_key(|(i, v)| (**v, usize::MAX - *i)) else {
        seg.retina = voxels.into_iter().filter(is_retina).collect();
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
        } else if is_retina(p) {
            seg.retina.push(*p);
        }
    }
    seg.boxes = boxes.into_iter().filter(|b| label[voxel_of[b.first_point] as usize] == needle_id).collect();
    seg.locate_visual_tip(ny);
    seg
}

impl Segmentation {
    /// Visual tip: centroid of the needle cluster in its first B-scan at the tip end. The tip end
    /// is the end of the cluster that does not touch the edge of the scan (the needle enters the
    /// field from outside); if undecidable, the lowest B-scan as in the thesis.
    fn locate_visual_tip(&mut self, ny: usize) {
        let (bmin, bmax) = self.needle.iter().fold((u32::MAX, 0), |a, p| (a.0.min(p.bscan), a.1.max(p.bscan)));
        let low_touches = bmin == 0;
        let high_touches = bmax as usize + 1 >= ny;
        self.tip_at_low_y = !low_touches || high_touches;
        let tip_bscan = if self.tip_at_low_y { bmin } else { bmax };
        let slice: Vec<&SurfacePoint> = self.needle.iter().filter(|p| p.bscan == tip_bscan).collect();
        if !slice.is_empty() {
            self.visual_tip = Some(slice.iter().fold(Vector3::zeros(), |a, p| a + p.position) / slice.len() as f64);
            self.tip_bscan = Some(tip_bscan as usize);
        }
    }

    /// Grow the needle along `axis` past its tip end through the surface points inside its tube
    /// (at most `radius` from the axis), then place the visual tip again. For a needle seen above
    /// the range only as its mirror ghost, the ghost mirrored back and the part the range shows
    /// directly (the bevel face) need not touch: where the tube crosses zero delay its section's
    /// top is above the range and its steep flanks unseen, over an axial length of the tube's
    /// vertical thickness 2r / √(1 − n_z²) over its slope |n_z|. So the tube's point groups
    /// (chained within `tolerance`) that begin within that length plus `tolerance` ahead of the
    /// tip end and reach up to within that thickness of zero delay join. A surface outside the
    /// tube is never reached, nor one inside it deeper or farther ahead (the retina where the
    /// axis meets it).
    pub fn extend_along_axis(&mut self, axis: &crate::geometry::Line3, radius: f64, tolerance: f64, ny: usize) {
        let Some(visual_tip) = self.visual_tip else { return };
        let n = axis.direction;
        let along = |p: &Vector3<f64>| (p - axis.point).dot(&n);
        // `ahead`: +1 when the tip end lies toward +n from the needle's body.
        let t_tip = along(&visual_tip);
        let mean_t = self.needle.iter().map(|p| along(&p.position)).sum::<f64>() / self.needle.len().max(1) as f64;
        let ahead = if t_tip >= mean_t { 1.0 } else { -1.0 };
        let nz = n.z.abs().clamp(0.1, 0.995);
        let thickness = 2.0 * radius / (1.0 - nz * nz).sqrt();
        let gap = thickness / nz + tolerance;
        let (inside, rest): (Vec<SurfacePoint>, Vec<SurfacePoint>) = self.retina.drain(..).partition(|p| {
            let ahead_by = (along(&p.position) - t_tip) * ahead;
            axis.distance(&p.position) <= radius && ahead_by > -tolerance
        });
        self.retina = rest;
        // The tube's point groups: its points chained within `tolerance`, each a seed.
        let seeds: Vec<SurfacePoint> = inside.iter().map(|p| SurfacePoint { vote: true, ..*p }).collect();
        let (group_of, groups) = cluster_from_votes(&seeds, tolerance);
        let mut nearest = vec![f64::INFINITY; groups.len()];
        let mut reaches_zero_delay = vec![false; groups.len()];
        for (p, &g) in inside.iter().zip(&group_of) {
            let g = g as usize;
            nearest[g] = nearest[g].min((along(&p.position) - t_tip) * ahead);
            reaches_zero_delay[g] |= p.position.z <= thickness;
        }
        for (p, &g) in inside.iter().zip(&group_of) {
            if nearest[g as usize] <= gap && reaches_zero_delay[g as usize] {
                self.needle.push(*p);
            } else {
                self.retina.push(*p);
            }
        }
        self.locate_visual_tip(ny);
    }
}
