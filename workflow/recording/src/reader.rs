//! Reading a recording back: the data behind `subretinal replay FILE`, the evidence report and
//! the recording tests. Reads finished files through their summary section and, when there is
//! none (a killed process), recovers every complete chunk before the damage.

use super::events::{FaultRecord, TransitionRecord, TripRecord};
use super::writer::topics;
use super::{base64, RecordingError, Result};
use mcap::records::Record;
use serde::Deserialize;
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

mod interpret;

use interpret::interpret;

/// How much of the per-cycle data to keep.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadOptions {
    /// Keep every n-th cycle in [`CycleSeries`] (1 keeps all).
    pub cycle_stride: usize,
}

impl Default for ReadOptions {
    fn default() -> Self {
        Self { cycle_stride: 1 }
    }
}

/// One channel of the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    pub topic: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    /// Messages read from the data section.
    pub message_count: u64,
    pub first_log_time: Option<u64>,
    pub last_log_time: Option<u64>,
}

/// One perception estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimateEntry {
    pub t: f64,
    pub volume_seq: u64,
    /// Signed tip depth below the ILM (m); `None` when rejected or unknown.
    pub depth: Option<f64>,
    pub rpe_margin: Option<f64>,
    pub confidence: f64,
    /// The rejection, as its kind (and detail), when the volume supported no estimate.
    pub rejected: Option<String>,
    pub source: String,
}

/// The per-cycle series (every `stride`-th cycle; NaN where the file has null).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CycleSeries {
    pub stride: usize,
    /// Cycles in the file (before decimation).
    pub total: u64,
    pub cycle: Vec<u64>,
    pub t: Vec<f64>,
    pub d_rcm: Vec<f64>,
    pub true_depth: Vec<f64>,
    pub predicted_depth: Vec<f64>,
    /// Ground truth: the tip's distance above the RPE, and d_rcm (m; the simulator's).
    pub true_rpe_margin: Vec<f64>,
    pub true_d_rcm: Vec<f64>,
    pub tip_speed: Vec<f64>,
    /// Cycles with the safety gate holding, and with a trip latched (all cycles counted).
    pub gate_held_cycles: u64,
    pub tripped_cycles: u64,
    pub max_d_rcm: f64,
    pub max_tip_speed: f64,
}

/// A span of time spent in one workflow phase.
#[derive(Debug, Clone, PartialEq)]
pub struct PhaseSpan {
    pub name: String,
    pub start: f64,
    pub end: f64,
}

/// Point clouds of one channel.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PointCloudInfo {
    pub messages: u64,
    /// Points in the last cloud (decoded from its base64 data).
    pub last_points: usize,
    /// Clouds whose data did not decode to whole float32 x, y, z points.
    pub malformed: u64,
}

/// The file's summary-section statistics.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct SummaryStats {
    pub message_count: u64,
    pub channel_message_counts: BTreeMap<String, u64>,
    pub message_start_time: u64,
    pub message_end_time: u64,
    pub chunk_count: u32,
    pub metadata_count: u32,
}

/// Everything `read_recording` extracts.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RecordingContents {
    pub path: PathBuf,
    pub channels: BTreeMap<String, ChannelInfo>,
    /// Metadata records by name ("run": scenario, limits, robot, seed, commit, perception;
    /// "recorder": dropped events, finish reason).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub transitions: Vec<TransitionRecord>,
    pub trips: Vec<TripRecord>,
    pub faults: Vec<FaultRecord>,
    pub estimates: Vec<EstimateEntry>,
    pub cycles: CycleSeries,
    /// Phases as the cycles labelled them (first and last cycle of each run of one label).
    pub cycle_phases: Vec<PhaseSpan>,
    pub point_clouds: BTreeMap<String, PointCloudInfo>,
    pub scene_updates: u64,
    /// The `/summary` message (the run's summary JSON), if present.
    pub summary: Option<Value>,
    /// The summary section's statistics; `None` when the file was not finished.
    pub summary_stats: Option<SummaryStats>,
    /// Why reading stopped early (a truncated or damaged file); `None` for a complete file.
    pub truncated: Option<String>,
    /// Topics whose log times decrease somewhere in file order.
    pub non_monotonic: Vec<String>,
    /// Messages whose JSON could not be interpreted (counted, not fatal).
    pub undecodable: u64,
}

