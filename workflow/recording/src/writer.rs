//! The recorder: a bounded queue in front of a writer thread that owns the MCAP file.
//!
//! Why a thread and a bounded `sync_channel`: the 1 kHz control thread must never wait for a
//! disk, a compressor or an allocator. [`RecorderHandle::record`] uses `try_send`; when the
//! queue is full the event is dropped and counted, and the count ends up in the file's
//! "recorder" metadata and in [`RecordingStats`].
//!
//! Here: the options, the stats and the writer's state (events → messages → file); `handle` the
//! queue and the thread, `messages` the messages' JSON shapes, `oct` the OCT channels, `topics`
//! the channel names.

use super::events::{CycleRecord, FaultRecord, PointCloudRecord, RecordEvent, RunMetadata, SceneRecord, TransitionRecord, TripRecord};
use super::schemas::{self, MESSAGE_ENCODING, SCHEMA_ENCODING};
use super::{base64, ctrlc, RecordingError, Result};

mod handle;
mod messages;
mod oct;
pub mod topics;

use handle::{Command, Shared};
pub use handle::{Recorder, RecorderHandle, RecorderJoin, MAX_QUEUED_VOLUMES};
use mcap::records::{MessageHeader, Metadata};
use messages::*;
use serde::Serialize;
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

/// The frame every recorded pose is in: W, the eye frame (SPEC §1).
pub const FRAME: &str = "eye";
/// The frame published on `/tf` at the measured needle tip (+x along the needle axis).
pub const TIP_FRAME: &str = "needle_tip";

/// How a recorder is set up. [`Recorder::start`] uses the defaults with a given queue capacity.
#[derive(Debug, Clone, PartialEq)]
pub struct RecorderOptions {
    /// Events the queue holds before `record` starts dropping (at least 1).
    pub queue_capacity: usize,
    /// Rate of the needle's `/scene` and `/tf` updates, downsampled from the cycles (Hz).
    pub scene_rate_hz: f64,
    /// Wall-clock interval after which the current chunk is closed and the file flushed, so a
    /// killed process loses at most this much.
    pub flush_interval: Duration,
    /// Target uncompressed chunk size (bytes).
    pub chunk_size: u64,
    /// After a signal finished the file (see [`super::install_ctrlc_flush`]) exit the process
    /// with 128 + the signal's number. Set false when the caller handles the exit itself.
    pub exit_on_ctrlc: bool,
    /// Finish the file at the first SIGINT/SIGTERM. Set false when the run itself turns the
    /// first signal into a safe abort and finishes the recording afterwards, so the abort is in
    /// the file. A second signal always finishes the file at once.
    pub finish_on_ctrlc: bool,
    /// Offer every message written to a live view too (`run --live`).
    pub live: Option<crate::live::LiveTap>,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            queue_capacity: 16_384,
            scene_rate_hz: 20.0,
            flush_interval: Duration::from_secs(1),
            chunk_size: 768 * 1024,
            exit_on_ctrlc: true,
            finish_on_ctrlc: true,
            live: None,
        }
    }
}

/// Why the writer thread finished the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FinishedBy {
    /// [`RecorderHandle::finish`].
    Finish,
    /// Every handle was dropped without `finish` (abort, error, panic unwinding).
    HandlesDropped,
    /// SIGINT or SIGTERM.
    CtrlC,
    /// A write failed; the file was finished as far as possible.
    Error,
}

impl FinishedBy {
    pub fn as_str(self) -> &'static str {
        match self {
            FinishedBy::Finish => "finish",
            FinishedBy::HandlesDropped => "handles_dropped",
            FinishedBy::CtrlC => "ctrl_c",
            FinishedBy::Error => "error",
        }
    }
}

/// What the writer thread wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingStats {
    pub path: PathBuf,
    /// Messages written per channel (topic).
    pub messages: BTreeMap<String, u64>,
    pub total_messages: u64,
    /// Events the queue refused up to the moment the file was finished.
    pub dropped: u64,
    /// Events received and written (each event may give several messages).
    pub events: u64,
    /// Messages whose log time was raised to keep their channel monotonic (events from
    /// different threads can arrive slightly out of order).
    pub clamped_log_times: u64,
    pub finished_by: FinishedBy,
    /// Bytes in the finished file.
    pub bytes: u64,
}

struct ChannelSlot {
    topic: String,
    schema: &'static str,
    sequence: u32,
    last_log_time: u64,
    count: u64,
}

