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
    let mut order: Vec<(u64, u32)> = points.iter().enumerate().map(|(i, p)| (CellKey::of(&p.position, leaf).0, i as u32)).collect();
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

/// A cubic cell of a fixed-origin grid, packed in a key that sorts by y, then x, then z (the
/// B-scans in order): 21 bits per axis, offset so that negative cells sort correctly (±20 m at a
/// 20 µm side).
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct CellKey(u64);

impl CellKey {
    const BITS: u32 = 21;
    const MASK: u64 = (1 << Self::BITS) - 1;

    /// The cell of `p` on the grid of cells `side` wide.
    fn of(p: &Vector3<f64>, side: f64) -> Self {
        let cell = |v: f64| ((v / side).floor() as i64 + (1 << (Self::BITS - 1))).clamp(0, Self::MASK as i64);
        Self::pack([cell(p.y), cell(p.x), cell(p.z)])
    }

    /// The key of cell indices (y, x, z), each in 0..2²¹.
    fn pack(c: [i64; 3]) -> Self {
        Self(((c[0] as u64) << (2 * Self::BITS)) | ((c[1] as u64) << Self::BITS) | c[2] as u64)
    }

    fn unpack(self) -> [i64; 3] {
        [(self.0 >> (2 * Self::BITS)) as i64, ((self.0 >> Self::BITS) & Self::MASK) as i64, (self.0 & Self::MASK) as i64]
    }

    /// The 27 cells around this one (itself included) that lie on the grid, in a fixed order;
    /// None off the grid.
    fn around(self) -> [Option<Self>; 27] {
        let centre = self.unpack();
        std::array::from_fn(|k| {
            let offset = [k as i64 / 9 - 1, (k as i64 / 3) % 3 - 1, k as i64 % 3 - 1];
            let cell = [centre[0] + offset[0], centre[1] + offset[1], centre[2] + offset[2]];
            cell.iter().all(|&c| (0..=Self::MASK as i64).contains(&c)).then(|| Self::pack(cell))
        })
    }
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
    if points.is_empty() || tolerance.is_nan() || tolerance <= 0.0 {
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
    /// (cell, first member, members still in it), sorted by cell.
    cells: Vec<(CellKey, u32, u32)>,
    members: Vec<u32>,
    /// Per point: its cell and its place in `members`.
    cell_of: Vec<u32>,
    slot_of: Vec<u32>,
    /// Per cell, once looked up: the cells around it (`u32::MAX`: none there).
    around: Vec<Option<[u32; 27]>>,
}

impl ReachGrid {
    fn new(points: &[SurfacePoint], side: f64) -> Self {
        let mut order: Vec<(CellKey, u32)> = points.iter().enumerate().map(|(i, p)| (CellKey::of(&p.position, side), i as u32)).collect();
        order.par_sort_unstable();
        let mut cells: Vec<(CellKey, u32, u32)> = Vec::new();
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
        let cells = &self.cells;
        let around =
            self.cells[c].0.around().map(|key| key.and_then(|key| cells.binary_search_by_key(&key, |cell| cell.0).ok()).map_or(u32::MAX, |i| i as u32));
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