impl RecordingContents {
    /// A finished file: summary section present and the data section read to its end.
    pub fn is_complete(&self) -> bool {
        self.truncated.is_none() && self.summary_stats.is_some()
    }

    pub fn message_count(&self, topic: &str) -> u64 {
        self.channels.get(topic).map_or(0, |c| c.message_count)
    }

    /// Depth of the last perception estimate that had one (m).
    pub fn last_estimate_depth(&self) -> Option<(f64, f64)> {
        self.estimates.iter().rev().find_map(|e| e.depth.map(|d| (e.t, d)))
    }

    /// The final depth the summary reports (m): `final_depth_m`, or `final_depth_um` / 1e6,
    /// or `final_depth` (m), searched at any nesting level.
    pub fn summary_final_depth(&self) -> Option<f64> {
        self.summary.as_ref().and_then(find_final_depth)
    }

    /// Phases from the workflow transitions (each phase runs until the next transition; the
    /// last until the end of the recording); from the cycles' labels when there are none.
    pub fn phases(&self) -> Vec<PhaseSpan> {
        if self.transitions.is_empty() {
            return self.cycle_phases.clone();
        }
        let end = self.end_time();
        let mut spans = Vec::with_capacity(self.transitions.len() + 1);
        let first = &self.transitions[0];
        let start = self.cycles.t.first().copied().unwrap_or(0.0).min(first.t);
        if !first.from.is_empty() {
            spans.push(PhaseSpan { name: first.from.clone(), start, end: first.t });
        }
        for (i, tr) in self.transitions.iter().enumerate() {
            let until = self.transitions.get(i + 1).map_or(end.max(tr.t), |next| next.t);
            spans.push(PhaseSpan { name: tr.to.clone(), start: tr.t, end: until });
        }
        spans
    }

    /// The latest log time in the data (s).
    pub fn end_time(&self) -> f64 {
        self.channels.values().filter_map(|c| c.last_log_time).max().map_or(0.0, |ns| ns as f64 * 1e-9)
    }
}

fn find_final_depth(value: &Value) -> Option<f64> {
    match value {
        Value::Object(map) => {
            if let Some(v) = map.get("final_depth_m").and_then(Value::as_f64) {
                return Some(v);
            }
            if let Some(v) = map.get("final_depth_um").and_then(Value::as_f64) {
                return Some(v * 1e-6);
            }
            if let Some(v) = map.get("final_depth").and_then(Value::as_f64) {
                return Some(v);
            }
            map.values().find_map(find_final_depth)
        }
        Value::Array(items) => items.iter().find_map(find_final_depth),
        _ => None,
    }
}

/// True when every channel's log times never decrease in file order (the recorder guarantees
/// it; the check is for files from elsewhere and for the tests).
pub fn check_monotonic_log_times(contents: &RecordingContents) -> bool {
    contents.non_monotonic.is_empty()
}

/// Read a recording with default options.
pub fn read_recording(path: &Path) -> Result<RecordingContents> {
    read_recording_with(path, ReadOptions::default())
}

#[derive(Deserialize)]
struct SafetyRow {
    cycle: u64,
    t: f64,
    d_rcm: Option<f64>,
    tip_speed: Option<f64>,
    predicted_depth: Option<f64>,
    true_depth: Option<f64>,
    #[serde(default)]
    true_rpe_margin: Option<f64>,
    #[serde(default)]
    true_d_rcm: Option<f64>,
    gate_held: bool,
    tripped: bool,
}

#[derive(Deserialize)]
struct StateRow<'a> {
    t: f64,
    #[serde(borrow)]
    phase: std::borrow::Cow<'a, str>,
}

#[derive(Deserialize)]
struct TransitionRow {
    t: f64,
    from: String,
    to: String,
    reason: String,
}

#[derive(Deserialize)]
struct TripRow {
    t: f64,
    cycle: u64,
    requirement: safety::RequirementId,
    measured: Option<f64>,
    limit: Option<f64>,
    message: String,
}

#[derive(Deserialize)]
struct FaultRow {
    t: f64,
    id: String,
    params: String,
}

#[derive(Deserialize)]
struct EstimateRow {
    t: f64,
    #[serde(default)]
    volume_seq: u64,
    depth: Option<f64>,
    rpe_margin: Option<f64>,
    #[serde(default)]
    confidence: f64,
    rejected: Option<Value>,
    #[serde(default)]
    source: Value,
}

#[derive(Deserialize)]
struct CloudRow {
    #[serde(default)]
    point_stride: usize,
    data: String,
}

