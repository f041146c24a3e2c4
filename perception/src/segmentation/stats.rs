//! A B-scan's own statistics (SPEC §5, thesis §3.3.1 "adaptive threshold"): the vitreous' noise
//! level and spread, the brightest structures' level, the threshold that separates them, and
//! how much of the B-scan shows a surface at that threshold. Every level is measured on the
//! B-scan, so the same rule holds for any noise floor, log-compression range, display offset,
//! speckle grain or added noise — nothing is a grey level that fits one instrument.
//!
//! Computed once per volume from every 16th A-scan (a few milliseconds for a full-resolution
//! volume), for the quality gates and the segmentation.

use super::contour::topmost_in_column;
use super::SegmentationOptions;

/// Every `SAMPLE_STEP`-th A-scan is sampled.
const SAMPLE_STEP: usize = 16;
/// The vitreous' 3×3 medians are taken on every `MEDIAN_ROW_STEP`-th row of the sampled A-scans.
const MEDIAN_ROW_STEP: usize = 2;
/// A sampled A-scan counts as showing a surface only when its topmost search finds one within
/// this many above-threshold voxels: a surface is found at the first or second candidate, while
/// noise alone offers candidate after candidate (and would make the search's cost grow with it).
const SURFACE_CANDIDATES: usize = 24;

/// Median of nine values by the 19-exchange sorting network (Paeth): branch-free, each exchange
/// on fixed elements (written out, so they stay in registers).
#[inline]
#[allow(unused_assignments)]
fn median9(p: [u8; 9]) -> u8 {
    let [mut p0, mut p1, mut p2, mut p3, mut p4, mut p5, mut p6, mut p7, mut p8] = p;
    macro_rules! exchange {
        ($($a:ident $b:ident),*) => {$(
            let (lo, hi) = ($a.min($b), $a.max($b));
            $a = lo;
            $b = hi;
        )*};
    }
    exchange!(p1 p2, p4 p5, p7 p8, p0 p1, p3 p4, p6 p7, p1 p2, p4 p5, p7 p8, p0 p3, p5 p8, p4 p7, p3 p6, p1 p4, p2 p5, p4 p7, p4 p2, p6 p4, p4 p2);
    p4
}

/// A histogram of grey levels kept as four interleaved ones, so that runs of equal values (a
/// blank or saturated B-scan, the flat vitreous) do not serialise on one counter; merged once,
/// after every column of the B-scan is counted.
struct InterleavedHistogram([[u32; 256]; 4]);

impl InterleavedHistogram {
    fn new() -> Self {
        Self([[0; 256]; 4])
    }

    fn count(&mut self, values: &[u8]) {
        let parts = &mut self.0;
        let mut chunks = values.chunks_exact(4);
        for c in &mut chunks {
            parts[0][c[0] as usize] += 1;
            parts[1][c[1] as usize] += 1;
            parts[2][c[2] as usize] += 1;
            parts[3][c[3] as usize] += 1;
        }
        for &v in chunks.remainder() {
            parts[0][v as usize] += 1;
        }
    }

    fn merged(&self) -> [u32; 256] {
        let p = &self.0;
        std::array::from_fn(|k| p[0][k] + p[1][k] + p[2][k] + p[3][k])
    }
}

/// Per-B-scan statistics used for the threshold and the quality gates (grey levels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BscanStats {
    /// Median of the vitreous (the top tenth of the rows): the noise floor as displayed.
    pub background: f64,
    /// 90th percentile of the vitreous' 3×3 medians.
    pub ceiling: f64,
    /// 99.5th percentile of all sampled voxels: the brightest structures' level (the needle's
    /// metal, the ILM and RPE lines).
    pub bright: f64,
    pub threshold: u8,
    /// Noise σ estimated in the vitreous.
    pub noise: f64,
    /// Fraction of the sampled voxels at ≥ 250.
    pub saturated: f64,
    /// Fraction of the sampled A-scans with a surface (a filtered-contour voxel) at the threshold.
    pub surface: f64,
}

/// Grey level at quantile `q` of a histogram with `total` counts.
fn quantile(hist: &[u32; 256], total: u32, q: f64) -> f64 {
    let target = (q * total as f64) as u32;
    let mut acc = 0u32;
    for (v, &c) in hist.iter().enumerate() {
        acc += c;
        if acc > target {
            return v as f64;
        }
    }
    255.0
}

