//! Quality gates run before any estimate (SPEC §5: "honest about failure"): a blank, saturated or
//! too-noisy volume is rejected with its reason instead of producing a confident guess (the
//! faults of SPEC §9: OCT blank, saturated, noise burst).

use crate::estimate::Rejection;
use crate::segmentation::BscanStats;
use crate::volume::Volume;

/// Gate limits in grey levels of the u8 volume.
#[derive(Debug, Clone, PartialEq)]
pub struct QualityGates {
    /// Blank: fewer than this fraction of sampled voxels are brighter than background + contrast.
    pub min_structure_fraction: f64,
    pub structure_contrast: f64,
    /// Saturated: more than this fraction of sampled voxels at ≥ 250.
    pub max_saturated_fraction: f64,
    /// Too noisy: the median B-scan background σ exceeds this.
    pub max_noise_sigma: f64,
}

impl Default for QualityGates {
    fn default() -> Self {
        Self { min_structure_fraction: 2e-3, structure_contrast: 60.0, max_saturated_fraction: 0.15, max_noise_sigma: 20.0 }
    }
}

/// Measured image quality.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QualityReport {
    pub background: f64,
    /// Noise level: median over B-scans of the vitreous noise σ.
    pub noise_sigma: f64,
    pub structure_fraction: f64,
    pub saturated_fraction: f64,
}

/// Measure quality on a subsample (every 8th A-scan) using the per-B-scan statistics.
pub fn assess(volume: &Volume, stats: &[BscanStats], gates: &QualityGates) -> QualityReport {
    let mut sig: Vec<f64> = stats.iter().map(|s| s.noise).collect();
    let mut bg: Vec<f64> = stats.iter().map(|s| s.background).collect();
    sig.sort_by(f64::total_cmp);
    bg.sort_by(f64::total_cmp);
    let noise_sigma = sig.get(sig.len() / 2).copied().unwrap_or(0.0);
    let background = bg.get(bg.len() / 2).copied().unwrap_or(0.0);
    let nz = volume.dims[2];
    let (mut total, mut saturated, mut structure) = (0usize, 0usize, 0usize);
    let level = (background + gates.structure_contrast).min(250.0) as u8;
    for col in volume.data.chunks_exact(nz.max(1)).step_by(8) {
        total += col.len();
        for &v in col {
            saturated += (v >= 250) as usize;
            structure += (v >= level) as usize;
        }
    }
    let total = total.max(1) as f64;
    QualityReport { background, noise_sigma, structure_fraction: structure as f64 / total, saturated_fraction: saturated as f64 / total }
}

/// Apply the gates.
pub fn gate(report: &QualityReport, gates: &QualityGates) -> Result<(), Rejection> {
    if report.saturated_fraction > gates.max_saturated_fraction {
        return Err(Rejection::Saturated);
    }
    if report.noise_sigma > gates.max_noise_sigma {
        return Err(Rejection::TooNoisy);
    }
    if report.structure_fraction < gates.min_structure_fraction {
        return Err(Rejection::Blank);
    }
    Ok(())
}
