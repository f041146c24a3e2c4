//! Retinal surface reconstruction and signed tip depth (thesis §5.4.3, Eq. 5.8, 5.9), and the RPE
//! surface (thesis future work 3) so the tip's margin above the RPE is known.
//!
//! Steps: uniform XY sampling of the retina points (one median-depth sample per grid cell),
//! statistical outlier removal (mean distance to the k nearest samples beyond μ + α·σ, as in
//! Rusu et al., thesis ref. 103), natural-neighbour interpolation (Sibson, via `spade`) of the cells left
//! empty by the needle's shadow and by the outliers, then tangent planes from the k = 20 nearest
//! samples (centroid and least principal axis, Hoppe et al., Eq. 5.8). The depth of a point T is
//! Eq. 5.9 — its z-distance to the tangent plane fitted to the k samples nearest to T in the XY
//! projection, evaluated under T — positive below the surface (frame O's z points away from the
//! microscope, into the eye).

use crate::distortion;
use crate::geometry::fit_plane;
use crate::volume::Volume;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Vector3;
use rayon::prelude::*;
use spade::{DelaunayTriangulation, HasPosition, Point2, Triangulation};
use std::num::NonZeroUsize;

/// Tuning of the surface stage (metres).
#[derive(Debug, Clone, PartialEq)]
pub struct SurfaceOptions {
    /// XY sampling cell.
    pub cell: f64,
    /// Statistical outlier removal: k neighbours and α.
    pub outlier_k: usize,
    pub outlier_alpha: f64,
    /// Tangent-plane neighbourhood size (Eq. 5.8: k = 20).
    pub tangent_k: usize,
    /// RPE search window below the ILM.
    pub rpe_min_depth: f64,
    pub rpe_max_depth: f64,
    /// Every n-th A-scan (x) of every B-scan is searched for the RPE.
    pub rpe_column_stride: usize,
    /// XY sampling cell of the RPE surface (smoother than the ILM, so coarser).
    pub rpe_cell: f64,
}

impl Default for SurfaceOptions {
    fn default() -> Self {
        Self {
            cell: 40e-6,
            outlier_k: 8,
            outlier_alpha: 2.5,
            tangent_k: 20,
            rpe_min_depth: 120e-6,
            rpe_max_depth: 500e-6,
            rpe_column_stride: 8,
            rpe_cell: 80e-6,
        }
    }
}

/// A reconstructed surface as samples on a regular XY grid (every cell filled).
pub struct SurfaceGrid {
    pub cell: f64,
    pub nx: usize,
    pub ny: usize,
    /// Cell centres' z (m); NaN only outside the measured points' convex hull.
    pub z: Vec<f64>,
    /// Whether a cell was measured (false: interpolated or empty).
    pub measured: Vec<bool>,
    samples: Vec<[f64; 3]>,
    tree_xy: Option<ImmutableKdTree<f64, 2>>,
}

impl std::fmt::Debug for SurfaceGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SurfaceGrid").field("cell", &self.cell).field("nx", &self.nx).field("ny", &self.ny).field("coverage", &self.coverage()).finish()
    }
}

#[derive(Clone, Copy)]
struct Sample {
    pos: Point2<f64>,
    z: f64,
}

impl HasPosition for Sample {
    type Scalar = f64;
    fn position(&self) -> Point2<f64> {
        self.pos
    }
}

impl SurfaceGrid {
    /// Reconstruct from surface points (frame O, m) over a field `extent` = (x, y) size.
    /// Uniform XY sampling only (per cell the median z of its points; NaN where empty): a
    /// quick look-up of the surface depth, e.g. to place the RPE search window while the full
    /// reconstruction runs.
    pub fn sampled(points: &[Vector3<f64>], extent: [f64; 2], opts: &SurfaceOptions) -> Self {
        let (nx, ny, samples, cell_of) = sample_cells(points, extent, opts.cell);
        let mut z = vec![f64::NAN; nx * ny];
        let mut measured = vec![false; nx * ny];
        for (s, &c) in samples.iter().zip(&cell_of) {
            z[c] = s[2];
            measured[c] = true;
        }
        Self { cell: opts.cell, nx, ny, z, measured, samples, tree_xy: None }
    }

