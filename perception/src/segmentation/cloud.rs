//! The volume's point cloud after the B-scans: the fixed-origin voxel grid and the Euclidean
//! clustering grown from the voted points (Eq. 4.2).

use super::SurfacePoint;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Vector3;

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
