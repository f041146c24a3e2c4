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

use crate::distortion;
use crate::geometry::{fit_ellipse, Ellipse};
use crate::volume::Volume;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Vector3;
use rayon::prelude::*;

/// Tuning of the segmentation. Lengths in metres.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentationOptions {
    /// Threshold = background level + max(k·σ_background, `min_contrast`).
    pub threshold_k: f64,
    pub min_contrast: f64,
    /// Contrast above background that counts as structure (for the blank-volume gate).
    pub structure_contrast: f64,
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
            threshold_k: 5.0,
            min_contrast: 40.0,
            structure_contrast: 60.0,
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

/// Per-B-scan statistics used for the threshold (and the noise gate).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BscanStats {
    pub background: f64,
    pub sigma: f64,
    pub threshold: u8,
    /// Noise σ estimated in the vitreous (grey levels).
    pub noise: f64,
    /// Fractions of the sampled voxels at ≥ 250, and brighter than background + structure contrast.
    pub saturated: f64,
    pub structure: f64,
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
    pub visual_tip: Option<Vector3<f64>>,
    /// B-scan of the visual tip, and whether the tip end is at the low-y end of the cluster.
    pub tip_bscan: Option<usize>,
    pub tip_at_low_y: bool,
    pub needle_votes: usize,
    /// The needle's cluster was joined to the retina's (contact or in tissue).
    pub merged_with_retina: bool,
    pub stats: Vec<BscanStats>,
}

/// Threshold statistics of one B-scan from a subsample (every 16th A-scan): background level and
/// spread from the low quantiles (the vitreous and the needle's shadow dominate them).
pub fn bscan_stats(bscan: &[u8], nz: usize, opts: &SegmentationOptions) -> BscanStats {
    let mut hist = [0u32; 256];
    let nx = bscan.len() / nz.max(1);
    for x in (0..nx).step_by(16) {
        for &v in &bscan[x * nz..(x + 1) * nz] {
            hist[v as usize] += 1;
        }
    }
    let total: u32 = hist.iter().sum();
    let quantile = |q: f64| -> f64 {
        let target = (q * total as f64) as u32;
        let mut acc = 0u32;
        for (v, &c) in hist.iter().enumerate() {
            acc += c;
            if acc > target {
                return v as f64;
            }
        }
        255.0
    };
    let (p5, p25) = (quantile(0.05), quantile(0.25));
    let sigma = ((p25 - p5) / 0.971).max(1.0);
    let background = p25 + 0.674 * sigma;
    let threshold = (background + (opts.threshold_k * sigma).max(opts.min_contrast)).clamp(1.0, 255.0) as u8;
    // Noise level from the top rows (vitreous): median |Δ| of neighbouring voxels along z; for
    // Gaussian noise median|Δ| = 0.954 σ. Unlike the low quantiles it is not hidden by the
    // clipping at 0 of a dark background.
    let rows = (nz / 10).max(4).min(nz);
    let mut diff_hist = [0u32; 256];
    for x in (0..nx).step_by(16) {
        let col = &bscan[x * nz..x * nz + rows];
        for w in col.windows(2) {
            diff_hist[w[0].abs_diff(w[1]) as usize] += 1;
        }
    }
    let total_d: u32 = diff_hist.iter().sum();
    let mut acc = 0;
    let mut median_diff = 0.0;
    for (v, &c) in diff_hist.iter().enumerate() {
        acc += c;
        if acc * 2 > total_d {
            median_diff = v as f64;
            break;
        }
    }
    let saturated = hist[250..].iter().sum::<u32>() as f64 / total.max(1) as f64;
    let level = (background + opts.structure_contrast).min(255.0) as usize;
    let structure = hist[level..].iter().sum::<u32>() as f64 / total.max(1) as f64;
    BscanStats { background, sigma, threshold, noise: median_diff / 0.954, saturated, structure }
}

