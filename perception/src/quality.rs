//! Quality gates run before any estimate (SPEC §5: "honest about failure"): a blank, saturated or
//! too-noisy volume is rejected with its reason instead of producing a confident guess (the
//! faults of SPEC §9: OCT blank, saturated, noise burst).

use crate::estimate::Rejection;
use crate::segmentation::BscanStats;

/// Gate limits, each relative to the volume's own levels (never a grey level that fits one
/// instrument).
#[derive(Debug, Clone, PartialEq)]
pub struct QualityGates {
    /// Saturated: more than this fraction of sampled voxels at ≥ 250.
    pub max_saturated_fraction: f64,
    /// Blank: fewer than this fraction of the sampled A-scans show a surface above the noise
    /// (median over B-scans). The retina spans the field, so a usable volume shows one in nearly
    /// every A-scan; noise alone — however bright — in almost none, since the threshold sits above
    /// the noise by its own spread and the 3×3 median removes isolated voxels.
    pub min_surface_fraction: f64,
    /// Too noisy: the brightest structures stand less than this many noise σ above the
    /// background (median over B-scans; a B-scan below it on its own is a burst). The
    /// segmentation's threshold follows the noise up, so what noise takes is the contrast between
    /// the needle's top surface and it. On the simulator's volumes the ratio at the thesis's
    /// limit of a stable tip error, an added σ of 24 (§4.4, Fig. 4.11), lies above this gate,
    /// which refuses only noisier volumes (the noise curve of `bench perception`, BENCHMARKS.md).
    pub min_contrast_to_noise: f64,
}

impl Default for QualityGates {
    fn default() -> Self {
        Self { max_saturated_fraction: 0.15, min_surface_fraction: 0.3, min_contrast_to_noise: 7.0 }
    }
}

/// Measured image quality (grey levels; medians over the B-scans).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QualityReport {
    /// The vitreous' median.
    pub background: f64,
    /// Noise level: the vitreous noise σ.
    pub noise_sigma: f64,
    /// The brightest structures' level.
    pub bright: f64,
    pub surface_fraction: f64,
    /// Mean over B-scans.
    pub saturated_fraction: f64,
    /// The segmentation's threshold: above the noise by the noise's own spread.
    pub threshold: f64,
}

