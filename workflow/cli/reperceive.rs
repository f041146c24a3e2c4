//! `subretinal reperceive RUN.mcap [--out DIR] [--needle NAME]`: the perception pipeline run
//! again on the volumes a run recorded (`run --record-volumes`), compared with the estimates
//! the run made.
//!
//! The recorded volumes reach the image pipeline through the OCT replay device
//! (`devices::ReplayOct`, fed one volume at a time as the recording is read), each with the
//! inputs recorded beside it — the scan's metadata, the workflow's knowledge (the OCT frame, the
//! encoder track and prediction), the injected perception faults — and no ground truth. The
//! estimator is set up as the run's was (its scenario from the recording's metadata), so on the
//! same commit every estimate comes out identical; on another commit, or with another `--needle`, the table shows
//! per volume how the tip, the depth and the rejections changed. An engine-side fault that edits
//! estimates after perception (`calibration.outliers`) shows as a difference too.

use crate::estimator::{AcquisitionInputs, Estimator, ScanOrder};
use crate::image_estimator::{ImageEstimator, ImagePipeline};
use crate::recording::messages::visit_messages;
use crate::recording::{base64_decode, topics, RecordingError};
use crate::report::plots::{line_chart, RefLine, Series};
use crate::scenario::PerceptionMode;
use anyhow::{bail, Context, Result};
use devices::{Acquisition, EyeModel, EyeParams, ReplayOct, ScanPattern, ScanRequest};
use perception::{PerceptionResult, Volume, VolumeMeta};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// One recorded volume's estimate, as recorded and as re-perceived.
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeRow {
    pub volume_seq: u64,
    /// When the estimate was due (s, run clock).
    pub t: f64,
    /// `None` when the recording has no estimate of this volume.
    pub recorded: Option<PerceptionResult>,
    pub replayed: PerceptionResult,
}

impl VolumeRow {
    pub fn identical(&self) -> bool {
        self.recorded.as_ref() == Some(&self.replayed)
    }

    /// Re-perceived minus recorded depth (m); `None` unless both have one.
    pub fn depth_change(&self) -> Option<f64> {
        Some(self.replayed.depth? - self.recorded.as_ref()?.depth?)
    }

    /// Distance between the two tips (m); `None` unless both have one.
    pub fn tip_change(&self) -> Option<f64> {
        Some((self.replayed.tip? - self.recorded.as_ref()?.tip?).norm())
    }
}

/// A re-perception of one recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Reperception {
    pub rows: Vec<VolumeRow>,
    /// The commit the recording was made on, and this one.
    pub recorded_commit: String,
    pub commit: String,
    pub needle: String,
    /// The run's target depth below the ILM (m).
    pub target_depth: f64,
}

impl Reperception {
    pub fn identical(&self) -> usize {
        self.rows.iter().filter(|r| r.identical()).count()
    }
}

/// The `/oct/volume` message (see `recording::writer::oct`).
#[derive(Deserialize)]
struct VolumeMessage {
    volume_seq: u64,
    acquired_at: f64,
    acquisition_time: f64,
    dims: [usize; 3],
    voxel_size: [f64; 3],
    scan_range: [f64; 3],
    distortion: Option<perception::Distortion>,
    encoding: String,
    data: String,
    inputs: RecordedInputs,
}

/// The inputs beside a recorded volume: as this version records them, or as recordings made
/// before the scan metadata was recorded (`reperceive` compares across commits).
#[derive(Deserialize)]
#[serde(untagged)]
enum RecordedInputs {
    Current(AcquisitionInputs),
    /// Without the scan's metadata: the scan pattern is the planned one of the run's eye.
    Flat(FlatInputs),
}

/// The inputs of a recording that kept them as one flat record.
#[derive(Deserialize)]
struct FlatInputs {
    volume_seq: u64,
    acquired_at: f64,
    produced_at: f64,
    t_wo: nalgebra::Isometry3<f64>,
    predicted_tip_o: Option<nalgebra::Vector3<f64>>,
    encoder: Option<crate::estimator::EncoderTrack>,
    depth_bias: f64,
    wrong_needle: bool,
}

