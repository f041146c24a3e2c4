//! Quality gates run before any estimate (SPEC §5: "honest about failure"): a blank, saturated or
//! too-noisy volume is rejected with its reason instead of producing a confident guess (the
//! faults of SPEC §9: OCT blank, saturated, noise burst).

use crate::estimate::Rejection;
use crate::segmentation::BscanStats;

/// Gate limits in grey levels of the u8 volume.
#[derive(Debug, Clone, PartialEq)]
pub struct QualityGates {
    /// Blank: fewer than this fraction of sampled voxels are brighter than background + the
    /// segmentation's structure contrast.
    pub min_structure_fraction: f64,
    /// Saturated: more than this fraction of sampled voxels at ≥ 250.
    pub max_saturated_fraction: f64,
    /// Too noisy: the median B-scan background σ exceeds this.
    pub max_noise_sigma: f64,
}

impl Default for QualityGates {
    fn default() -> Self {
        Self { min_structure_fraction: 2e-3, max_saturated_fraction: 0.15, max_noise_sigma: 20.0 }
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

/// Summarise the per-B-scan statistics (computed once, on every 16th A-scan, for the thresholds).
pub fn assess(stats: &[BscanStats]) -> QualityReport {
    let median = |f: &dyn Fn(&BscanStats) -> f64| {
        let mut v: Vec<f64> = stats.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    let mean = |f: &dyn Fn(&BscanStats) -> f64| stats.iter().map(f).sum::<f64>() / stats.len().max(1) as f64;
    QualityReport {
        background: median(&|s| s.background),
        noise_sigma: median(&|s| s.noise),
        structure_fraction: mean(&|s| s.structure),
        saturated_fraction: mean(&|s| s.saturated),
    }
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
