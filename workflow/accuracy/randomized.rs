//! The pipeline on randomized volumes (`specs/randomized_volumes.toml`): appearance, speckle,
//! log compression, noise, bevel, pose and scan drawn per volume, seeded. What a user's
//! instrument shows differs from the simulator the pipeline was developed on; this set measures
//! how far the estimates hold beyond it, and that unusable or needle-free volumes are refused.

use super::*;
use devices::oct::{NoiseTail, RandomizedRanges, RandomizedVolume, VolumeKind};
use std::time::Instant;

/// One randomized volume: its draws, what `localize` answered, the errors against the truth.
#[derive(Debug, Clone, Serialize)]
pub struct RandomizedRow {
    pub index: u64,
    pub kind: VolumeKind,
    /// Needle volumes: whether the image shows the needle (the renderer's truth).
    pub needle_in_view: bool,
    pub bscans: usize,
    pub bevel_deg: f64,
    pub elevation_deg: f64,
    pub yaw_deg: f64,
    pub roll_deg: f64,
    pub height_um: f64,
    pub grey_sigma: f64,
    pub heavy_tailed: bool,
    pub dynamic_range_db: f64,
    pub white_db: f64,
    pub speckle_taps: usize,
    pub distorted: bool,
    pub rejected: Option<Rejection>,
    /// The estimate's confidence (0 for a refusal).
    pub confidence: f64,
    pub tip_error_um: Option<f64>,
    pub depth_error_um: Option<f64>,
    pub ms: f64,
}

impl RandomizedRow {
    fn new(index: u64, d: &RandomizedVolume) -> Self {
        let app = &d.options.appearance;
        RandomizedRow {
            index,
            kind: d.kind,
            needle_in_view: false,
            bscans: d.dims[1],
            bevel_deg: d.needle.bevel_deg,
            elevation_deg: d.elevation_deg,
            yaw_deg: d.yaw_deg,
            roll_deg: d.roll_deg,
            height_um: d.height * 1e6,
            grey_sigma: d.options.noise.grey.sigma,
            heavy_tailed: matches!(d.options.noise.grey.tail, NoiseTail::Contaminated { .. }),
            dynamic_range_db: app.dynamic_range_db,
            white_db: app.white_db,
            speckle_taps: d.options.noise.grain.axial_taps,
            distorted: d.options.distortion.is_some(),
            rejected: None,
            confidence: 0.0,
            tip_error_um: None,
            depth_error_um: None,
            ms: 0.0,
        }
    }

    /// The draws in one line, for the table of failures.
    fn describe(&self) -> String {
        format!(
            "#{} {} B-scans, bevel {:.0}°, elevation {:.0}°, yaw {:.0}°, roll {:.0}°, {:.0} µm {} the ILM, grey σ {:.1}{}, DR {:.0} dB, white {:+.1} dB, speckle {} px{}",
            self.index,
            self.bscans,
            self.bevel_deg,
            self.elevation_deg,
            self.yaw_deg,
            self.roll_deg,
            self.height_um.abs(),
            if self.height_um >= 0.0 { "above" } else { "under" },
            self.grey_sigma,
            if self.heavy_tailed { " heavy-tailed" } else { "" },
            self.dynamic_range_db,
            self.white_db,
            self.speckle_taps,
            if self.distorted { ", distorted" } else { "" }
        )
    }
}

/// The set's figures against the goals.
#[derive(Debug, Clone, Serialize)]
pub struct RandomizedSummary {
    pub dims_full_scale: bool,
    /// The in-tissue set: the needles' tips under the ILM.
    pub in_tissue: bool,
    pub volumes: usize,
    pub needle_in_view: usize,
    pub localized: usize,
    pub tip: Summary,
    pub depth: Summary,
    pub unusable: usize,
    pub unusable_refused: usize,
    pub needle_free: usize,
    pub needle_free_refused: usize,
    pub median_ms: f64,
    pub p95_ms: f64,
    pub max_ms: f64,
    /// Unusable volumes only: the slowest refusal.
    pub max_unusable_ms: f64,
    /// Estimates more than 10 µm off, and those of them with a confidence of 0.5 or more (the
    /// dangerous ones: a workflow trusts them).
    pub off_by_10um: usize,
    pub off_by_10um_confident: usize,
}