/// Statistics of one B-scan (`nz` voxels per A-scan) from every 16th A-scan.
///
/// The segmentation sets a voxel when the 3×3 median of the binary image is set, which is exactly
/// when the 3×3 median of the grey levels reaches the threshold. So the threshold is put on the
/// distribution of the vitreous' 3×3 medians: their 90th percentile plus `threshold_spread` ×
/// (90th percentile − median), 2.6 of the medians' σ above their median where they are
/// Gaussian. That bounds the false surfaces in the noise whatever its distribution, its axial
/// correlation (the speckle grain widens the medians' spread) or its impulses (which the median
/// removes) — a rule on the noise's σ holds for one distribution only — and up to a tenth of the
/// top rows may be needle (a shaft leaving the top of the range) without moving it. It is also
/// at least `bright_fraction` of the way from the background to the brightest structures.
///
/// The noise σ is the median |Δ| of neighbouring voxels along z in the vitreous (for Gaussian
/// noise median|Δ| = 0.954 σ): unlike the quantiles' spread it is not hidden by the clipping at
/// 0 of a dark background, and it is unaffected by a slow gradient.
pub fn bscan_stats(bscan: &[u8], nz: usize, opts: &SegmentationOptions) -> BscanStats {
    let nx = bscan.len() / nz.max(1);
    let rows = (nz / 10).max(4).min(nz);
    let mut all = InterleavedHistogram::new();
    let mut vitreous = InterleavedHistogram::new();
    let mut medians = [0u32; 256];
    let mut diff = [0u32; 256];
    for x in (0..nx).step_by(SAMPLE_STEP) {
        let column = &bscan[x * nz..(x + 1) * nz];
        all.count(column);
        vitreous.count(&column[..rows]);
        for w in column[..rows].windows(2) {
            diff[w[0].abs_diff(w[1]) as usize] += 1;
        }
        let left = &bscan[x.saturating_sub(1) * nz..][..nz];
        let right = &bscan[(x + 1).min(nx - 1) * nz..][..nz];
        for z in (1..rows - 1).step_by(MEDIAN_ROW_STEP) {
            let mut window = [0u8; 9];
            for (k, col) in [left, column, right].iter().enumerate() {
                window[3 * k..3 * k + 3].copy_from_slice(&col[z - 1..z + 2]);
            }
            medians[median9(window) as usize] += 1;
        }
    }
    let (all, vitreous) = (all.merged(), vitreous.merged());
    let total: u32 = all.iter().sum();
    let total_vitreous: u32 = vitreous.iter().sum();
    let total_medians: u32 = medians.iter().sum();
    let background = quantile(&vitreous, total_vitreous, 0.5);
    let ceiling = quantile(&medians, total_medians, 0.9);
    let median_level = quantile(&medians, total_medians, 0.5);
    let bright = quantile(&all, total, 0.995);
    let margin = (opts.threshold_spread * (ceiling - median_level)).max(opts.min_margin);
    let threshold = (ceiling + margin).max(background + opts.bright_fraction * (bright - background)).clamp(1.0, 255.0) as u8;
    let median_diff = quantile(&diff, diff.iter().sum(), 0.5);
    let saturated = all[250..].iter().sum::<u32>() as f64 / total.max(1) as f64;
    let sampled: Vec<usize> = (0..nx).step_by(SAMPLE_STEP).collect();
    let with_surface = sampled.iter().filter(|&&x| topmost_in_column(bscan, nx, nz, x, 0, threshold, SURFACE_CANDIDATES).is_some()).count();
    BscanStats { background, ceiling, bright, threshold, noise: median_diff / 0.954, saturated, surface: with_surface as f64 / sampled.len().max(1) as f64 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median9_is_the_fifth_of_nine() {
        let mut rng = crate::geometry::SplitMix64::new(9);
        for _ in 0..5000 {
            let mut v = [0u8; 9];
            v.iter_mut().for_each(|b| *b = (rng.next_u64() % 7) as u8 * 37);
            let mut sorted = v;
            sorted.sort_unstable();
            assert_eq!(median9(v), sorted[4], "{v:?}");
        }
    }
}