impl FlatInputs {
    /// These inputs with the scan's metadata filled in from the volume message's and the run's
    /// `plan`.
    fn complete(
        self,
        dims: [usize; 3],
        acquisition_time: f64,
        scan_range: [f64; 3],
        distortion: Option<perception::Distortion>,
        plan: &EyeModel,
    ) -> AcquisitionInputs {
        let pattern = crate::control_core::scan_plan::planned_scan(plan, &self.t_wo, dims);
        AcquisitionInputs {
            scan: devices::ScanMetadata {
                sequence: self.volume_seq,
                started_at: self.acquired_at - acquisition_time,
                ended_at: self.acquired_at,
                scan_range,
                pattern_in_o: pattern.pattern_in_o,
                distortion,
            },
            knowledge: crate::estimator::WorkflowKnowledge { t_wo: self.t_wo, predicted_tip_o: self.predicted_tip_o, encoder: self.encoder },
            faults: devices::PerceptionFaults { depth_bias: self.depth_bias, wrong_needle: self.wrong_needle },
            produced_at: self.produced_at,
        }
    }
}

/// The recorded acquisition of one `/oct/volume` message and the pipeline's inputs beside it;
/// `plan` is the run's eye, for a recording without the scan pattern.
fn decode_volume(body: &[u8], plan: &EyeModel) -> Result<(Acquisition, AcquisitionInputs), String> {
    let m: VolumeMessage = serde_json::from_slice(body).map_err(|e| format!("not a volume message: {e}"))?;
    let inputs = match m.inputs {
        RecordedInputs::Current(inputs) => inputs,
        RecordedInputs::Flat(flat) => flat.complete(m.dims, m.acquisition_time, m.scan_range, m.distortion, plan),
    };
    if m.encoding != "zstd" {
        return Err(format!("volume {}: encoding {:?}, expected \"zstd\"", m.volume_seq, m.encoding));
    }
    let expected = m
        .dims
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .filter(|&n| n > 0 && n <= 1 << 31)
        .ok_or(format!("volume {}: dimensions {:?}", m.volume_seq, m.dims))?;
    let compressed = base64_decode(&m.data).ok_or(format!("volume {}: data is not base64", m.volume_seq))?;
    let data = zstd::bulk::decompress(&compressed, expected).map_err(|e| format!("volume {}: {e}", m.volume_seq))?;
    if data.len() != expected {
        return Err(format!("volume {}: {} bytes for dimensions {:?}", m.volume_seq, data.len(), m.dims));
    }
    let meta =
        VolumeMeta { distortion: m.distortion, scan_range: m.scan_range, acquired_at: m.acquired_at, acquisition_time: m.acquisition_time, ground_truth: None };
    let volume = Volume { dims: m.dims, voxel_size: m.voxel_size, data, meta };
    Ok((Acquisition::new(volume, inputs.scan).0, inputs))
}

/// The scan order that made a recorded acquisition, from the inputs recorded with it.
fn recorded_order(acquisition: &Acquisition, inputs: &AcquisitionInputs) -> ScanOrder {
    let scan = &inputs.scan;
    let pattern = ScanPattern { dims: acquisition.volume().dims, scan_range: scan.scan_range, pattern_in_o: scan.pattern_in_o };
    ScanOrder {
        request: ScanRequest { sequence: scan.sequence, pattern, started_at: scan.started_at, ended_at: scan.ended_at },
        knowledge: inputs.knowledge,
        faults: inputs.faults,
        due: inputs.produced_at,
    }
}