/// The filtered binary (3×3 median of the binary image, then 3×3 Gaussian 1-2-1 ≥ ½) for
/// column x at rows c−1 … c+3, from one read of the 5 × 9 binary neighbourhood. Returns the
/// first of those rows that is set.
#[inline]
fn first_filtered_near(bscan: &[u8], nx: usize, nz: usize, x: usize, c: usize, t: u8) -> Option<usize> {
    // Binary window: columns x−2..=x+2, rows c−3..=c+5 (clamped at the borders).
    let mut bin = [[0u8; 9]; 5];
    for (i, row) in bin.iter_mut().enumerate() {
        let xx = (x as isize + i as isize - 2).clamp(0, nx as isize - 1) as usize;
        let col = &bscan[xx * nz..(xx + 1) * nz];
        for (j, b) in row.iter_mut().enumerate() {
            let zz = (c as isize + j as isize - 3).clamp(0, nz as isize - 1) as usize;
            *b = (col[zz] >= t) as u8;
        }
    }
    // Median (majority of 9) at columns x−1..=x+1 (i = 1..=3), rows c−2..=c+4 (j = 1..=7).
    let mut med = [[0u8; 9]; 5];
    for i in 1..=3 {
        for j in 1..=7 {
            let mut count = 0;
            for di in 0..3 {
                for dj in 0..3 {
                    count += bin[i + di - 1][j + dj - 1];
                }
            }
            med[i][j] = (count >= 5) as u8;
        }
    }
    const W: [u32; 3] = [1, 2, 1];
    for j in 2..=6 {
        let mut acc = 0;
        for di in 0..3 {
            for dj in 0..3 {
                acc += W[di] * W[dj] * med[1 + di][j + dj - 1] as u32;
            }
        }
        let z = c as isize + j as isize - 3;
        if acc >= 8 && z >= 0 && (z as usize) < nz {
            return Some(z as usize);
        }
    }
    None
}

/// Whether any byte of `word` is ≥ t (SWAR: eight bytes per test, no carries between bytes).
/// For t ≤ 128 a byte b < 128 gets bit 7 from b + (128 − t) iff b ≥ t, and bytes ≥ 128 are
/// caught by their own bit 7; for t > 128 the byte needs bit 7 and its low 7 bits ≥ t − 128.
#[inline]
fn any_byte_at_least(word: u64, t: u8) -> bool {
    const L: u64 = 0x0101_0101_0101_0101;
    const H: u64 = 0x8080_8080_8080_8080;
    if t == 0 {
        return true;
    }
    if t <= 128 {
        ((word & !H).wrapping_add(L * (128 - t as u64)) | word) & H != 0
    } else {
        ((word & !H).wrapping_add(L * (256 - t as u64)) & word & H) != 0
    }
}

/// First index ≥ `from` with value ≥ t, testing 32 bytes at a time as four 64-bit words.
#[inline]
fn first_at_least(col: &[u8], from: usize, t: u8) -> Option<usize> {
    let tail = col.get(from..)?;
    let mut chunks = tail.chunks_exact(32);
    let mut base = from;
    for chunk in &mut chunks {
        let hit = chunk.chunks_exact(8).any(|w| {
            let mut bytes = [0u8; 8];
            bytes.copy_from_slice(w);
            any_byte_at_least(u64::from_le_bytes(bytes), t)
        });
        if hit {
            return chunk.iter().position(|&v| v >= t).map(|k| base + k);
        }
        base += 32;
    }
    chunks.remainder().iter().position(|&v| v >= t).map(|k| base + k)
}

/// Topmost filtered-contour depth (voxels) of column x, searching from depth `from`.
#[inline]
fn topmost_in_column(bscan: &[u8], nx: usize, nz: usize, x: usize, mut from: usize, t: u8) -> Option<u32> {
    let col = &bscan[x * nz..(x + 1) * nz];
    while let Some(c) = first_at_least(col, from, t) {
        if let Some(z) = first_filtered_near(bscan, nx, nz, x, c, t) {
            return Some(z as u32);
        }
        from = c + 1;
    }
    None
}