    /// Reconstruct from surface points (frame O, m) over a field `extent` = (x, y) size.
    pub fn reconstruct(points: &[Vector3<f64>], extent: [f64; 2], opts: &SurfaceOptions) -> Self {
        let (nx, ny, samples, cell_of) = sample_cells(points, extent, opts.cell);
        let grid = CellSamples::new(nx, ny, opts.cell, samples, cell_of);
        let keep = statistical_inliers(&grid, opts.outlier_k, opts.outlier_alpha);
        let CellSamples { samples, cell_of, .. } = grid;
        let mut z = vec![f64::NAN; nx * ny];
        let mut measured = vec![false; nx * ny];
        let mut kept = Vec::new();
        for ((s, &c), &k) in samples.iter().zip(&cell_of).zip(&keep) {
            if k {
                z[c] = s[2];
                measured[c] = true;
                kept.push(*s);
            }
        }
        // Natural-neighbour filling of the gaps (needle shadow, outliers).
        if kept.len() >= 3 {
            let verts: Vec<Sample> = kept.iter().map(|s| Sample { pos: Point2::new(s[0], s[1]), z: s[2] }).collect();
            if let Ok(tri) = DelaunayTriangulation::<Sample>::bulk_load(verts) {
                let nn = tri.natural_neighbor();
                for i in 0..nx * ny {
                    if !measured[i] {
                        let p = Point2::new(((i % nx) as f64 + 0.5) * opts.cell, ((i / nx) as f64 + 0.5) * opts.cell);
                        if let Some(v) = nn.interpolate(|v| v.data().z, p) {
                            z[i] = v;
                        }
                    }
                }
            }
        }
        let all: Vec<[f64; 3]> =
            (0..nx * ny).filter(|&i| z[i].is_finite()).map(|i| [((i % nx) as f64 + 0.5) * opts.cell, ((i / nx) as f64 + 0.5) * opts.cell, z[i]]).collect();
        let xy: Vec<[f64; 2]> = all.iter().map(|s| [s[0], s[1]]).collect();
        let tree_xy = if xy.is_empty() { None } else { ImmutableKdTree::<f64, 2>::new_from_slice(&xy).ok() };
        Self { cell: opts.cell, nx, ny, z, measured, samples: all, tree_xy }
    }

    /// Fraction of cells measured (not interpolated).
    pub fn coverage(&self) -> f64 {
        self.measured.iter().filter(|m| **m).count() as f64 / self.measured.len().max(1) as f64
    }

    /// Tangent plane from the k samples nearest to (x, y) in the XY projection (Eq. 5.8), as
    /// (centroid o_i, unit normal n_i with n_z > 0).
    pub fn tangent_plane(&self, x: f64, y: f64, k: usize) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let tree = self.tree_xy.as_ref()?;
        let k = NonZeroUsize::new(k.max(3))?;
        let nn = tree.query(&[x, y]).nearest_n::<SquaredEuclidean<f64>>(k).execute();
        let pts: Vec<Vector3<f64>> = nn
            .iter()
            .map(|n| {
                let s = self.samples[n.item as usize];
                Vector3::new(s[0], s[1], s[2])
            })
            .collect();
        let plane = fit_plane(&pts)?;
        let centroid = pts.iter().fold(Vector3::zeros(), |a, p| a + p) / pts.len() as f64;
        let normal = if plane.normal.z < 0.0 { -plane.normal } else { plane.normal };
        if normal.z < 0.2 {
            return None;
        }
        Some((centroid, normal))
    }

    /// Surface z under (x, y): the tangent plane of Eq. 5.8 evaluated at (x, y).
    pub fn z_at(&self, x: f64, y: f64, k: usize) -> Option<f64> {
        self.tangent_height(x, y, k).map(|height| height(x, y))
    }

    /// The tangent plane at (x, y) ([`Self::tangent_plane`]) as a height: its z at any (x′, y′),
    /// for points near (x, y) that should be compared with the surface where they lie.
    pub fn tangent_height(&self, x: f64, y: f64, k: usize) -> Option<impl Fn(f64, f64) -> f64> {
        let (o, n) = self.tangent_plane(x, y, k)?;
        Some(move |x: f64, y: f64| o.z - (n.x * (x - o.x) + n.y * (y - o.y)) / n.z)
    }

    /// Signed depth of `p` below the surface along z (Eq. 5.9): positive under it.
    pub fn depth_of(&self, p: &Vector3<f64>, k: usize) -> Option<f64> {
        self.z_at(p.x, p.y, k).map(|z| p.z - z)
    }
}