/// Read a recording: its channels, metadata, the events and series the replay needs.
pub fn read_recording_with(path: &Path, options: ReadOptions) -> Result<RecordingContents> {
    let bytes = std::fs::read(path).map_err(|source| RecordingError::File { action: "read", path: path.to_path_buf(), source })?;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(RecordingError::NotARecording { path: path.to_path_buf() });
    }
    let stride = options.cycle_stride.max(1);
    let mut out = RecordingContents { path: path.to_path_buf(), ..RecordingContents::default() };
    out.cycles.stride = stride;

    let mut schemas: HashMap<u16, (String, String)> = HashMap::new();
    let mut channels: HashMap<u16, String> = HashMap::new();
    let mut saw_data_end = false;
    let mut last_phase: Option<PhaseSpan> = None;
    let mut records = super::bounded_records::BoundedRecords::new(&bytes);
    for record in records.by_ref() {
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                out.truncated = Some(format!("stopped at damaged or incomplete data: {e}"));
                break;
            }
        };
        match record {
            Record::Schema { header, .. } => {
                schemas.insert(header.id, (header.name, header.encoding));
            }
            Record::Channel(ch) => {
                let (schema_name, schema_encoding) = schemas.get(&ch.schema_id).cloned().unwrap_or_default();
                out.channels.entry(ch.topic.clone()).or_insert_with(|| ChannelInfo {
                    topic: ch.topic.clone(),
                    schema_name,
                    schema_encoding,
                    message_encoding: ch.message_encoding.clone(),
                    message_count: 0,
                    first_log_time: None,
                    last_log_time: None,
                });
                channels.insert(ch.id, ch.topic);
            }
            Record::Metadata(m) => {
                out.metadata.insert(m.name, m.metadata);
            }
            Record::DataEnd(_) => {
                saw_data_end = true;
                break;
            }
            Record::Message { header, data } => {
                let Some(topic) = channels.get(&header.channel_id) else {
                    out.undecodable += 1;
                    continue;
                };
                if let Some(info) = out.channels.get_mut(topic) {
                    if info.last_log_time.is_some_and(|last| header.log_time < last) && !out.non_monotonic.contains(topic) {
                        out.non_monotonic.push(topic.clone());
                    }
                    info.message_count += 1;
                    info.first_log_time.get_or_insert(header.log_time);
                    info.last_log_time = Some(header.log_time);
                }
                let ok = interpret(&mut out, topic, &data, &mut last_phase);
                if !ok {
                    out.undecodable += 1;
                }
            }
            _ => {}
        }
    }
    if let Some(span) = last_phase {
        out.cycle_phases.push(span);
    }
    if out.truncated.is_none() && !saw_data_end {
        out.truncated = Some("the file ends before its data-end record (recording did not finish)".into());
    }
    if saw_data_end && bytes.len() >= 2 * mcap::MAGIC.len() && bytes.ends_with(mcap::MAGIC) {
        out.summary_stats = summary_statistics(records, &channels);
    }
    Ok(out)
}

/// The summary section's statistics, read on through the same bounded records to the end magic;
/// a damaged or cut summary section only loses them (the file is then not complete).
fn summary_statistics(records: super::bounded_records::BoundedRecords<'_>, channels: &HashMap<u16, String>) -> Option<SummaryStats> {
    let mut statistics = None;
    for record in records {
        match record {
            Ok(Record::Statistics(stats)) => statistics = Some(stats),
            Ok(_) => {}
            Err(_) => return None,
        }
    }
    let stats = statistics?;
    Some(SummaryStats {
        message_count: stats.message_count,
        channel_message_counts: stats
            .channel_message_counts
            .iter()
            .map(|(id, n)| (channels.get(id).cloned().unwrap_or_else(|| format!("#{id}")), *n))
            .collect(),
        message_start_time: stats.message_start_time,
        message_end_time: stats.message_end_time,
        chunk_count: stats.chunk_count,
        metadata_count: stats.metadata_count,
    })
}

fn finite(v: Option<f64>) -> f64 {
    v.unwrap_or(f64::NAN)
}

fn um(m: f64) -> String {
    if m.is_finite() {
        format!("{:.1} µm", m * 1e6)
    } else {
        "n/a".into()
    }
}