/// Volume `0..volumes` of the set drawn with `seed` at `scale` of full resolution (with
/// `in_tissue`, the needles' tips under the ILM: [`RandomizedVolume::in_tissue`]), each rendered
/// and localized once; `progress` is called once per volume.
pub fn randomized_rows(
    ranges: &RandomizedRanges,
    seed: u64,
    volumes: usize,
    scale: f64,
    in_tissue: bool,
    progress: &mut dyn FnMut(),
) -> Result<Vec<RandomizedRow>, AccuracyError> {
    let options = LocalizeOptions::default();
    let mut rows = Vec::with_capacity(volumes);
    for index in 0..volumes as u64 {
        let drawn = ranges.draw(seed, index, scale);
        let draw = if in_tissue { drawn.in_tissue() } else { drawn };
        let volume = draw.render()?;
        let mut row = RandomizedRow::new(index, &draw);
        let truth = volume.meta.ground_truth.clone();
        row.needle_in_view = draw.kind == VolumeKind::Needle && truth.as_ref().is_some_and(|t| t.needle_visible);
        let start = Instant::now();
        let l = localize(&volume, &draw.needle, None, &options);
        row.ms = start.elapsed().as_secs_f64() * 1e3;
        row.rejected = l.result.rejected.clone();
        row.confidence = l.result.confidence;
        if let (Some(tip), Some(depth), Some(gt)) = (l.result.tip, l.result.depth, truth.as_ref()) {
            if row.rejected.is_none() {
                row.tip_error_um = Some((tip - gt.tip).norm() * 1e6);
                row.depth_error_um = Some((depth - vertical_depth(gt)).abs() * 1e6);
            }
        }
        rows.push(row);
        progress();
    }
    Ok(rows)
}

pub fn randomized_summary(rows: &[RandomizedRow], full: bool, in_tissue: bool) -> RandomizedSummary {
    let in_view: Vec<&RandomizedRow> = rows.iter().filter(|r| r.needle_in_view).collect();
    let tips: Vec<f64> = in_view.iter().filter_map(|r| r.tip_error_um).collect();
    let depths: Vec<f64> = in_view.iter().filter_map(|r| r.depth_error_um).collect();
    let unusable: Vec<&RandomizedRow> = rows.iter().filter(|r| r.kind.unusable()).collect();
    let free: Vec<&RandomizedRow> = rows.iter().filter(|r| r.kind == VolumeKind::NeedleFree).collect();
    let times: Vec<f64> = rows.iter().map(|r| r.ms).collect();
    let q = |v: &[f64], p: f64| perception::stats::quantile(v, p).unwrap_or(f64::NAN);
    RandomizedSummary {
        dims_full_scale: full,
        in_tissue,
        volumes: rows.len(),
        needle_in_view: in_view.len(),
        localized: tips.len(),
        tip: summary(&tips),
        depth: summary(&depths),
        unusable: unusable.len(),
        unusable_refused: unusable.iter().filter(|r| r.rejected.is_some()).count(),
        needle_free: free.len(),
        needle_free_refused: free.iter().filter(|r| r.rejected.is_some()).count(),
        median_ms: q(&times, 0.5),
        p95_ms: q(&times, 0.95),
        max_ms: q(&times, 1.0),
        max_unusable_ms: unusable.iter().map(|r| r.ms).fold(0.0, f64::max),
        off_by_10um: in_view.iter().filter(|r| r.tip_error_um.is_some_and(|e| e > 10.0)).count(),
        off_by_10um_confident: in_view.iter().filter(|r| r.tip_error_um.is_some_and(|e| e > 10.0) && r.confidence >= 0.5).count(),
    }
}