struct WriterState {
    /// Where every written message is offered too (the live view).
    live: Option<crate::live::LiveTap>,
    path: PathBuf,
    mcap: Option<mcap::Writer<BufWriter<File>>>,
    slots: HashMap<u16, ChannelSlot>,
    by_topic: HashMap<String, u16>,
    point_cloud_schema: u16,
    scene: SceneRecord,
    scene_period: f64,
    last_scene_t: f64,
    max_log_time: u64,
    clamped: u64,
    events: u64,
    buf: Vec<u8>,
}

impl WriterState {
    fn create(path: &Path, metadata: &RunMetadata, scene: SceneRecord, options: &RecorderOptions) -> Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| RecordingError::File { action: "create the directory of", path: path.to_path_buf(), source })?;
        }
        let file = File::create(path).map_err(|source| RecordingError::File { action: "create", path: path.to_path_buf(), source })?;
        let write_options = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("subretinal-", env!("CARGO_PKG_VERSION")))
            .chunk_size(Some(options.chunk_size.max(1024)))
            // Compress on the writer thread itself: the machine's cores belong to control.
            .compression_threads(0);
        let mut mcap = write_options.create(BufWriter::with_capacity(256 * 1024, file))?;
        let mut schema_ids = HashMap::new();
        for schema in schemas::all() {
            let id = mcap.add_schema(schema.name, SCHEMA_ENCODING, schema.text.as_bytes())?;
            schema_ids.insert(schema.name, id);
        }
        let mut slots = HashMap::new();
        let mut by_topic = HashMap::new();
        for (topic, schema) in topics::ALL {
            let schema_id = *schema_ids.get(schema).ok_or_else(|| RecordingError::Options(format!("no schema {schema}")))?;
            let id = mcap.add_channel(schema_id, topic, MESSAGE_ENCODING, &BTreeMap::new())?;
            slots.insert(id, ChannelSlot { topic: topic.to_string(), schema, sequence: 0, last_log_time: 0, count: 0 });
            by_topic.insert(topic.to_string(), id);
        }
        let point_cloud_schema = *schema_ids.get("foxglove.PointCloud").ok_or_else(|| RecordingError::Options("no PointCloud schema".into()))?;
        let run = BTreeMap::from([
            ("scenario_name".to_string(), metadata.scenario_name.clone()),
            ("scenario_toml".to_string(), metadata.scenario_toml.clone()),
            ("limits_toml".to_string(), metadata.limits_toml.clone()),
            ("robot_toml".to_string(), metadata.robot_toml.clone()),
            ("seed".to_string(), metadata.seed.to_string()),
            ("commit".to_string(), metadata.commit.clone()),
            ("perception".to_string(), metadata.perception.clone()),
        ]);
        mcap.write_metadata(&Metadata { name: "run".into(), metadata: run })?;
        let mut state = WriterState {
            path: path.to_path_buf(),
            mcap: Some(mcap),
            slots,
            by_topic,
            point_cloud_schema,
            scene,
            scene_period: 1.0 / options.scene_rate_hz,
            last_scene_t: f64::NEG_INFINITY,
            max_log_time: 0,
            clamped: 0,
            events: 0,
            buf: Vec::with_capacity(4096),
            live: options.live.clone(),
        };
        state.write_static_scene()?;
        // Make the header, metadata and scene durable before the run starts.
        state.flush()?;
        Ok(state)
    }

    fn writer(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>> {
        self.mcap.as_mut().ok_or_else(|| RecordingError::Writer("recording already finished".into()))
    }

    fn channel(&self, topic: &str) -> Result<u16> {
        self.by_topic.get(topic).copied().ok_or_else(|| RecordingError::Writer(format!("no channel {topic}")))
    }

    /// Write `self.buf` on `channel` at `t_ns` (None: the channel's last time), keeping the
    /// channel's log times monotonic.
    fn emit(&mut self, channel: u16, t_ns: Option<u64>) -> Result<u64> {
        let slot = self.slots.get_mut(&channel).ok_or_else(|| RecordingError::Writer(format!("unknown channel id {channel}")))?;
        let wanted = t_ns.unwrap_or(slot.last_log_time);
        let log_time = wanted.max(slot.last_log_time);
        if log_time != wanted {
            self.clamped += 1;
        }
        slot.last_log_time = log_time;
        slot.sequence = slot.sequence.wrapping_add(1);
        slot.count += 1;
        let header = MessageHeader { channel_id: channel, sequence: slot.sequence, log_time, publish_time: log_time };
        self.max_log_time = self.max_log_time.max(log_time);
        let mcap = self.mcap.as_mut().ok_or_else(|| RecordingError::Writer("recording already finished".into()))?;
        mcap.write_to_known_channel(&header, &self.buf)?;
        if let Some(live) = &self.live {
            live.offer(&slot.topic, slot.schema, log_time, &self.buf);
        }
        Ok(log_time)
    }

    fn emit_json<T: Serialize>(&mut self, topic: &str, t_ns: Option<u64>, message: &T) -> Result<u64> {
        let channel = self.channel(topic)?;
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, message)?;
        self.emit(channel, t_ns)
    }

    /// The log time a message on `topic` at run time `t` will get (for its `timestamp` field).
    fn log_time_for(&self, topic: &str, t: f64) -> u64 {
        let last = self.by_topic.get(topic).and_then(|id| self.slots.get(id)).map_or(0, |s| s.last_log_time);
        nanos(t).unwrap_or(last).max(last)
    }

    fn log(&mut self, t: f64, level: u8, name: &str, message: &str) -> Result<()> {
        let log_time = self.log_time_for(topics::LOG, t);
        let msg = LogMsg { timestamp: stamp(log_time), level, message, name, file: "", line: 0 };
        self.emit_json(topics::LOG, Some(log_time), &msg)?;
        Ok(())
    }

    fn write_static_scene(&mut self) -> Result<()> {
        let s = self.scene.clone();
        let mut entities = vec![
            entity(0, "globe", json!({ "spheres": [sphere([0.0; 3], 2.0 * s.globe_radius, color(0.85, 0.85, 0.8, 0.12))] })),
            entity(0, "ilm", json!({ "spheres": [sphere([0.0; 3], 2.0 * s.ilm_radius, color(0.9, 0.5, 0.5, 0.12))] })),
            entity(0, "target", json!({ "spheres": [sphere(s.target, 1.0e-4, color(1.0, 0.1, 0.1, 1.0))] })),
            entity(0, "trocar", json!({ "spheres": [sphere(s.trocar, 3.0e-4, color(0.1, 0.8, 0.2, 1.0))] })),
        ];
        if let Some(patch) = retina_patch_entity(&s.retina_patch) {
            entities.push(patch);
        }
        let update = json!({ "deletions": [], "entities": entities });
        self.emit_json(topics::SCENE, Some(0), &update)?;
        Ok(())
    }

    fn write_cycle(&mut self, c: &CycleRecord) -> Result<()> {
        let t_ns = nanos(c.t);
        let state = RobotStateMsg {
            cycle: c.cycle,
            t: c.t,
            phase: c.phase,
            mode: c.mode,
            encoders: c.encoders,
            setpoint: c.setpoint,
            tip_w: c.tip_w,
            base_w: c.base_w,
            axis_w: c.axis_w,
        };
        self.emit_json(topics::ROBOT_STATE, t_ns, &state)?;
        let safety = SafetyStatusMsg {
            cycle: c.cycle,
            t: c.t,
            d_rcm: c.d_rcm,
            lambda: c.lambda,
            tip_speed: c.tip_speed,
            angular_speed: c.angular_speed,
            slider_speed: c.slider_speed,
            predicted_depth: c.predicted_depth,
            depth_margin: c.depth_margin,
            true_depth: c.true_depth,
            true_rpe_margin: c.true_rpe_margin,
            true_d_rcm: c.true_d_rcm,
            rcm_tolerance: self.scene.rcm_tolerance,
            target_depth: self.scene.target_depth,
            gate_held: c.gate_held,
            tripped: c.tripped,
        };
        self.emit_json(topics::SAFETY_STATUS, t_ns, &safety)?;
        let tip_time = self.log_time_for(topics::TIP_POSE, c.t);
        let tip_rotation = rotation_onto([1.0, 0.0, 0.0], c.axis_w);
        let pose = PoseInFrameMsg { timestamp: stamp(tip_time), frame_id: FRAME, pose: Pose { position: c.tip_w.into(), orientation: tip_rotation } };
        self.emit_json(topics::TIP_POSE, Some(tip_time), &pose)?;
        // Downsampled: the needle in the 3-D scene and its frame.
        // The first cycle is always due (the last update is at -inf); a NaN time never is.
        let due = c.t.is_finite() && c.t - self.last_scene_t >= self.scene_period;
        if due {
            self.last_scene_t = c.t;
            let tf_time = self.log_time_for(topics::TF, c.t);
            let tf = FrameTransformMsg {
                timestamp: stamp(tf_time),
                parent_frame_id: FRAME,
                child_frame_id: TIP_FRAME,
                translation: c.tip_w.into(),
                rotation: tip_rotation,
            };
            self.emit_json(topics::TF, Some(tf_time), &tf)?;
            let scene_time = self.log_time_for(topics::SCENE, c.t);
            let update = json!({ "deletions": [], "entities": [self.needle_entity(scene_time, c)] });
            self.emit_json(topics::SCENE, Some(scene_time), &update)?;
        }
        Ok(())
    }

    /// The needle as a cylinder from its base to its tip (falling back to the nominal length
    /// along the axis when the base is not known).
    fn needle_entity(&self, log_time: u64, c: &CycleRecord) -> Value {
        let tip = c.tip_w;
        let mut base = c.base_w;
        let span = [tip[0] - base[0], tip[1] - base[1], tip[2] - base[2]];
        let mut length = (span[0] * span[0] + span[1] * span[1] + span[2] * span[2]).sqrt();
        let mut axis = unit(span).or_else(|| unit(c.axis_w)).unwrap_or([0.0, 0.0, -1.0]);
        if !(length.is_finite() && length > 1e-6) {
            axis = unit(c.axis_w).unwrap_or([0.0, 0.0, -1.0]);
            length = self.scene.needle_length;
            base = [tip[0] - axis[0] * length, tip[1] - axis[1] * length, tip[2] - axis[2] * length];
        }
        let centre = [(tip[0] + base[0]) / 2.0, (tip[1] + base[1]) / 2.0, (tip[2] + base[2]) / 2.0];
        let d = self.scene.needle_diameter;
        let colour = if c.tripped { color(1.0, 0.2, 0.2, 1.0) } else { color(0.75, 0.75, 0.8, 1.0) };
        entity(
            log_time,
            "needle",
            json!({
                "cylinders": [{
                    "pose": pose_value(centre, rotation_onto([0.0, 0.0, 1.0], axis)),
                    "size": { "x": d, "y": d, "z": length },
                    "bottom_scale": 1.0,
                    "top_scale": 1.0,
                    "color": colour
                }],
                "spheres": [sphere(tip, d * 1.5, color(1.0, 0.85, 0.1, 1.0))]
            }),
        )
    }

    fn write_transition(&mut self, tr: &TransitionRecord) -> Result<()> {
        self.emit_json(topics::TRANSITIONS, nanos(tr.t), tr)?;
        let text = format!("{} -> {}: {}", tr.from, tr.to, tr.reason);
        self.log(tr.t, LOG_INFO, "workflow", &text)
    }

    fn write_trip(&mut self, trip: &TripRecord) -> Result<()> {
        self.emit_json(topics::TRIPS, nanos(trip.t), trip)?;
        let text = format!("TRIP {} (measured {}, limit {}): {}", trip.requirement, trip.measured, trip.limit, trip.message);
        self.log(trip.t, LOG_ERROR, "safety", &text)
    }

    fn write_fault(&mut self, fault: &FaultRecord) -> Result<()> {
        self.emit_json(topics::FAULTS, nanos(fault.t), fault)?;
        let text = format!("fault {} active ({})", fault.id, fault.params);
        self.log(fault.t, LOG_WARNING, "faults", &text)
    }

    fn write_point_cloud(&mut self, pc: &PointCloudRecord) -> Result<()> {
        let topic = topics::point_cloud(&pc.name);
        if !self.by_topic.contains_key(&topic) {
            let schema = self.point_cloud_schema;
            let id = self.writer()?.add_channel(schema, &topic, MESSAGE_ENCODING, &BTreeMap::new())?;
            self.slots.insert(id, ChannelSlot { topic: topic.clone(), schema: "foxglove.PointCloud", sequence: 0, last_log_time: 0, count: 0 });
            self.by_topic.insert(topic.clone(), id);
        }
        let mut data = Vec::with_capacity(pc.points.len() * 12);
        for p in &pc.points {
            for v in p {
                data.extend_from_slice(&v.to_le_bytes());
            }
        }
        let log_time = self.log_time_for(&topic, pc.t);
        let msg = json!({
            "timestamp": stamp(log_time),
            "frame_id": FRAME,
            "pose": pose_value([0.0; 3], IDENTITY),
            "point_stride": 12,
            "fields": [
                { "name": "x", "offset": 0, "type": 7 },
                { "name": "y", "offset": 4, "type": 7 },
                { "name": "z", "offset": 8, "type": 7 }
            ],
            "data": base64::encode(&data)
        });
        self.emit_json(&topic, Some(log_time), &msg)?;
        Ok(())
    }

    fn write_event(&mut self, event: &RecordEvent) -> Result<()> {
        self.events += 1;
        match event {
            RecordEvent::Cycle(c) => self.write_cycle(c),
            RecordEvent::Transition(tr) => self.write_transition(tr),
            RecordEvent::Trip(trip) => self.write_trip(trip),
            RecordEvent::Fault(fault) => self.write_fault(fault),
            RecordEvent::Perception { t, result, tip_w } => {
                self.emit_json(topics::ESTIMATES, nanos(*t), &EstimateMsg { t: *t, tip_w: *tip_w, result })?;
                Ok(())
            }
            RecordEvent::PointCloud(pc) => self.write_point_cloud(pc),
            RecordEvent::Oct { t, pictures } => self.write_oct(*t, pictures),
            RecordEvent::RcmRegistered { t, point_w } => {
                let scene_time = self.log_time_for(topics::SCENE, *t);
                let rcm = entity(scene_time, "rcm", json!({ "spheres": [sphere(*point_w, 2.0e-4, color(0.2, 0.4, 1.0, 0.9))] }));
                self.emit_json(topics::SCENE, Some(scene_time), &json!({ "deletions": [], "entities": [rcm] }))?;
                let text = format!("RCM registered at ({:.6}, {:.6}, {:.6}) m", point_w[0], point_w[1], point_w[2]);
                self.log(*t, LOG_INFO, "workflow", &text)
            }
            RecordEvent::Summary { json } => {
                let channel = self.channel(topics::SUMMARY)?;
                self.buf.clear();
                match serde_json::from_str::<Value>(json) {
                    Ok(Value::Object(_)) => self.buf.extend_from_slice(json.as_bytes()),
                    Ok(other) => serde_json::to_writer(&mut self.buf, &json!({ "value": other }))?,
                    Err(_) => serde_json::to_writer(&mut self.buf, &json!({ "raw": json }))?,
                }
                // Written last: at the latest time of the recording.
                let at = self.max_log_time;
                self.emit(channel, Some(at))?;
                Ok(())
            }
        }
    }

    fn flush(&mut self) -> Result<()> {
        self.writer()?.flush()?;
        Ok(())
    }

    /// Write the "recorder" metadata and the summary section; make the file durable.
    fn finish(&mut self, dropped: u64, finished_by: FinishedBy) -> Result<RecordingStats> {
        let messages: BTreeMap<String, u64> = self.slots.values().map(|s| (s.topic.clone(), s.count)).collect();
        let total_messages = messages.values().sum();
        let mut mcap = self.mcap.take().ok_or_else(|| RecordingError::Writer("recording already finished".into()))?;
        let info = BTreeMap::from([
            ("dropped".to_string(), dropped.to_string()),
            ("events".to_string(), self.events.to_string()),
            ("clamped_log_times".to_string(), self.clamped.to_string()),
            ("finished_by".to_string(), finished_by.as_str().to_string()),
        ]);
        let metadata_result = mcap.write_metadata(&Metadata { name: "recorder".into(), metadata: info });
        mcap.finish()?;
        metadata_result?;
        let mut buffered = mcap.into_inner();
        buffered.flush()?;
        let file = buffered.get_ref();
        file.sync_all()?;
        let bytes = file.metadata()?.len();
        Ok(RecordingStats {
            path: self.path.clone(),
            messages,
            total_messages,
            dropped,
            events: self.events,
            clamped_log_times: self.clamped,
            finished_by,
            bytes,
        })
    }

    fn run(&mut self, rx: Receiver<Command>, dropped: &AtomicU64, shared: &Shared, options: &RecorderOptions) -> Result<RecordingStats> {
        let poll = Duration::from_millis(50).min(options.flush_interval.max(Duration::from_millis(1)));
        let mut last_flush = Instant::now();
        let finished_by = loop {
            match rx.recv_timeout(poll) {
                Ok(Command::Event(event)) => {
                    let written = self.write_event(&event);
                    if event.carries_volume() {
                        shared.release_volume();
                    }
                    if let Err(e) = written {
                        // Keep what is written: finish the file, then report the error.
                        let _ = self.finish(dropped.load(Ordering::Relaxed), FinishedBy::Error);
                        return Err(e);
                    }
                }
                Ok(Command::Finish) => break FinishedBy::Finish,
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break FinishedBy::HandlesDropped,
            }
            if (options.finish_on_ctrlc && ctrlc::ctrlc_requested()) || ctrlc::second_signal() {
                // Write what is already queued, then finish.
                while let Ok(Command::Event(event)) = rx.try_recv() {
                    if self.write_event(&event).is_err() {
                        break;
                    }
                }
                break FinishedBy::CtrlC;
            }
            if last_flush.elapsed() >= options.flush_interval {
                if let Err(e) = self.flush() {
                    let _ = self.finish(dropped.load(Ordering::Relaxed), FinishedBy::Error);
                    return Err(e);
                }
                last_flush = Instant::now();
            }
        };
        // Close the queue first so later events count as dropped, then finish.
        drop(rx);
        self.finish(dropped.load(Ordering::Relaxed), finished_by)
    }
}