/// The timeline of a recording as text (what `subretinal replay FILE` prints).
pub fn replay_text(contents: &RecordingContents) -> String {
    let mut s = String::new();
    let status = match &contents.truncated {
        None if contents.summary_stats.is_some() => "complete".to_string(),
        None => "no summary section".to_string(),
        Some(why) => format!("TRUNCATED ({why})"),
    };
    let _ = writeln!(s, "recording {}: {status}", contents.path.display());
    if let Some(run) = contents.metadata.get("run") {
        let get = |k: &str| run.get(k).map_or("?", String::as_str);
        let _ = writeln!(s, "scenario {}  seed {}  commit {}  perception {}", get("scenario_name"), get("seed"), get("commit"), get("perception"));
    }
    if let Some(rec) = contents.metadata.get("recorder") {
        let get = |k: &str| rec.get(k).map_or("?", String::as_str);
        let _ = writeln!(s, "recorder: finished by {}, {} events dropped", get("finished_by"), get("dropped"));
    }
    let total: u64 = contents.channels.values().map(|c| c.message_count).sum();
    if contents.truncated.is_some() {
        let _ = writeln!(s, "recovered {total} messages up to t = {:.3} s (every complete chunk before the damage)", contents.end_time());
    }
    let _ = writeln!(s, "{} messages on {} channels over {:.3} s", total, contents.channels.len(), contents.end_time());
    for c in contents.channels.values() {
        let _ = writeln!(s, "  {:<28} {:<32} {:>9}", c.topic, c.schema_name, c.message_count);
    }
    let _ = writeln!(s, "phases:");
    for p in contents.phases() {
        let _ = writeln!(s, "  {:<20} {:>10.3} s .. {:>10.3} s  ({:.3} s)", p.name, p.start, p.end, p.end - p.start);
    }
    if !contents.transitions.is_empty() {
        let _ = writeln!(s, "transitions:");
        for t in &contents.transitions {
            let _ = writeln!(s, "  {:>10.3} s  {} -> {}  ({})", t.t, t.from, t.to, t.reason);
        }
    }
    let _ = writeln!(s, "trips: {}", contents.trips.len());
    for t in &contents.trips {
        let _ = writeln!(s, "  {:>10.3} s  cycle {}  {}  measured {:.6e}  limit {:.6e}  {}", t.t, t.cycle, t.requirement, t.measured, t.limit, t.message);
    }
    let _ = writeln!(s, "faults: {}", contents.faults.len());
    for f in &contents.faults {
        let _ = writeln!(s, "  {:>10.3} s  {}  {}", f.t, f.id, f.params);
    }
    let c = &contents.cycles;
    if c.total > 0 {
        let _ = writeln!(
            s,
            "cycles: {}  max d_rcm {}  max tip speed {:.3} mm/s  gate held {}  tripped {}",
            c.total,
            um(c.max_d_rcm),
            c.max_tip_speed * 1e3,
            c.gate_held_cycles,
            c.tripped_cycles
        );
        if let Some(d) = c.true_depth.iter().rev().find(|d| d.is_finite()) {
            let _ = writeln!(s, "final true depth (simulator): {}", um(*d));
        }
    }
    let rejected = contents.estimates.iter().filter(|e| e.rejected.is_some()).count();
    let _ = writeln!(s, "perception: {} estimates, {} rejected", contents.estimates.len(), rejected);
    match contents.last_estimate_depth() {
        Some((t, d)) => {
            let _ = writeln!(s, "final depth (last estimate, t = {t:.3} s): {}", um(d));
        }
        None => {
            let _ = writeln!(s, "final depth (last estimate): none");
        }
    }
    for (topic, pc) in &contents.point_clouds {
        let _ = writeln!(s, "point clouds {topic}: {} (last {} points)", pc.messages, pc.last_points);
    }
    match (&contents.summary, contents.summary_final_depth()) {
        (Some(summary), depth) => {
            let outcome = summary.get("outcome").and_then(Value::as_str).unwrap_or("?");
            let _ = writeln!(s, "summary: outcome {outcome}, final depth {}", depth.map_or("n/a".to_string(), um));
        }
        (None, _) => {
            let _ = writeln!(s, "summary: none");
        }
    }
    if !contents.non_monotonic.is_empty() {
        let _ = writeln!(s, "WARNING: log times decrease on {}", contents.non_monotonic.join(", "));
    }
    if contents.undecodable > 0 {
        let _ = writeln!(s, "WARNING: {} messages could not be interpreted", contents.undecodable);
    }
    s
}