/// Uniform XY sampling: grid size and, per non-empty cell, (cell centre x, y, median z) and the
/// cell index.
#[allow(clippy::type_complexity)]
fn sample_cells(points: &[Vector3<f64>], extent: [f64; 2], cell: f64) -> (usize, usize, Vec<[f64; 3]>, Vec<usize>) {
    let nx = ((extent[0] / cell).ceil() as usize).max(1);
    let ny = ((extent[1] / cell).ceil() as usize).max(1);
    let mut keyed: Vec<(usize, f64)> = points
        .iter()
        .filter_map(|p| {
            let (ix, iy) = ((p.x / cell).floor(), (p.y / cell).floor());
            (ix >= 0.0 && iy >= 0.0 && (ix as usize) < nx && (iy as usize) < ny && p.z.is_finite()).then(|| (iy as usize * nx + ix as usize, p.z))
        })
        .collect();
    keyed.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let mut samples: Vec<[f64; 3]> = Vec::new();
    let mut cell_of = Vec::new();
    let mut i = 0;
    while i < keyed.len() {
        let c = keyed[i].0;
        let mut j = i;
        while j < keyed.len() && keyed[j].0 == c {
            j += 1;
        }
        let (ix, iy) = (c % nx, c / nx);
        samples.push([(ix as f64 + 0.5) * cell, (iy as f64 + 0.5) * cell, keyed[(i + j) / 2].1]);
        cell_of.push(c);
        i = j;
    }
    (nx, ny, samples, cell_of)
}

/// Statistical outlier removal (Rusu et al.): each sample's mean 3-D distance to its k nearest
/// samples; keep those within μ + α·σ of the samples' mean.
fn statistical_inliers(grid: &CellSamples, k: usize, alpha: f64) -> Vec<bool> {
    let samples = &grid.samples;
    if samples.len() <= k + 1 {
        return vec![true; samples.len()];
    }
    let mean_d: Vec<f64> = (0..samples.len())
        .into_par_iter()
        .map_init(Vec::new, |nearest, i| {
            grid.nearest_squared_distances(i, k, nearest);
            nearest.iter().map(|d2| d2.sqrt()).sum::<f64>() / k as f64
        })
        .collect();
    let mu = mean_d.iter().sum::<f64>() / mean_d.len() as f64;
    let sigma = (mean_d.iter().map(|d| (d - mu).powi(2)).sum::<f64>() / mean_d.len() as f64).sqrt();
    mean_d.iter().map(|d| *d <= mu + alpha * sigma).collect()
}

/// The uniform XY sampling's samples with, per grid cell, the index of its sample: one sample
/// per cell at the cell's centre, so a sample's nearest neighbours in 3-D are found ring by
/// ring of cells around its own, with no tree.
struct CellSamples {
    nx: usize,
    ny: usize,
    cell: f64,
    samples: Vec<[f64; 3]>,
    /// Per sample its cell, and per cell its sample (`u32::MAX`: empty).
    cell_of: Vec<usize>,
    sample_at: Vec<u32>,
}

impl CellSamples {
    fn new(nx: usize, ny: usize, cell: f64, samples: Vec<[f64; 3]>, cell_of: Vec<usize>) -> Self {
        let mut sample_at = vec![u32::MAX; nx * ny];
        for (i, &c) in cell_of.iter().enumerate() {
            sample_at[c] = i as u32;
        }
        Self { nx, ny, cell, samples, cell_of, sample_at }
    }

    /// The squared 3-D distances (ascending) from sample `i` to its `k` nearest other samples.
    /// A cell r rings out (Chebyshev) has its centre at least r cells away in XY, so the search
    /// stops after the ring where the k-th distance found is under the next ring's XY distance.
    fn nearest_squared_distances(&self, i: usize, k: usize, nearest: &mut Vec<f64>) {
        nearest.clear();
        let s = self.samples[i];
        let (cx, cy) = (self.cell_of[i] % self.nx, self.cell_of[i] / self.nx);
        let consider = |nearest: &mut Vec<f64>, j: u32| {
            if j == u32::MAX || j as usize == i {
                return;
            }
            let o = self.samples[j as usize];
            let d2 = (s[0] - o[0]).powi(2) + (s[1] - o[1]).powi(2) + (s[2] - o[2]).powi(2);
            if nearest.len() == k && d2 >= nearest[k - 1] {
                return;
            }
            let at = nearest.partition_point(|&d| d <= d2);
            if nearest.len() == k {
                nearest.pop();
            }
            nearest.insert(at, d2);
        };
        let max_ring = self.nx.max(self.ny);
        for r in 1..=max_ring {
            let (x0, x1) = (cx as isize - r as isize, cx as isize + r as isize);
            let (y0, y1) = (cy as isize - r as isize, cy as isize + r as isize);
            for y in y0..=y1 {
                if y < 0 || y as usize >= self.ny {
                    continue;
                }
                let row = y as usize * self.nx;
                let step = if y == y0 || y == y1 { 1 } else { (x1 - x0) as usize };
                for x in (x0..=x1).step_by(step.max(1)) {
                    if x >= 0 && (x as usize) < self.nx {
                        consider(nearest, self.sample_at[row + x as usize]);
                    }
                }
            }
            let next_ring = (r + 1) as f64 * self.cell * (1.0 - 1e-9);
            if nearest.len() == k && nearest[k - 1] < next_ring * next_ring {
                break;
            }
        }
    }
}