/// The retina patch: a triangle mesh when the points form a square row-major grid, otherwise
/// small spheres (decimated to at most 2000).
fn retina_patch_entity(points: &[[f32; 3]]) -> Option<Value> {
    if points.is_empty() {
        return None;
    }
    let to_point = |p: &[f32; 3]| json!({ "x": f64::from(p[0]), "y": f64::from(p[1]), "z": f64::from(p[2]) });
    let side = (points.len() as f64).sqrt().round() as usize;
    let pink = color(0.95, 0.55, 0.5, 0.8);
    if side >= 2 && side * side == points.len() {
        let vertices: Vec<Value> = points.iter().map(to_point).collect();
        let mut indices = Vec::with_capacity((side - 1) * (side - 1) * 6);
        for r in 0..side - 1 {
            for c in 0..side - 1 {
                let i = r * side + c;
                indices.extend_from_slice(&[i, i + 1, i + side, i + 1, i + side + 1, i + side]);
            }
        }
        return Some(entity(
            0,
            "retina_patch",
            json!({ "triangles": [{ "pose": pose_value([0.0; 3], IDENTITY), "points": vertices, "color": pink, "colors": [], "indices": indices }] }),
        ));
    }
    let stride = points.len().div_ceil(2000).max(1);
    let spheres: Vec<Value> =
        points.iter().step_by(stride).map(|p| sphere([f64::from(p[0]), f64::from(p[1]), f64::from(p[2])], 2.0e-5, pink.clone())).collect();
    Some(entity(0, "retina_patch", json!({ "spheres": spheres })))
}
#[cfg(test)]
mod tests {
    use super::*;

