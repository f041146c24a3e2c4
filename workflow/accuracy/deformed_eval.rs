//! Scoring the ROI detectors of `perception::deformed` against the simulator's truth, as thesis
//! Tables 6.2 / 6.3 do: per class the VOC all-point average precision at an IoU threshold (a
//! detection counts when its class is right and, for NAR / NUR, its box overlaps the true
//! cross-section by at least the threshold), recall, the mean IoU of the right-class boxes,
//! the share of ROIs holding a needle in which one is found, and the time per ROI and volume.

use super::deformed::{BscanTruth, DeformedScene};
use super::AccuracyError;
use perception::deformed::{detect_deformed, iou, DeformedOptions, DeformedResult, RoiClass, RoiDetector};
use perception::stats;
use serde::Serialize;
use std::collections::BTreeMap;

/// The thesis's chosen IoU threshold (§6.4).
pub const DEFORMED_IOU: f64 = 0.55;
pub const ROI_CLASSES: [RoiClass; 3] = [RoiClass::Nn, RoiClass::Nar, RoiClass::Nur];

pub fn roi_class_name(c: RoiClass) -> &'static str {
    match c {
        RoiClass::Nn => "NN",
        RoiClass::Nar => "NAR",
        RoiClass::Nur => "NUR",
    }
}

/// VOC all-point average precision of (score, true positive) pairs against `positives`.
pub fn average_precision(mut detections: Vec<(f64, bool)>, positives: usize) -> f64 {
    if positives == 0 {
        return f64::NAN;
    }
    detections.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut tp, mut fp) = (0.0, 0.0);
    let mut curve = Vec::with_capacity(detections.len());
    for (_, ok) in &detections {
        if *ok {
            tp += 1.0;
        } else {
            fp += 1.0;
        }
        curve.push((tp / positives as f64, tp / (tp + fp)));
    }
    let mut ap = 0.0;
    let mut prev_recall = 0.0;
    for i in 0..curve.len() {
        let precision = curve[i..].iter().map(|c| c.1).fold(0.0, f64::max);
        ap += (curve[i].0 - prev_recall) * precision;
        prev_recall = curve[i].0;
    }
    ap
}

/// Everything scored so far for one detector.
#[derive(Default)]
pub struct DetectionTally {
    scored: BTreeMap<RoiClass, Vec<(f64, bool)>>,
    positives: BTreeMap<RoiClass, usize>,
    confusion: BTreeMap<(RoiClass, RoiClass), usize>,
    ious: BTreeMap<RoiClass, Vec<f64>>,
    /// ROIs holding a needle: found as a needle (either class) with IoU ≥ the threshold, and
    /// found as a needle at all.
    needle_rois: usize,
    needle_found: usize,
    needle_found_any_box: usize,
    /// Curve error against the true centreline per true class (µm).
    pub curve_err_um: BTreeMap<RoiClass, Vec<f64>>,
    pub failures: usize,
    rois: usize,
    volume_ms: Vec<f64>,
    detector_ms: f64,
}

impl DetectionTally {
    /// Score one volume's result against its truth. `voxel`: the volume's voxel size; `r`: the
    /// needle's radius (the curve follows the top edge, the truth the centreline).
    pub fn add(&mut self, truth: &[BscanTruth], result: &DeformedResult, voxel: [f64; 3], r: f64) {
        let [dx, dy, dz] = voxel;
        self.volume_ms.push(result.elapsed_ms);
        self.detector_ms += result.detector_ms;
        for (iy, t) in truth.iter().enumerate() {
            let Some(v) = t.centre_voxel else { continue };
            let s = iy as f64 * dy;
            let e = ((result.curve.x(s) - v.x * dx).powi(2) + (result.curve.z(s) + r - v.z * dz).powi(2)).sqrt() * 1e6;
            self.curve_err_um.entry(t.class).or_default().push(e);
        }
        for d in &result.detections {
            let t = truth[d.roi.bscan];
            self.rois += 1;
            *self.positives.entry(t.class).or_default() += 1;
            *self.confusion.entry((t.class, d.class)).or_default() += 1;
            let overlap = match (d.bbox, t.bbox) {
                (Some(a), Some(b)) => iou(&a, &b),
                _ => 0.0,
            };
            if t.class != RoiClass::Nn {
                self.needle_rois += 1;
                if d.class != RoiClass::Nn {
                    self.needle_found_any_box += 1;
                    self.needle_found += usize::from(overlap >= DEFORMED_IOU);
                }
            }
            let ok = d.class == t.class && (t.class == RoiClass::Nn || overlap >= DEFORMED_IOU);
            if d.class == t.class && t.class != RoiClass::Nn {
                self.ious.entry(t.class).or_default().push(overlap);
            }
            self.scored.entry(d.class).or_default().push((d.score, ok));
        }
    }

