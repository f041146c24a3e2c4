//! A needle whose cluster joined the retina's, split from it again where it is clearly above
//! the ILM.
//!
//! A needle tens of µm above the ILM comes within the clustering tolerance of the retina at its
//! tip end, and the two clusters join. The joined cluster keeps only its voted points as the
//! needle, so the bevel's thin sections (never voted: flat or partial arcs) fall to the retina:
//! the visual tip lies up to a bevel length behind the tip, and the needle's points lift the
//! ILM reconstructed under the tip. Here the surface points inside the tube of the needle's
//! axis are measured against the ILM beside the needle in their own B-scan; those clearly above
//! it, chained to the needle, are the needle's again.

use super::{cluster_from_votes, Segmentation, SurfacePoint};
use crate::geometry::Line3;

/// Tuning of [`Segmentation::split_from_retina`] (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetinaSplit {
    /// Radius of the needle's tube about its axis (the needle's radius and the axis' tolerance).
    pub radius: f64,
    /// Height above the ILM beside the needle above which a point is off the ILM.
    pub margin: f64,
    /// Chaining tolerance of the needle's points (the clustering's).
    pub tolerance: f64,
}

/// Per B-scan, the ILM's height beside the needle: the median of the retina points outside the
/// tube on each side of the needle's lateral extent, within `width` of it, joined by a line
/// (one side alone gives a level).
struct IlmBeside {
    left: Option<(f64, f64)>,
    right: Option<(f64, f64)>,
}

impl IlmBeside {
    fn measure(outside: &[[f64; 2]], x_min: f64, x_max: f64, width: f64) -> Self {
        let side = |lo: f64, hi: f64| {
            let (mut xs, mut zs): (Vec<f64>, Vec<f64>) = outside.iter().filter(|p| p[0] >= lo && p[0] <= hi).map(|p| (p[0], p[1])).unzip();
            Some((crate::stats::upper_median_in_place(&mut xs)?, crate::stats::upper_median_in_place(&mut zs)?))
        };
        Self { left: side(x_min - width, x_min), right: side(x_max, x_max + width) }
    }

    /// The ILM's z under lateral position x, where either side was measured.
    fn z_at(&self, x: f64) -> Option<f64> {
        match (self.left, self.right) {
            (Some(l), Some(r)) if r.0 > l.0 => Some(l.1 + (r.1 - l.1) * (x - l.0) / (r.0 - l.0)),
            (Some(s), _) | (_, Some(s)) => Some(s.1),
            (None, None) => None,
        }
    }
}

impl Segmentation {
    /// Split a needle whose cluster joined the retina's (`merged_with_retina`) from it along
    /// `axis` (see the module). The tube's surface points more than `margin` above the ILM beside
    /// the needle, chained within `tolerance` to its voted points, join the needle. The split
    /// holds only where the needle so found stays clear of the ILM: its lowest point more than
    /// twice the margin above it. A needle that touches the retina or enters it continues from
    /// the ILM through every height, so its lowest points lie just over the margin; then the
    /// segmentation stays as it was, joined. Returns whether it split.
    pub fn split_from_retina(&mut self, axis: &Line3, split: &RetinaSplit, ny: usize) -> bool {
        if !self.merged_with_retina || self.needle.is_empty() {
            return false;
        }
        let in_tube = |p: &SurfacePoint| axis.distance(&p.position) <= split.radius;
        let mut needle_of = vec![Vec::new(); ny];
        let mut tube_of = vec![Vec::new(); ny];
        let mut outside_of = vec![Vec::new(); ny];
        for (i, p) in self.needle.iter().enumerate() {
            if let Some(v) = needle_of.get_mut(p.bscan as usize) {
                v.push(i);
            }
        }
        for (i, p) in self.retina.iter().enumerate() {
            let b = p.bscan as usize;
            if b >= ny {
                continue;
            }
            if in_tube(p) {
                tube_of[b].push(i);
            } else {
                outside_of[b].push([p.position.x, p.position.z]);
            }
        }
        // Height above the ILM beside the needle (m; NaN where not measured).
        let mut needle_height = vec![f64::NAN; self.needle.len()];
        let mut tube_height = vec![f64::NAN; self.retina.len()];
        for b in 0..ny {
            let xs = needle_of[b].iter().map(|&i| self.needle[i].position.x).chain(tube_of[b].iter().map(|&i| self.retina[i].position.x));
            let (x_min, x_max) = xs.fold((f64::MAX, f64::MIN), |a, x| (a.0.min(x), a.1.max(x)));
            if x_min > x_max {
                continue;
            }
            let ilm = IlmBeside::measure(&outside_of[b], x_min, x_max, split.radius);
            let height = |p: &SurfacePoint| ilm.z_at(p.position.x).map_or(f64::NAN, |z| z - p.position.z);
            for &i in &needle_of[b] {
                needle_height[i] = height(&self.needle[i]);
            }
            for &i in &tube_of[b] {
                tube_height[i] = height(&self.retina[i]);
            }
        }
        // The needle's voted points and the tube's points off the ILM, chained from the former.
        let off_ilm: Vec<usize> = (0..self.retina.len()).filter(|&i| tube_height[i] > split.margin).collect();
        let chain: Vec<SurfacePoint> = self
            .needle
            .iter()
            .map(|p| SurfacePoint { vote: true, ..*p })
            .chain(off_ilm.iter().map(|&i| SurfacePoint { vote: false, ..self.retina[i] }))
            .collect();
        let (label, _) = cluster_from_votes(&chain, split.tolerance);
        let joined: Vec<usize> = off_ilm.iter().zip(&label[self.needle.len()..]).filter(|(_, &l)| l != u32::MAX).map(|(&i, _)| i).collect();
        let lowest = needle_height.iter().chain(joined.iter().map(|&i| &tube_height[i])).copied().filter(|h| h.is_finite()).fold(f64::INFINITY, f64::min);
        if !(lowest.is_finite() && lowest > 2.0 * split.margin) {
            return false;
        }
        let mut is_joined = vec![false; self.retina.len()];
        for &i in &joined {
            is_joined[i] = true;
        }
        let retina = std::mem::take(&mut self.retina);
        for (p, joins) in retina.into_iter().zip(is_joined) {
            if joins {
                self.needle.push(p);
            } else {
                self.retina.push(p);
            }
        }
        self.merged_with_retina = false;
        self.locate_visual_tip(ny);
        true
    }
}