/// Run the pipeline again on `path`'s recorded volumes (with `needle` instead of the run's when
/// given) and pair each result with the recorded estimate of its volume.
pub fn reperceive(path: &Path, needle: Option<&str>) -> Result<Reperception> {
    let contents = crate::recording::read_recording(path).with_context(|| format!("reading {}", path.display()))?;
    let volumes = contents.message_count(topics::OCT_VOLUME);
    if volumes == 0 {
        bail!("{} holds no OCT volumes: record the run with `subretinal run --record-volumes`", path.display());
    }
    let scenario = crate::recorded_config::recorded_scenario(&contents)?.with_context(|| format!("{}: the run metadata has no scenario", path.display()))?;
    if scenario.perception != PerceptionMode::Image {
        bail!("{}: the run used the surrogate estimator, which sees no volumes", path.display());
    }
    let run = contents.metadata.get("run").with_context(|| format!("{}: no run metadata", path.display()))?;
    let seed: u64 = run.get("seed").and_then(|s| s.parse().ok()).with_context(|| format!("{}: the run metadata has no seed", path.display()))?;
    // The run's eye, for the scan pattern of a recording that did not keep it.
    let plan = EyeModel::new(scenario.eye_params(&EyeParams::builtin()), seed);
    let needle = needle.unwrap_or(&scenario.needle).to_string();
    let o = &scenario.oct;
    let estimator = ImageEstimator::new(&needle, [o.a_scans, o.b_scans, o.depth_px]).with_context(|| format!("--needle {needle}"))?;
    let (replay_feed, replay) = ReplayOct::fed(1);
    let mut pipeline = ImagePipeline::new(Box::new(replay), estimator);

    let mut recorded: BTreeMap<u64, PerceptionResult> = BTreeMap::new();
    let mut rows = Vec::new();
    let progress = indicatif::ProgressBar::new(volumes).with_message("re-perceiving");
    progress.set_style(
        indicatif::ProgressStyle::with_template("{msg} {bar:30} {pos}/{len} volumes, {eta} left").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    visit_messages(path, &[topics::OCT_VOLUME, topics::ESTIMATES], |topic, _, body| {
        if topic == topics::ESTIMATES {
            let result: PerceptionResult = serde_json::from_slice(body)?;
            recorded.insert(result.volume_seq, result);
            return Ok(());
        }
        let (acquisition, inputs) = decode_volume(body, &plan).map_err(|e| RecordingError::Damaged(format!("{}: {e}", path.display())))?;
        let order = recorded_order(&acquisition, &inputs);
        replay_feed.send(acquisition).map_err(|_| RecordingError::Damaged("the OCT replay closed".into()))?;
        rows.push(VolumeRow { volume_seq: inputs.scan.sequence, t: inputs.produced_at, recorded: None, replayed: pipeline.estimate(&order) });
        progress.inc(1);
        Ok(())
    })?;
    progress.finish_and_clear();
    for row in &mut rows {
        row.recorded = recorded.remove(&row.volume_seq);
    }
    let recorded_commit = run.get("commit").cloned().unwrap_or_default();
    Ok(Reperception { rows, recorded_commit, commit: crate::provenance::commit_id(), needle, target_depth: scenario.target_depth() })
}

fn um(v: Option<f64>) -> String {
    v.map_or_else(|| "–".into(), |v| format!("{:.1}", v * 1e6))
}

fn rejection(r: Option<&PerceptionResult>) -> String {
    match r {
        None => "(no estimate)".into(),
        Some(r) => r.rejected.as_ref().map_or_else(|| "–".into(), |x| x.to_string()),
    }
}

/// The per-volume table (Markdown) of the volumes whose estimate changed, or all with `all`.
pub fn difference_table(reperception: &Reperception, all: bool) -> String {
    let mut out = String::from("| volume | t (s) | depth recorded (µm) | depth now (µm) | Δ depth (µm) | Δ tip (µm) | rejected, recorded | rejected, now |\n|---:|---:|---:|---:|---:|---:|---|---|\n");
    for row in reperception.rows.iter().filter(|r| all || !r.identical()) {
        let _ = writeln!(
            out,
            "| {} | {:.3} | {} | {} | {} | {} | {} | {} |",
            row.volume_seq,
            row.t,
            um(row.recorded.as_ref().and_then(|r| r.depth)),
            um(row.replayed.depth),
            um(row.depth_change()),
            um(row.tip_change()),
            rejection(row.recorded.as_ref()),
            rejection(Some(&row.replayed)),
        );
    }
    out
}

/// Depth against time, as recorded and as re-perceived, with the target (SVG).
pub fn depth_plot(reperception: &Reperception) -> String {
    let series = |name: &str, pick: &dyn Fn(&VolumeRow) -> Option<f64>| Series {
        name: name.into(),
        points: reperception.rows.iter().filter_map(|r| Some((r.t, pick(r)? * 1e6))).collect(),
    };
    let recorded = series("recorded", &|r| r.recorded.as_ref()?.depth);
    let replayed = series(&format!("re-perceived ({})", reperception.needle), &|r| r.replayed.depth);
    let refs = [RefLine { label: "target".into(), y: reperception.target_depth * 1e6 }];
    line_chart("reperceive-depth", "Tip depth below the ILM, recorded and re-perceived", "run time (s)", "depth (µm)", &[recorded, replayed], &refs, true)
}

/// The image pipeline on a folder of NIfTI scans (`devices::ReplayOct::from_folder`: in file-name
/// order, each with its sidecars) with the `needle` model (default 30G). A folder holds no
/// workflow knowledge: no encoder track or prediction, `T_WO` the identity; the pipeline's state
/// (the retina's reference, a microcannula's calibration) carries from scan to scan.
pub fn perceive_folder(folder: &Path, needle: Option<&str>) -> Result<Vec<PerceptionResult>> {
    let replay = ReplayOct::from_folder(folder)?;
    let scans = replay.scans_left().unwrap_or(0);
    // The estimator is sized by the first scan, read once more here for its header.
    let first = replay.next_file().with_context(|| format!("{}: no volumes", folder.display()))?;
    let dims = perception::io::read_nifti(first).with_context(|| format!("reading {}", first.display()))?.dims;
    let needle = needle.unwrap_or("30g");
    let estimator = ImageEstimator::new(needle, dims).with_context(|| format!("--needle {needle}"))?;
    let mut pipeline = ImagePipeline::new(Box::new(replay), estimator);
    let knowledge = crate::estimator::WorkflowKnowledge { t_wo: nalgebra::Isometry3::identity(), predicted_tip_o: None, encoder: None };
    let mut results = Vec::with_capacity(scans);
    for k in 0..scans {
        // The replay reports each scan's own metadata; the request only asks for the next.
        let pattern = ScanPattern { dims, scan_range: devices::oct::SCAN_RANGE_3MM, pattern_in_o: nalgebra::Isometry3::identity() };
        let request = ScanRequest { sequence: k as u64 + 1, pattern, started_at: 0.0, ended_at: 0.0 };
        let order = ScanOrder { request, knowledge, faults: devices::PerceptionFaults::default(), due: 0.0 };
        let result = pipeline.estimate(&order);
        if let Some(perception::Rejection::NoAcquisition(reason)) = &result.rejected {
            bail!("{}: scan {}: {reason}", folder.display(), k + 1);
        }
        results.push(result);
    }
    Ok(results)
}

/// The `reperceive FOLDER` table: one row per scan.
pub fn folder_table(results: &[PerceptionResult]) -> String {
    let mut out = String::from("| scan | acquired at (s) | tip x, y, z (mm, frame O) | depth (µm) | confidence | rejected |\n|---:|---:|---|---:|---:|---|\n");
    for r in results {
        let tip = r.tip.map_or_else(|| "–".into(), |t| format!("{:.3}, {:.3}, {:.3}", t.x * 1e3, t.y * 1e3, t.z * 1e3));
        let rejected = r.rejected.as_ref().map_or_else(|| "–".into(), |x| x.to_string());
        let _ = writeln!(out, "| {} | {:.3} | {} | {} | {:.2} | {} |", r.volume_seq, r.acquired_at, tip, um(r.depth), r.confidence, rejected);
    }
    out
}

/// The `reperceive` subcommand: prints the comparison, writes `DIR/reperceive.md` (every
/// volume) and `DIR/reperceive.svg` with `--out`.
pub fn reperceive_cli(recording: &Path, out: Option<&Path>, needle: Option<&str>) -> Result<()> {
    if recording.is_dir() {
        let results = perceive_folder(recording, needle)?;
        let table = folder_table(&results);
        print!("{table}");
        let located = results.iter().filter(|r| r.rejected.is_none()).count();
        println!("{}: {} scans, {} localized", recording.display(), results.len(), located);
        if let Some(dir) = out {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let path = dir.join("reperceive.md");
            std::fs::write(&path, &table).with_context(|| format!("writing {}", path.display()))?;
            println!("table: {}", path.display());
        }
        return Ok(());
    }
    let r = reperceive(recording, needle)?;
    let same_commit = r.recorded_commit == r.commit;
    println!(
        "{}: {} volumes re-perceived with the {} needle on commit {} (recorded on {}): {} identical, {} changed",
        recording.display(),
        r.rows.len(),
        r.needle,
        r.commit,
        r.recorded_commit,
        r.identical(),
        r.rows.len() - r.identical()
    );
    if r.identical() < r.rows.len() {
        print!("{}", difference_table(&r, false));
        if same_commit && needle.is_none() {
            println!("note: the same commit changed estimates; a dirty tree or an engine-side fault (calibration.outliers) does that");
        }
    }
    if let Some(dir) = out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let table = dir.join("reperceive.md");
        std::fs::write(&table, difference_table(&r, true)).with_context(|| format!("writing {}", table.display()))?;
        let plot = dir.join("reperceive.svg");
        std::fs::write(&plot, depth_plot(&r)).with_context(|| format!("writing {}", plot.display()))?;
        println!("table: {}\nplot: {}", table.display(), plot.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A volume message as recordings made before the scan metadata kept it (one flat record of
    /// inputs) decodes with the scan's metadata filled in: the times from the message, the
    /// pattern the planned one of the run's eye.
    #[test]
    fn a_flat_inputs_record_decodes_with_the_planned_scan() {
        let dims = [8usize, 4, 16];
        let plan = EyeModel::new(EyeParams::builtin(), 3);
        let t_wo = crate::control_core::engine::oct_frame(&plan, devices::oct::SCAN_RANGE_3MM);
        let data = zstd::bulk::compress(&vec![7u8; 8 * 4 * 16], 3).expect("compress");
        let body = serde_json::json!({
            "timestamp": { "sec": 1, "nsec": 0 },
            "frame_id": "oct",
            "volume_seq": 12,
            "acquired_at": 2.5,
            "acquisition_time": 0.04,
            "dims": dims,
            "voxel_size": [3e-3 / 8.0, 3e-3 / 4.0, 2e-3 / 16.0],
            "scan_range": [3e-3, 3e-3, 2e-3],
            "distortion": null,
            "inputs": {
                "volume_seq": 12, "acquired_at": 2.5, "produced_at": 2.55, "t_wo": t_wo,
                "predicted_tip_o": [1e-3, 1.5e-3, 1.2e-3], "encoder": null, "depth_bias": 2e-5, "wrong_needle": true
            },
            "encoding": "zstd",
            "data": crate::recording::base64_encode(&data),
        });
        let (acquisition, inputs) = decode_volume(body.to_string().as_bytes(), &plan).expect("decodes");
        assert_eq!(acquisition.volume().data, vec![7u8; 8 * 4 * 16]);
        assert_eq!((inputs.scan.sequence, inputs.scan.ended_at, inputs.produced_at), (12, 2.5, 2.55));
        assert!((inputs.scan.started_at - 2.46).abs() < 1e-12);
        assert_eq!(inputs.scan.pattern_in_o, crate::control_core::scan_plan::planned_scan(&plan, &t_wo, dims).pattern_in_o);
        assert_eq!(inputs.knowledge.t_wo, t_wo);
        assert_eq!(inputs.faults, devices::PerceptionFaults { depth_bias: 2e-5, wrong_needle: true });
        // A message with neither form of inputs is refused, not guessed.
        let mut broken = body.clone();
        broken["inputs"] = serde_json::json!({ "volume_seq": 12 });
        assert!(decode_volume(broken.to_string().as_bytes(), &plan).is_err());
    }
}
