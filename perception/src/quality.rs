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
    /// Too noisy: the median B-scan background σ exceeds this. The σ measured on the u8 volume
    /// grows slower than the σ added (the dark vitreous clips at 0): on the OCT simulator's
    /// volumes an added σ of 32 reads 26.2–27.3 and 36 reads 28.3. Up to an added 32 the tip
    /// error is unchanged (mean 3.3–3.7, max 7.1 µm over 9 volumes); at 36 it reaches 18 µm, at
    /// 40 the needle is lost (`tests/perception_accuracy.rs`, `noise_robustness_curve`). The gate
    /// sits between the two, so the accepted range is where the estimate holds.
    pub max_noise_sigma: f64,
}

impl Default for QualityGates {
    fn default() -> Self {
        Self { min_structure_fraction: 2e-3, max_saturated_fraction: 0.15, max_noise_sigma: 27.5 }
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

/// B-scans too noisy by themselves: a noise burst on some B-scans (SPEC §9 `oct.noise` on part
/// of a volume) leaves the volume's median noise clean but can cut the needle's cluster in two,
/// and a tip placed at the cut is a confident wrong answer (measured: 800 µm off with
/// confidence 0.76 for a σ 60 burst on two B-scans behind the tip). The same gate as the
/// volume's: on clean volumes no B-scan reads more than 2.1 over the volume's median.
pub fn burst_bscans(stats: &[BscanStats], gates: &QualityGates) -> Vec<usize> {
    stats.iter().enumerate().filter(|(_, s)| s.noise > gates.max_noise_sigma).map(|(i, _)| i).collect()
}

/// Whether a volume with noise-burst B-scans can still be trusted: only when every burst lies
/// ahead of the tip with at least one clean, needle-free B-scan between them and the tip's
/// first B-scan. A straight needle is continuous from its tip back to the field's edge, so a
/// tip hidden in the burst would show in that clean B-scan; a burst on the needle's B-scans
/// (or a needle not found at all) is refused.
pub fn bursts_clear_of_tip(bursts: &[usize], tip_bscan: Option<usize>, tip_at_low_y: bool) -> bool {
    let Some(tip) = tip_bscan else {
        return bursts.is_empty();
    };
    bursts.iter().all(|&b| if tip_at_low_y { b + 1 < tip } else { b > tip + 1 })
}

/// Confidence factor for the measured noise: 1 up to `clean` σ, falling as the square to 0.5 at
/// the gate. Within the gate the estimate holds, but a volume near it is nearer to the σ where
/// the needle's top surface starts to be lost in the noise (thesis §4.4: the needle tip method's
/// error "remains stable before σ = 24, and steadily increases with more noise").
pub fn noise_confidence(report: &QualityReport, gates: &QualityGates) -> f64 {
    const CLEAN_SIGMA: f64 = 15.0;
    let span = (gates.max_noise_sigma - CLEAN_SIGMA).max(1e-9);
    let excess = ((report.noise_sigma - CLEAN_SIGMA) / span).clamp(0.0, 1.0);
    1.0 - 0.5 * excess * excess
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(noise_sigma: f64) -> QualityReport {
        QualityReport { background: 20.0, noise_sigma, structure_fraction: 0.05, saturated_fraction: 0.0 }
    }

    #[test]
    fn gates_reject_with_their_reason() {
        let g = QualityGates::default();
        assert_eq!(gate(&report(12.0), &g), Ok(()));
        assert_eq!(gate(&report(g.max_noise_sigma + 0.1), &g), Err(Rejection::TooNoisy));
        assert_eq!(gate(&QualityReport { saturated_fraction: 0.5, ..report(12.0) }, &g), Err(Rejection::Saturated));
        assert_eq!(gate(&QualityReport { structure_fraction: 0.0, ..report(12.0) }, &g), Err(Rejection::Blank));
    }

    #[test]
    fn bursts_only_ahead_of_the_tip_with_a_clean_gap_are_tolerated() {
        // Tip at B-scan 20, needle toward higher B-scans.
        assert!(bursts_clear_of_tip(&[], Some(20), true));
        assert!(bursts_clear_of_tip(&[0, 1, 18], Some(20), true));
        assert!(!bursts_clear_of_tip(&[19], Some(20), true), "no clean B-scan between the burst and the tip");
        assert!(!bursts_clear_of_tip(&[20], Some(20), true));
        assert!(!bursts_clear_of_tip(&[45, 46], Some(20), true), "a burst on the needle");
        // Mirrored: tip at the high-y end.
        assert!(bursts_clear_of_tip(&[22, 63], Some(20), false));
        assert!(!bursts_clear_of_tip(&[21], Some(20), false));
        assert!(!bursts_clear_of_tip(&[3], Some(20), false));
        // No needle found while a burst is present: it may hide there.
        assert!(!bursts_clear_of_tip(&[5], None, true));
        assert!(bursts_clear_of_tip(&[], None, true));
    }

    #[test]
    fn burst_bscans_are_those_over_the_gate() {
        let g = QualityGates::default();
        let clean = BscanStats { background: 20.0, sigma: 5.0, threshold: 60, noise: 11.5, saturated: 0.0, structure: 0.05 };
        let stats = [clean.clone(), BscanStats { noise: g.max_noise_sigma + 1.0, ..clean.clone() }, clean];
        assert_eq!(burst_bscans(&stats, &g), vec![1]);
    }

    #[test]
    fn noise_confidence_falls_monotonically_to_one_half_at_the_gate() {
        let g = QualityGates::default();
        assert_eq!(noise_confidence(&report(10.0), &g), 1.0);
        let mut last = 1.0;
        for k in 0..=40 {
            let c = noise_confidence(&report(15.0 + (g.max_noise_sigma - 15.0) * k as f64 / 40.0), &g);
            assert!(c <= last && c >= 0.5, "{c} after {last}");
            last = c;
        }
        assert!((last - 0.5).abs() < 1e-12);
    }
}
