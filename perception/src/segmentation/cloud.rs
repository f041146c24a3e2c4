//! The volume's point cloud after the B-scans: the fixed-origin voxel grid and the Euclidean
//! clustering grown from the voted points (Eq. 4.2).

use super::SurfacePoint;
use nalgebra::Vector3;
use rayon::slice::ParallelSliceMut;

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
    order.par_sort_unstable();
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

/// Euclidean cluster extraction (Eq. 4.2), grown only from voted points: a cluster without votes
/// can never be the needle, so the (large) retina is not traversed unless it is connected to the
/// needle. Returns per point its cluster id (u32::MAX: not reached) and the clusters' vote
/// counts.
///
/// The neighbours within `tolerance` come from a grid of cubic cells of that side: every point
/// within reach lies in the 27 cells around a point's own. A point leaves its cell once reached,
/// so the cells a cluster grows through empty as it grows, and a joined needle and retina (the
/// whole surface reached) costs one pass over the points rather than a tree query per point.
pub fn cluster_from_votes(points: &[SurfacePoint], tolerance: f64) -> (Vec<u32>, Vec<usize>) {
    let mut label = vec![u32::MAX; points.len()];
    let mut votes = Vec::new();
    if points.is_empty() || !(tolerance > 0.0) {
        return (label, votes);
    }
    let mut cells = ReachGrid::new(points, tolerance);
    let r2 = tolerance * tolerance;
    let mut stack = Vec::new();
    for seed in 0..points.len() {
        if !points[seed].vote || label[seed] != u32::MAX {
            continue;
        }
        let id = votes.len() as u32;
        let mut count = 0;
        label[seed] = id;
        cells.remove(seed);
        stack.push(seed);
        while let Some(i) = stack.pop() {
            count += points[i].vote as usize;
            cells.take_within(i, r2, points, |j| {
                label[j] = id;
                stack.push(j);
            });
        }
        votes.push(count);
    }
    (label, votes)
}

/// Points binned in cubic cells of side `tolerance`, each cell a run of the point indices still
/// unreached.
struct ReachGrid {
    /// (cell key, first member, members still in it), sorted by key.
    cells: Vec<(u64, u32, u32)>,
    members: Vec<u32>,
    /// Per point: its cell and its place in `members`.
    cell_of: Vec<u32>,
    slot_of: Vec<u32>,
    /// Per cell, once looked up: the cells around it (`u32::MAX`: none there).
    around: Vec<Option<[u32; 27]>>,
}

impl ReachGrid {
    /// The cell of coordinate v, 21 bits per axis (offset so negative cells sort correctly).
    fn cell(side: f64, v: f64) -> i64 {
        ((v / side).floor() as i64 + (1 << 20)).clamp(0, (1 << 21) - 1)
    }

    fn key(c: [i64; 3]) -> u64 {
        ((c[0] as u64) << 42) | ((c[1] as u64) << 21) | c[2] as u64
    }

    fn new(points: &[SurfacePoint], side: f64) -> Self {
        let cell3 = |p: &Vector3<f64>| [Self::cell(side, p.x), Self::cell(side, p.y), Self::cell(side, p.z)];
        let mut order: Vec<(u64, u32)> = points.iter().enumerate().map(|(i, p)| (Self::key(cell3(&p.position)), i as u32)).collect();
        order.par_sort_unstable();
        let mut cells: Vec<(u64, u32, u32)> = Vec::new();
        let mut cell_of = vec![0u32; points.len()];
        let mut slot_of = vec![0u32; points.len()];
        let members: Vec<u32> = order.iter().map(|&(_, i)| i).collect();
        for (slot, &(key, i)) in order.iter().enumerate() {
            match cells.last_mut() {
                Some(last) if last.0 == key => last.2 += 1,
                _ => cells.push((key, slot as u32, 1)),
            }
            cell_of[i as usize] = (cells.len() - 1) as u32;
            slot_of[i as usize] = slot as u32;
        }
        let around = vec![None; cells.len()];
        Self { cells, members, cell_of, slot_of, around }
    }