    pub fn metrics(&self, detector: &str) -> DetectorMetrics {
        let classes = ROI_CLASSES
            .iter()
            .map(|&c| {
                let positives = self.positives.get(&c).copied().unwrap_or(0);
                let scored = self.scored.get(&c).cloned().unwrap_or_default();
                let tp = scored.iter().filter(|s| s.1).count();
                let ious = self.ious.get(&c).cloned().unwrap_or_default();
                ClassMetrics {
                    class: roi_class_name(c),
                    rois: positives,
                    ap: average_precision(scored, positives),
                    recall: tp as f64 / positives.max(1) as f64,
                    mean_iou: (c != RoiClass::Nn && !ious.is_empty()).then(|| ious.iter().sum::<f64>() / ious.len() as f64),
                }
            })
            .collect::<Vec<_>>();
        let map = classes.iter().map(|c| c.ap).sum::<f64>() / classes.len() as f64;
        let confusion = ROI_CLASSES.map(|g| ROI_CLASSES.map(|d| self.confusion.get(&(g, d)).copied().unwrap_or(0)));
        DetectorMetrics {
            detector: detector.to_string(),
            volumes: self.volume_ms.len(),
            volumes_without_curve: self.failures,
            rois: self.rois,
            classes,
            map,
            needle_present_found: self.needle_found as f64 / self.needle_rois.max(1) as f64,
            needle_present_found_any_box: self.needle_found_any_box as f64 / self.needle_rois.max(1) as f64,
            confusion,
            ms_per_roi: self.detector_ms / self.rois.max(1) as f64,
            ms_per_volume_median: stats::median(&self.volume_ms).unwrap_or(f64::NAN),
            ms_per_volume_max: stats::quantile(&self.volume_ms, 1.0).unwrap_or(f64::NAN),
            detector_ms_per_volume: self.detector_ms / self.volume_ms.len().max(1) as f64,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ClassMetrics {
    pub class: &'static str,
    pub rois: usize,
    pub ap: f64,
    pub recall: f64,
    pub mean_iou: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct DetectorMetrics {
    pub detector: String,
    pub volumes: usize,
    pub volumes_without_curve: usize,
    pub rois: usize,
    pub classes: Vec<ClassMetrics>,
    pub map: f64,
    /// ROIs holding a needle in which a needle box (either class) overlaps it by ≥ the IoU
    /// threshold.
    pub needle_present_found: f64,
    /// … in which a needle is reported at all.
    pub needle_present_found_any_box: f64,
    /// Rows: true NN / NAR / NUR; columns: detected.
    pub confusion: [[usize; 3]; 3],
    /// Stage 3 (crop + classify) per ROI.
    pub ms_per_roi: f64,
    pub detector_ms_per_volume: f64,
    /// The whole of `detect_deformed` per volume.
    pub ms_per_volume_median: f64,
    pub ms_per_volume_max: f64,
}

impl DetectorMetrics {
    /// One class's figures (`classes` is in [`ROI_CLASSES`] order).
    pub fn class(&self, class: RoiClass) -> &ClassMetrics {
        &self.classes[ROI_CLASSES.iter().position(|&c| c == class).unwrap_or(0)]
    }

    pub fn ap(&self, class: RoiClass) -> f64 {
        self.class(class).ap
    }
}

/// Run `detectors` on each scene's volume and score them.
pub fn score_scenes(
    scenes: impl Iterator<Item = Result<DeformedScene, AccuracyError>>,
    detectors: &[(&str, RoiDetector)],
    opts: &DeformedOptions,
    progress: &mut dyn FnMut(),
) -> Result<Vec<DetectorMetrics>, AccuracyError> {
    let mut tallies: Vec<DetectionTally> = detectors.iter().map(|_| DetectionTally::default()).collect();
    for scene in scenes {
        let scene = scene?;
        let volume = scene.render()?;
        let truth = scene.truth()?;
        let r = scene.model.radius_at(0.0);
        for ((_, detector), tally) in detectors.iter().zip(tallies.iter_mut()) {
            match detect_deformed(&volume, &scene.model, opts, *detector) {
                Ok(result) => tally.add(&truth, &result, scene.scanner.voxel_size(), r),
                Err(_) => tally.failures += 1,
            }
        }
        progress();
    }
    Ok(detectors.iter().zip(&tallies).map(|((name, _), t)| t.metrics(name)).collect())
}

/// Markdown table of detectors side by side with the thesis's Table 6.2 (RetinaNet, ex vivo,
/// γ 2.5 α 0.75, IoU 0.5).
pub fn deformed_markdown(metrics: &[DetectorMetrics]) -> String {
    let thesis = [("NN", 0.9931), ("NAR", 0.9770), ("NUR", 0.9201)];
    let mut out = String::from("| class | ROIs |");
    for m in metrics {
        out += &format!(" {} AP / recall / mean IoU |", m.detector);
    }
    out += " thesis AP |\n|---|---|";
    out += &"---|".repeat(metrics.len() + 1);
    out += "\n";
    for (k, (name, t)) in thesis.iter().enumerate() {
        out += &format!("| {name} | {} |", metrics.first().map_or(0, |m| m.classes[k].rois));
        for m in metrics {
            let c = &m.classes[k];
            out += &format!(" {:.3} / {:.3} / {} |", c.ap, c.recall, c.mean_iou.map_or("–".into(), |v| format!("{v:.3}")));
        }
        out += &format!(" {t:.4} |\n");
    }
    out += "| mAP | |";
    for m in metrics {
        out += &format!(" {:.3} |", m.map);
    }
    out += " 0.9708 |\n| needle present found (IoU ≥ 0.55 / any box) | |";
    for m in metrics {
        out += &format!(" {:.4} / {:.4} |", m.needle_present_found, m.needle_present_found_any_box);
    }
    out += " 0.992 |\n| ms per ROI / per volume (stage 3) / per volume (all, median) | |";
    for m in metrics {
        out += &format!(" {:.2} / {:.1} / {:.1} |", m.ms_per_roi, m.detector_ms_per_volume, m.ms_per_volume_median);
    }
    out += " – / 33.8 (Titan X) |\n";
    out
}