/// Summarise the per-B-scan statistics (computed once, on every 16th A-scan, for the thresholds).
pub fn assess(stats: &[BscanStats]) -> QualityReport {
    let median = |f: &dyn Fn(&BscanStats) -> f64| {
        let mut v: Vec<f64> = stats.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    QualityReport {
        background: median(&|s| s.background),
        noise_sigma: median(&|s| s.noise),
        bright: median(&|s| s.bright),
        surface_fraction: median(&|s| s.surface),
        saturated_fraction: stats.iter().map(|s| s.saturated).sum::<f64>() / stats.len().max(1) as f64,
        threshold: median(&|s| s.threshold as f64),
    }
}

impl QualityReport {
    /// (bright − background) / noise σ: the TooNoisy gate's quantity.
    pub fn contrast_to_noise(&self) -> f64 {
        contrast_to_noise(self.bright, self.background, self.noise_sigma)
    }
}

/// (bright − background) / σ, with σ at least one grey level (a noise-free volume's σ reads 0).
fn contrast_to_noise(bright: f64, background: f64, sigma: f64) -> f64 {
    (bright - background).max(0.0) / sigma.max(1.0)
}

/// Apply the gates.
pub fn gate(report: &QualityReport, gates: &QualityGates) -> Result<(), Rejection> {
    if report.saturated_fraction > gates.max_saturated_fraction {
        return Err(Rejection::Saturated);
    }
    if report.surface_fraction < gates.min_surface_fraction {
        return Err(Rejection::Blank);
    }
    if report.contrast_to_noise() < gates.min_contrast_to_noise {
        return Err(Rejection::TooNoisy);
    }
    Ok(())
}

/// B-scans apart that the probe of [`decisive_refusal`] reads first.
pub const PROBE_STEP: usize = 4;

/// The refusal that a probe of every [`PROBE_STEP`]-th B-scan makes certain, before the others
/// are read: every probed B-scan saturated, without a surface, or with its own contrast to noise
/// under the gate. A volume the whole gate passes has at least half its B-scans with a surface,
/// and its typical B-scan within the saturation and noise limits, so all the probed ones fail
/// together only where the volume is unusable throughout (blank, saturated, noise only; the
/// reason may be another of the gate's where several fail); anything else reads the rest and is
/// gated as a whole. This bounds such a refusal's cost by the probe's, whatever the noise.
pub fn decisive_refusal(probe: &[BscanStats], gates: &QualityGates) -> Option<Rejection> {
    if probe.is_empty() {
        return None;
    }
    if probe.iter().all(|s| s.saturated > gates.max_saturated_fraction) {
        Some(Rejection::Saturated)
    } else if probe.iter().all(|s| s.surface < gates.min_surface_fraction) {
        Some(Rejection::Blank)
    } else if probe.iter().all(|s| contrast_to_noise(s.bright, s.background, s.noise) < gates.min_contrast_to_noise) {
        Some(Rejection::TooNoisy)
    } else {
        None
    }
}

/// B-scans too noisy by themselves: a noise burst on some B-scans (SPEC §9 `oct.noise` on part
/// of a volume) leaves the volume's median noise clean but can cut the needle's cluster in two,
/// and a tip placed at the cut is a confident wrong answer (measured: 800 µm off with
/// confidence 0.76 for a σ 60 burst on two B-scans behind the tip). The same gate as the
/// volume's, on each B-scan's own noise against the volume's levels.
pub fn burst_bscans(stats: &[BscanStats], report: &QualityReport, gates: &QualityGates) -> Vec<usize> {
    stats
        .iter()
        .enumerate()
        .filter(|(_, s)| contrast_to_noise(report.bright, report.background, s.noise) < gates.min_contrast_to_noise)
        .map(|(i, _)| i)
        .collect()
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

/// Confidence factor for the measured noise: 1 down to twice the gate's contrast-to-noise
/// ratio, falling as the square to 0.5 at the gate. Within the gate the estimate holds, but a
/// volume near it is nearer to the noise where the needle's top surface starts to be lost
/// (thesis §4.4: the needle tip method's error "remains stable before σ = 24, and steadily
/// increases with more noise").
pub fn noise_confidence(report: &QualityReport, gates: &QualityGates) -> f64 {
    let clean = 2.0 * gates.min_contrast_to_noise;
    let span = (clean - gates.min_contrast_to_noise).max(1e-9);
    let excess = ((clean - report.contrast_to_noise()) / span).clamp(0.0, 1.0);
    1.0 - 0.5 * excess * excess
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(contrast_to_noise: f64) -> QualityReport {
        QualityReport {
            background: 20.0,
            noise_sigma: 10.0,
            bright: 20.0 + 10.0 * contrast_to_noise,
            surface_fraction: 0.9,
            saturated_fraction: 0.0,
            threshold: 45.0,
        }
    }

    #[test]
    fn gates_reject_with_their_reason() {
        let g = QualityGates::default();
        assert_eq!(gate(&report(20.0), &g), Ok(()));
        assert_eq!(gate(&report(g.min_contrast_to_noise - 0.1), &g), Err(Rejection::TooNoisy));
        assert_eq!(gate(&QualityReport { saturated_fraction: 0.5, ..report(20.0) }, &g), Err(Rejection::Saturated));
        assert_eq!(gate(&QualityReport { surface_fraction: 0.0, ..report(20.0) }, &g), Err(Rejection::Blank));
    }

    #[test]
    fn a_probe_refuses_only_what_fails_throughout() {
        let g = QualityGates::default();
        let clean = BscanStats { background: 20.0, ceiling: 30.0, bright: 220.0, threshold: 45, noise: 11.5, saturated: 0.0, surface: 0.9 };
        let blank = BscanStats { surface: 0.0, ..clean };
        let saturated = BscanStats { saturated: 0.9, ..clean };
        let noisy = BscanStats { noise: 200.0 / g.min_contrast_to_noise + 1.0, ..clean };
        assert_eq!(decisive_refusal(&[blank; 8], &g), Some(Rejection::Blank));
        assert_eq!(decisive_refusal(&[saturated; 8], &g), Some(Rejection::Saturated));
        assert_eq!(decisive_refusal(&[noisy; 8], &g), Some(Rejection::TooNoisy));
        // One usable B-scan among the probed ones: the whole volume is read and gated.
        let mut mixed = [blank; 8];
        mixed[5] = clean;
        assert_eq!(decisive_refusal(&mixed, &g), None);
        assert_eq!(decisive_refusal(&[clean; 8], &g), None);
        assert_eq!(decisive_refusal(&[], &g), None);
        // Whatever the probe refuses, the whole gate refuses too (the same reason).
        for stats in [[blank; 8], [saturated; 8], [noisy; 8]] {
            assert_eq!(gate(&assess(&stats), &g).err(), decisive_refusal(&stats, &g));
        }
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
    fn burst_bscans_are_those_whose_own_noise_fails_the_gate() {
        let g = QualityGates::default();
        let clean = BscanStats { background: 20.0, ceiling: 30.0, bright: 220.0, threshold: 45, noise: 11.5, saturated: 0.0, surface: 0.9 };
        let stats = [clean, BscanStats { noise: 200.0 / g.min_contrast_to_noise + 1.0, ..clean }, clean];
        assert_eq!(burst_bscans(&stats, &assess(&stats), &g), vec![1]);
    }

    #[test]
    fn noise_confidence_falls_monotonically_to_one_half_at_the_gate() {
        let g = QualityGates::default();
        assert_eq!(noise_confidence(&report(3.0 * g.min_contrast_to_noise), &g), 1.0);
        let mut last = 1.0;
        for k in 0..=40 {
            let c = noise_confidence(&report(g.min_contrast_to_noise * (2.0 - k as f64 / 40.0)), &g);
            assert!(c <= last && c >= 0.5, "{c} after {last}");
            last = c;
        }
        assert!((last - 0.5).abs() < 1e-12);
    }
}