/// Topmost filtered-contour depth (voxels) of every column of one B-scan, coarse to fine: every
/// `COARSE`-th column is scanned from the top; a column between two coarse ones starts
/// `margin` voxels above the shallower of their surfaces. Any contour group wide enough to be
/// fitted (≥ `COARSE` columns) contains a coarse column, and inside a group neighbouring columns
/// differ by at most the group step, so with `margin` ≥ `COARSE` × step nothing fittable is
/// missed — while the vitreous above the surface (most of the voxels) is read for a quarter of
/// the columns only.
pub fn topmost_contour(bscan: &[u8], nx: usize, nz: usize, t: u8, margin: usize, out: &mut Vec<Option<u32>>) {
    const COARSE: usize = 4;
    out.clear();
    out.resize(nx, None);
    let last = nx.saturating_sub(1);
    for x in (0..nx).step_by(COARSE).chain(std::iter::once(last)) {
        out[x] = topmost_in_column(bscan, nx, nz, x, 0, t);
    }
    for x in 0..nx {
        if x % COARSE == 0 || x == last {
            continue;
        }
        let left = x - x % COARSE;
        let right = (left + COARSE).min(last);
        let start = match (out[left], out[right]) {
            (Some(a), Some(b)) => (a.min(b) as usize).saturating_sub(margin),
            (Some(a), None) | (None, Some(a)) => (a as usize).saturating_sub(margin),
            (None, None) => 0,
        };
        out[x] = topmost_in_column(bscan, nx, nz, x, start, t);
    }
}

/// Topmost filtered-contour depth (voxels) of the columns `x0..=x1` of one B-scan only, each
/// scanned from the top (for a few columns where the full coarse-to-fine pass would be waste).
pub fn topmost_columns(bscan: &[u8], nx: usize, nz: usize, t: u8, x0: usize, x1: usize, out: &mut Vec<Option<u32>>) {
    out.clear();
    out.resize(nx, None);
    for (x, o) in out.iter_mut().enumerate().take(x1.min(nx.saturating_sub(1)) + 1).skip(x0) {
        *o = topmost_in_column(bscan, nx, nz, x, 0, t);
    }
}

/// Result of one B-scan.
struct BscanResult {
    points: Vec<SurfacePoint>,
    boxes: Vec<BoundingBox>,
}

fn segment_bscan(volume: &Volume, y: usize, stats: BscanStats, opts: &SegmentationOptions) -> BscanResult {
    let [nx, _, nz] = volume.dims;
    let [sx, sy, sz] = volume.voxel_size;
    let bscan = volume.bscan(y);
    let mut top = Vec::with_capacity(nx);
    let max_step = (opts.max_contour_step / sz).max(opts.max_contour_slope * sx / sz).max(1.0);
    topmost_contour(bscan, nx, nz, stats.threshold, (4.0 * max_step).ceil() as usize + 4, &mut top);
    let mut points = Vec::with_capacity(nx);
    let mut boxes = Vec::new();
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
    BscanResult { points, boxes }
}

/// Voxel grid with a FIXED origin: a point p falls in voxel floor(p / leaf) per axis (frame O's
/// origin is a voxel corner), so the grid does not move with the data (unlike Open3D's
/// min-bound − leaf/2). Each voxel keeps the centroid of its points, the OR of their votes and the
/// smallest B-scan index. Returns the voxels and, per input point, its voxel index.
pub fn voxel_grid(points: &[SurfacePoint], leaf: f64) -> (Vec<SurfacePoint>, Vec<u32>) {
    // 21 bits per axis (offset so negative cells sort correctly): ±20 m at a 20 µm leaf.
    let key = |p: &Vector3<f64>| -> u64 {
        let cell = |v: f64| (((v / leaf).floor() as i64 + (1 << 20)).clamp(0, (1 << 21) - 1)) as u64;
        (cell(p.y) << 42) | (cell(p.x) << 21) | cell(p.z)
    };
    let mut order: Vec<(u64, u32)> = points.iter().enumerate().map(|(i, p)| (key(&p.position), i as u32)).collect();
    order.sort_unstable();
    let mut voxels = Vec::new();
    let mut voxel_of = vec![0u32; points.len()];
    let mut i = 0;
    while i < order.len() {
        let k = order[i].0;
        let mut sum = Vector3::zeros();
        let mut vote = false;
        let mut bscan = u32::MAX;
        let mut j = i;
        while j < order.len() && order[j].0 == k {
            let p = &points[order[j].1 as usize];
            sum += p.position;
            vote |= p.vote;
            bscan = bscan.min(p.bscan);
            voxel_of[order[j].1 as usize] = voxels.len() as u32;
            j += 1;
        }
        voxels.push(SurfacePoint { position: sum / (j - i) as f64, vote, bscan });
        i = j;
    }
    (voxels, voxel_of)
}