    /// Take point i out of its cell (swapped with the cell's last member still in it).
    fn remove(&mut self, i: usize) {
        let cell = &mut self.cells[self.cell_of[i] as usize];
        let last = (cell.1 + cell.2 - 1) as usize;
        let slot = self.slot_of[i] as usize;
        let moved = self.members[last];
        self.members.swap(slot, last);
        self.slot_of[moved as usize] = slot as u32;
        self.slot_of[i] = last as u32;
        cell.2 -= 1;
    }

    /// The 27 cells around cell `c` (itself included), looked up once.
    fn cells_around(&mut self, c: usize) -> [u32; 27] {
        if let Some(around) = self.around[c] {
            return around;
        }
        let key = self.cells[c].0;
        let centre = [(key >> 42) as i64, ((key >> 21) & ((1 << 21) - 1)) as i64, (key & ((1 << 21) - 1)) as i64];
        let mut around = [u32::MAX; 27];
        let mut k = 0;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let cell = [centre[0] + dx, centre[1] + dy, centre[2] + dz];
                    if cell.iter().all(|&c| (0..1 << 21).contains(&c)) {
                        if let Ok(found) = self.cells.binary_search_by_key(&Self::key(cell), |cell| cell.0) {
                            around[k] = found as u32;
                        }
                    }
                    k += 1;
                }
            }
        }
        self.around[c] = Some(around);
        around
    }

    /// Take out every point still in the grid within squared distance `r2` of point `i`, calling
    /// `reached` on each.
    fn take_within(&mut self, i: usize, r2: f64, points: &[SurfacePoint], mut reached: impl FnMut(usize)) {
        let p = points[i].position;
        for c in self.cells_around(self.cell_of[i] as usize) {
            if c == u32::MAX {
                continue;
            }
            let c = c as usize;
            let mut k = 0;
            while k < self.cells[c].2 {
                let j = self.members[(self.cells[c].1 + k) as usize] as usize;
                let q = points[j].position;
                let (ex, ey, ez) = (p.x - q.x, p.y - q.y, p.z - q.z);
                if ex * ex + ey * ey + ez * ez <= r2 {
                    self.remove(j);
                    reached(j);
                } else {
                    k += 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The clustering by definition: components of the graph whose edges join points within the
    /// tolerance, grown from the voted points in index order.
    fn clusters_by_definition(points: &[SurfacePoint], tolerance: f64) -> (Vec<u32>, Vec<usize>) {
        let mut label = vec![u32::MAX; points.len()];
        let mut votes = Vec::new();
        for seed in 0..points.len() {
            if !points[seed].vote || label[seed] != u32::MAX {
                continue;
            }
            let id = votes.len() as u32;
            label[seed] = id;
            let (mut stack, mut count) = (vec![seed], 0);
            while let Some(i) = stack.pop() {
                count += points[i].vote as usize;
                for j in 0..points.len() {
                    if label[j] == u32::MAX && (points[i].position - points[j].position).norm_squared() <= tolerance * tolerance {
                        label[j] = id;
                        stack.push(j);
                    }
                }
            }
            votes.push(count);
        }
        (label, votes)
    }

    /// On random clouds of every density (negative coordinates included), the grid's clusters are
    /// the definition's: the same label for every point and the same votes.
    #[test]
    fn the_grid_clustering_is_the_clustering_by_definition() {
        let mut rng = crate::geometry::SplitMix64::new(17);
        let mut uniform = |scale: f64| (rng.next_u64() % 1_000_000) as f64 / 1e6 * scale;
        for (n, extent, tolerance, vote_share) in [(300, 1e-3, 50e-6, 0.1), (600, 0.5e-3, 30e-6, 0.02), (200, 2e-3, 120e-6, 0.5), (400, 0.3e-3, 60e-6, 0.0)] {
            let points: Vec<SurfacePoint> = (0..n)
                .map(|i| SurfacePoint {
                    position: Vector3::new(uniform(extent) - 0.5 * extent, uniform(extent), uniform(0.3 * extent) - 0.1 * extent),
                    vote: uniform(1.0) < vote_share,
                    bscan: i as u32,
                })
                .collect();
            let (label, votes) = cluster_from_votes(&points, tolerance);
            assert_eq!((label, votes), clusters_by_definition(&points, tolerance), "{n} points over {extent} m, tolerance {tolerance} m");
        }
    }
}