/// The summary, the refusals by reason, and every needle volume that was refused or more than
/// 10 µm off, as Markdown.
pub fn randomized_markdown(rows: &[RandomizedRow], s: &RandomizedSummary, seed: u64) -> String {
    let pct = |a: usize, b: usize| if b == 0 { f64::NAN } else { 100.0 * a as f64 / b as f64 };
    let mut out = format!(
        "## Randomized volumes ({} volumes, seed {seed}, {} resolution{})\n\n| | value | goal |\n|---|---:|---|\n",
        s.volumes,
        if s.dims_full_scale { "full" } else { "reduced" },
        if s.in_tissue { ", the needles' tips in the tissue" } else { "" }
    );
    // The in-tissue goal is the thesis's Ch. 5 figure.
    let goal = if s.in_tissue { "≤ 5 / ≤ 16.5 µm" } else { "≤ 3 / ≤ 10 µm" };
    let _ = writeln!(out, "| needle in view, localized | {}/{} ({:.1} %) | ≥ 99 % |", s.localized, s.needle_in_view, pct(s.localized, s.needle_in_view));
    let _ = writeln!(out, "| tip error mean / max | {:.2} / {:.2} µm | {goal} |", s.tip.ae, s.tip.me);
    let _ = writeln!(out, "| depth error mean / max | {:.2} / {:.2} µm | {goal} |", s.depth.ae, s.depth.me);
    let _ = writeln!(out, "| estimates > 10 µm off (of them with confidence ≥ 0.5) | {} ({}) | 0 |", s.off_by_10um, s.off_by_10um_confident);
    let _ = writeln!(out, "| unusable refused | {}/{} (slowest {:.1} ms) | 100 %, ≤ 5 ms |", s.unusable_refused, s.unusable, s.max_unusable_ms);
    let _ = writeln!(out, "| needle-free refused | {}/{} | 100 % |", s.needle_free_refused, s.needle_free);
    let _ = writeln!(out, "| time per volume median / p95 / max | {:.1} / {:.1} / {:.1} ms | ≤ 25 ms median, ≤ 30 ms max |", s.median_ms, s.p95_ms, s.max_ms);
    // One line per kind of refusal (its measured values vary), with the first one's text.
    let mut reasons: Vec<(std::mem::Discriminant<Rejection>, String, usize)> = Vec::new();
    for r in rows.iter().filter(|r| r.needle_in_view) {
        if let Some(j) = &r.rejected {
            let kind = std::mem::discriminant(j);
            match reasons.iter_mut().find(|(k, _, _)| *k == kind) {
                Some((_, _, c)) => *c += 1,
                None => reasons.push((kind, j.to_string(), 1)),
            }
        }
    }
    if !reasons.is_empty() {
        let _ = writeln!(out, "\nNeedle in view but refused, by reason:\n");
        for (_, first, count) in &reasons {
            let example = if *count > 1 { " (the first of them)" } else { "" };
            let _ = writeln!(out, "- {count} × {first}{example}");
        }
    }
    let bad: Vec<&RandomizedRow> = rows
        .iter()
        .filter(|r| {
            (r.needle_in_view && (r.rejected.is_some() || r.tip_error_um.is_some_and(|e| e > 10.0)))
                || (!r.kind.unusable() && r.kind != VolumeKind::Needle && r.rejected.is_none())
        })
        .collect();
    if !bad.is_empty() {
        let _ = writeln!(out, "\nRefused, more than 10 µm off, or a needle found where there is none:\n");
        for r in bad {
            let answer = match (&r.rejected, r.tip_error_um) {
                (Some(j), _) => format!("refused: {j}"),
                (None, Some(e)) => format!("tip {e:.1} µm off (confidence {:.2})", r.confidence),
                (None, None) => "localized without truth".into(),
            };
            let _ = writeln!(out, "- {} ({:?}): {answer}, {:.1} ms", r.describe(), r.kind, r.ms);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn randomized_volumes_carry_their_truth_and_unusable_ones_are_refused_by_the_gate() {
        let ranges = RandomizedRanges::builtin();
        let mut seen = 0;
        // The first 25 volumes of the set at half resolution: 23 with a needle, the 20th unusable
        // (blank) and the 25th needle-free.
        let rows = randomized_rows(&ranges, 1, 25, 0.5, false, &mut || seen += 1).expect("renders");
        assert_eq!(seen, 25);
        let s = randomized_summary(&rows, false, false);
        assert_eq!((s.unusable, s.needle_free), (1, 1), "{rows:?}");
        for r in rows.iter().filter(|r| r.kind.unusable()) {
            assert!(matches!(r.rejected, Some(Rejection::Blank | Rejection::Saturated | Rejection::TooNoisy)), "{r:?}");
        }
        assert_eq!(s.needle_free_refused, 1, "a needle found where there is none: {rows:?}");
        assert!(s.needle_in_view >= 20, "the drawn needles are in view: {s:?}");
        assert!(rows.iter().filter(|r| r.needle_in_view).all(|r| r.rejected.is_some() || r.tip_error_um.is_some()));
        let md = randomized_markdown(&rows, &s, 1);
        assert!(md.contains("needle in view, localized") && md.contains(&format!("{}/{}", s.localized, s.needle_in_view)), "{md}");
    }
}