/// Euclidean cluster extraction (Eq. 4.2) on a kd-tree, grown only from voted points: a cluster
/// without votes can never be the needle, so the (large) retina is not traversed unless it is
/// connected to the needle. Returns per point its cluster id (u32::MAX: not reached) and the
/// clusters' vote counts.
pub fn cluster_from_votes(points: &[SurfacePoint], tolerance: f64) -> (Vec<u32>, Vec<usize>) {
    let mut label = vec![u32::MAX; points.len()];
    let mut votes = Vec::new();
    if points.is_empty() {
        return (label, votes);
    }
    let coords: Vec<[f64; 3]> = points.iter().map(|p| [p.position.x, p.position.y, p.position.z]).collect();
    let Ok(tree) = ImmutableKdTree::<f64, 3>::new_from_slice(&coords) else {
        return (label, votes);
    };
    let r2 = tolerance * tolerance;
    let mut stack = Vec::new();
    for seed in 0..points.len() {
        if !points[seed].vote || label[seed] != u32::MAX {
            continue;
        }
        let id = votes.len() as u32;
        let mut count = 0;
        label[seed] = id;
        stack.push(seed);
        while let Some(i) = stack.pop() {
            count += points[i].vote as usize;
            let neighbours = tree.query(&coords[i]).within::<SquaredEuclidean<f64>>(r2).unsorted().execute();
            for n in neighbours {
                let j = n.item as usize;
                if label[j] == u32::MAX {
                    label[j] = id;
                    stack.push(j);
                }
            }
        }
        votes.push(count);
    }
    (label, votes)
}