    fn rotate(q: Quat, v: [f64; 3]) -> [f64; 3] {
        // v' = v + 2w(u×v) + 2u×(u×v)
        let u = [q.x, q.y, q.z];
        let cross = |a: [f64; 3], b: [f64; 3]| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
        let uv = cross(u, v);
        let uuv = cross(u, uv);
        [v[0] + 2.0 * (q.w * uv[0] + uuv[0]), v[1] + 2.0 * (q.w * uv[1] + uuv[1]), v[2] + 2.0 * (q.w * uv[2] + uuv[2])]
    }

    #[test]
    fn recording_rotation_onto_maps_the_reference_axis() {
        for to in [[0.0, 0.0, -1.0], [0.3, -0.2, -0.9], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]] {
            let a = unit(to).expect("unit");
            for from in [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]] {
                let r = rotate(rotation_onto(from, a), from);
                for i in 0..3 {
                    assert!((r[i] - a[i]).abs() < 1e-9, "{from:?} -> {a:?} gave {r:?}");
                }
            }
        }
    }

    #[test]
    fn recording_nanos_rejects_non_finite_and_negative() {
        assert_eq!(nanos(1.5), Some(1_500_000_000));
        assert_eq!(nanos(f64::NAN), None);
        assert_eq!(nanos(-1.0), None);
    }

    #[test]
    fn recording_point_cloud_topics() {
        assert_eq!(topics::point_cloud("needle"), topics::NEEDLE_POINTS);
        assert_eq!(topics::point_cloud("retina"), topics::RETINA_POINTS);
        assert_eq!(topics::point_cloud("RPE layer"), "/perception/rpe_layer_points");
    }
}