/// RPE points: in every `stride`-th A-scan of every B-scan, the brightest band (5-voxel box
/// average) between `rpe_min_depth` and `rpe_max_depth` below the ILM, its top edge at half
/// height between the peak and the darkest level just above it. `ilm` gives the ILM z (m) at a
/// raw (x, y). Only bands brighter than `min_level` count (none in the needle's shadow).
pub fn rpe_points(volume: &Volume, ilm: &SurfaceGrid, opts: &SurfaceOptions, min_level: f64) -> Vec<Vector3<f64>> {
    let [nx, ny, nz] = volume.dims;
    let [sx, sy, sz] = volume.voxel_size;
    let stride = opts.rpe_column_stride.max(1);
    let per_bscan: Vec<Vec<Vector3<f64>>> = (0..ny)
        .into_par_iter()
        .map(|y| {
            let mut out = Vec::new();
            let mut smooth: Vec<f64> = Vec::with_capacity(nz);
            {
                for x in (0..nx).step_by(stride) {
                    let (px, py) = (x as f64 * sx, y as f64 * sy);
                    let ci = ((px / ilm.cell) as usize).min(ilm.nx - 1) + ((py / ilm.cell) as usize).min(ilm.ny - 1) * ilm.nx;
                    let Some(z_ilm) = ilm.z.get(ci).copied().filter(|z| z.is_finite()) else {
                        continue;
                    };
                    let lo = ((z_ilm + opts.rpe_min_depth) / sz).max(2.0) as usize;
                    let hi = (((z_ilm + opts.rpe_max_depth) / sz) as usize).min(nz.saturating_sub(3));
                    if lo >= hi {
                        continue;
                    }
                    let col = &volume.data[volume.index(x, y, 0)..volume.index(x, y, 0) + nz];
                    // 5-voxel box average by a running sum over [lo − 2, hi + 2).
                    smooth.clear();
                    let mut sum: u32 = col[lo - 2..lo + 3].iter().map(|&v| v as u32).sum();
                    smooth.push(sum as f64 / 5.0);
                    for k in lo + 1..hi {
                        sum = sum + col[k + 2] as u32 - col[k - 3] as u32;
                        smooth.push(sum as f64 / 5.0);
                    }
                    let (mut best_i, mut best_v) = (0usize, f64::MIN);
                    for (i, &v) in smooth.iter().enumerate() {
                        if v > best_v {
                            best_v = v;
                            best_i = i;
                        }
                    }
                    if best_v < min_level {
                        continue;
                    }
                    let reach = (30e-6 / sz) as usize;
                    let above = smooth[best_i.saturating_sub(reach)..best_i].iter().copied().fold(best_v, f64::min);
                    let half = 0.5 * (best_v + above);
                    let mut i = best_i;
                    while i > 0 && smooth[i - 1] >= half {
                        i -= 1;
                    }
                    if i == 0 {
                        continue;
                    }
                    let (a, b) = (smooth[i - 1], smooth[i]);
                    let frac = if b > a { ((half - a) / (b - a)).clamp(0.0, 1.0) } else { 0.5 };
                    let k = lo + i;
                    // The box average spreads an edge by ±2 voxels symmetrically; the half-height
                    // crossing of the averaged profile stays at the edge.
                    let zr = (k as f64 - 1.0 + frac) * sz;
                    let raw = Vector3::new(px, py, zr);
                    out.push(match &volume.meta.distortion {
                        Some(d) => distortion::correct(d, &raw),
                        None => raw,
                    });
                }
            }
            out
        })
        .collect();
    per_bscan.into_iter().flatten().collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::segmentation::{bscan_stats, segment, SegmentationOptions};
    use crate::synthetic::Scene;

    /// On sampled grids with empty cells and outliers in z, the ring-by-ring search finds the
    /// same k nearest distances as a kd-tree over the samples.
    #[test]
    fn the_ring_search_finds_the_kd_trees_nearest_samples() {
        let mut rng = crate::geometry::SplitMix64::new(7);
        for (nx, ny, fill, k) in [(20, 15, 0.9, 8), (12, 30, 0.5, 8), (9, 9, 0.2, 3), (40, 3, 0.7, 20)] {
            let cell = 40e-6;
            let draws: Vec<(u64, u64)> = (0..nx * ny).map(|_| (rng.next_u64() % 1000, rng.next_u64() % 20)).collect();
            let points: Vec<Vector3<f64>> = (0..nx * ny)
                .filter(|&c| draws[c].0 as f64 / 1000.0 < fill)
                .map(|c| {
                    let outlier = draws[c].1 == 0;
                    let z = 1e-3 + 30e-6 * ((c % nx) as f64 * 0.3).sin() + if outlier { 300e-6 } else { 0.0 };
                    Vector3::new(((c % nx) as f64 + 0.3) * cell, ((c / nx) as f64 + 0.6) * cell, z)
                })
                .collect();
            let (gx, gy, samples, cell_of) = sample_cells(&points, [nx as f64 * cell, ny as f64 * cell], cell);
            let grid = CellSamples::new(gx, gy, cell, samples.clone(), cell_of);
            if samples.len() <= k {
                continue;
            }
            let tree = ImmutableKdTree::<f64, 3>::new_from_slice(&samples).unwrap();
            let mut nearest = Vec::new();
            for (i, s) in samples.iter().enumerate() {
                grid.nearest_squared_distances(i, k, &mut nearest);
                let expected: Vec<f64> =
                    tree.query(s).nearest_n::<SquaredEuclidean<f64>>(NonZeroUsize::new(k + 1).unwrap()).execute().iter().skip(1).map(|n| n.distance).collect();
                assert_eq!(nearest.len(), k);
                for (a, b) in nearest.iter().zip(&expected) {
                    assert!((a - b).abs() <= 1e-12 * b.max(1e-18), "grid {nx}×{ny}, sample {i}: {nearest:?} vs {expected:?}");
                }
            }
        }
    }

    #[test]
    fn ilm_and_rpe_recovered_under_the_needle_shadow() {
        let scene = Scene::needle_above_retina([512, 96, 512], 8);
        let (volume, truth) = scene.render();
        let truth = truth.unwrap();
        let opts = SegmentationOptions::for_needle(0.31e-3, 0.31e-3);
        let stats: Vec<_> = (0..96).map(|y| bscan_stats(volume.bscan(y), 512, &opts)).collect();
        let seg = segment(&volume, &stats, &opts);
        let pts: Vec<_> = seg.retina.iter().map(|p| p.position).collect();
        let sopts = SurfaceOptions::default();
        let grid = SurfaceGrid::reconstruct(&pts, [3e-3, 3e-3], &sopts);
        assert!(grid.coverage() > 0.8, "{}", grid.coverage());
        // The tip's (x, y) is in the shadow: the ILM there is interpolated.
        let z = grid.z_at(truth.tip.x, truth.tip.y, 20).unwrap();
        let err = z - truth.ilm_z_at_tip;
        assert!(err.abs() < 5e-6, "ILM error {} µm", err * 1e6);
        let depth = grid.depth_of(&truth.tip, 20).unwrap();
        assert!((depth - truth.depth).abs() < 5e-6);
        // Worst ILM error over the field.
        let mut worst: f64 = 0.0;
        for i in 1..14 {
            for j in 1..14 {
                let (x, y) = (i as f64 * 0.2e-3, j as f64 * 0.2e-3);
                worst = worst.max((grid.z_at(x, y, 20).unwrap() - scene.ilm_z(x, y).unwrap()).abs());
            }
        }
        assert!(worst < 8e-6, "worst ILM error {} µm", worst * 1e6);
        let rpe = rpe_points(&volume, &grid, &sopts, 100.0);
        let rgrid = SurfaceGrid::reconstruct(&rpe, [3e-3, 3e-3], &sopts);
        let rz = rgrid.z_at(truth.tip.x, truth.tip.y, 20).unwrap();
        let margin = rz - truth.tip.z;
        assert!((margin - truth.rpe_margin).abs() < 8e-6, "RPE margin {} vs {} µm", margin * 1e6, truth.rpe_margin * 1e6);
    }
}