/// Run segmentation on a volume. `stats` are the per-B-scan threshold statistics (from
/// [`bscan_stats`], computed once for the quality gates too).
pub fn segment(volume: &Volume, stats: &[BscanStats], opts: &SegmentationOptions) -> Segmentation {
    let [_, ny, _] = volume.dims;
    let results: Vec<BscanResult> = (0..ny).into_par_iter().map(|y| segment_bscan(volume, y, stats[y], opts)).collect();
    let mut raw = Vec::with_capacity(results.iter().map(|r| r.points.len()).sum());
    let mut boxes = Vec::new();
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
    let mut seg = Segmentation { voted_boxes, stats: stats.to_vec(), ..Default::default() };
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::Scene;

    fn stats_of(volume: &Volume, opts: &SegmentationOptions) -> Vec<BscanStats> {
        (0..volume.dims[1]).map(|y| bscan_stats(volume.bscan(y), volume.dims[2], opts)).collect()
    }

    #[test]
    fn swar_byte_test_matches_scalar() {
        let mut rng = crate::geometry::SplitMix64::new(3);
        for _ in 0..20_000 {
            let word = rng.next_u64();
            let t = (rng.next_u64() & 0xFF) as u8;
            let scalar = word.to_le_bytes().iter().any(|&b| b >= t);
            assert_eq!(any_byte_at_least(word, t), scalar, "{word:x} {t}");
        }
        let col: Vec<u8> = (0..100).map(|i| if i == 77 { 200 } else { 10 }).collect();
        assert_eq!(first_at_least(&col, 0, 150), Some(77));
        assert_eq!(first_at_least(&col, 78, 150), None);
    }

    #[test]
    fn voxel_grid_origin_is_fixed() {
        let p = |x: f64| SurfacePoint { position: Vector3::new(x, 0.0, 0.0), vote: false, bscan: 0 };
        let (v, of) = voxel_grid(&[p(1e-6), p(19e-6), p(21e-6), p(-1e-6)], 20e-6);
        assert_eq!(v.len(), 3);
        assert_eq!(of[0], of[1]);
        assert_ne!(of[1], of[2]);
        assert_ne!(of[0], of[3]);
    }

    #[test]
    fn segments_needle_and_visual_tip_near_truth() {
        let scene = Scene::needle_above_retina([512, 96, 512], 5);
        let (volume, truth) = scene.render();
        let truth = truth.unwrap();
        let model = &scene.needle.as_ref().unwrap().0;
        let opts = SegmentationOptions::for_needle(model.diameter, model.tip_diameter());
        let seg = segment(&volume, &stats_of(&volume, &opts), &opts);
        assert!(seg.needle_votes > 50, "{}", seg.needle_votes);
        assert!(seg.tip_at_low_y);
        assert!(seg.retina.len() > 5 * seg.needle.len(), "{} {}", seg.retina.len(), seg.needle.len());
        // No retina point in the needle cluster: every needle point is above the ILM by > 50 µm.
        for p in &seg.needle {
            let ilm = scene.ilm_z(p.position.x, p.position.y).unwrap();
            assert!(p.position.z < ilm - 50e-6, "{:?}", p.position);
        }
        let tv = seg.visual_tip.unwrap();
        let err = (tv - truth.tip).norm();
        assert!(err < 250e-6, "visual tip {tv} vs {} ({} µm)", truth.tip, err * 1e6);
    }

    /// A volume of 4 identical B-scans showing one needle-like arc (half ellipse, semi-axes
    /// 150 µm) whose top is `top` (m) below the top of the imaging range.
    fn arc_volume(top: f64) -> Volume {
        let dims = [256, 4, 256];
        let voxel = [5.86e-6, 23e-6, 1.95e-6];
        let meta = crate::volume::VolumeMeta {
            distortion: None,
            scan_range: [256.0 * voxel[0], 4.0 * voxel[1], 256.0 * voxel[2]],
            acquired_at: 0.0,
            acquisition_time: 0.0,
            ground_truth: None,
        };
        let mut v = Volume::zeros(dims, voxel, meta);
        v.data.iter_mut().for_each(|x| *x = 20);
        let (xc, a, b) = (128.0 * voxel[0], 150e-6, 150e-6);
        for y in 0..4 {
            for x in 0..256 {
                let u = (x as f64 * voxel[0] - xc) / a;
                if u.abs() < 0.9 {
                    let z = top + b - b * (1.0 - u * u).sqrt();
                    let k0 = (z / voxel[2]).round() as usize;
                    for k in k0..(k0 + 8).min(256) {
                        let i = v.index(x, y, k);
                        v.data[i] = 230;
                    }
                }
            }
        }
        v
    }

    /// Eq. 3.1: the arc of a needle reaching the top of the imaging range (where the mirror
    /// artefact appears) is not voted; the same arc lower down is. The minor-axis filter
    /// m_e < m_t drops arcs wider than the needle.
    #[test]
    fn reflection_and_minor_axis_filters() {
        let opts = SegmentationOptions::for_needle(0.31e-3, 0.31e-3);
        let mut no_filter = opts.clone();
        no_filter.reflection_margin = -1.0;
        let at_top = arc_volume(0.0);
        assert_eq!(segment(&at_top, &stats_of(&at_top, &opts), &opts).voted_boxes, 0);
        assert_eq!(segment(&at_top, &stats_of(&at_top, &no_filter), &no_filter).voted_boxes, 4);
        let lower = arc_volume(100e-6);
        let seg = segment(&lower, &stats_of(&lower, &opts), &opts);
        assert_eq!(seg.voted_boxes, 4);
        let m_e = 2.0 * seg.boxes[0].ellipse.semi_minor;
        assert!((m_e - 0.3e-3).abs() < 20e-6, "m_e {m_e}");
        let mut narrow = opts.clone();
        narrow.minor_axis_max = 0.2e-3;
        assert_eq!(segment(&lower, &stats_of(&lower, &narrow), &narrow).voted_boxes, 0);
    }

    #[test]
    fn retina_alone_gives_no_votes() {
        let scene = Scene { needle: None, ..Scene::needle_above_retina([512, 32, 512], 9) };
        let (volume, _) = scene.render();
        let opts = SegmentationOptions::for_needle(0.31e-3, 0.31e-3);
        let seg = segment(&volume, &stats_of(&volume, &opts), &opts);
        assert_eq!(seg.needle_votes, 0);
        assert!(seg.visual_tip.is_none());
        assert!(seg.retina.len() > 1000);
    }
}
