//! The recorder: a bounded queue in front of a writer thread that owns the MCAP file.
//!
//! Why a thread and a bounded `sync_channel`: the 1 kHz control thread must never wait for a
//! disk, a compressor or an allocator. [`RecorderHandle::record`] uses `try_send`; when the
//! queue is full the event is dropped and counted, and the count ends up in the file's
//! "recorder" metadata and in [`RecordingStats`].

use super::events::{CycleRecord, FaultRecord, PointCloudRecord, RecordEvent, RunMetadata, SceneRecord, TransitionRecord, TripRecord};
use super::schemas::{self, MESSAGE_ENCODING, SCHEMA_ENCODING};
use super::{base64, ctrlc, RecordingError, Result};

mod oct;
use mcap::records::{MessageHeader, Metadata};
use serde::Serialize;
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Channel (topic) names of a recording.
pub mod topics {
    pub const ROBOT_STATE: &str = "/robot/state";
    pub const SAFETY_STATUS: &str = "/safety/status";
    pub const TIP_POSE: &str = "/tip/pose";
    pub const TF: &str = "/tf";
    pub const TRANSITIONS: &str = "/workflow/transitions";
    pub const LOG: &str = "/log";
    pub const TRIPS: &str = "/safety/trips";
    pub const FAULTS: &str = "/faults";
    pub const ESTIMATES: &str = "/perception/estimates";
    pub const NEEDLE_POINTS: &str = "/perception/needle_points";
    pub const RETINA_POINTS: &str = "/perception/retina_points";
    pub const SCENE: &str = "/scene";
    pub const SUMMARY: &str = "/summary";
    pub const OCT_BSCAN: &str = "/oct/bscan";
    pub const OCT_BSCAN_ANNOTATIONS: &str = "/oct/bscan/annotations";
    pub const OCT_ENFACE: &str = "/oct/enface";
    pub const OCT_ENFACE_ANNOTATIONS: &str = "/oct/enface/annotations";
    pub const OCT_VOLUME: &str = "/oct/volume";

    /// Every fixed channel with its schema name; all are registered when recording starts, so a
    /// channel with no messages is still listed in the file.
    pub const ALL: [(&str, &str); 18] = [
        (ROBOT_STATE, "subretinal.CycleRecord"),
        (SAFETY_STATUS, "subretinal.SafetyStatus"),
        (TIP_POSE, "foxglove.PoseInFrame"),
        (TF, "foxglove.FrameTransform"),
        (TRANSITIONS, "subretinal.Transition"),
        (LOG, "foxglove.Log"),
        (TRIPS, "subretinal.Trip"),
        (FAULTS, "subretinal.Fault"),
        (ESTIMATES, "subretinal.PerceptionEstimate"),
        (NEEDLE_POINTS, "foxglove.PointCloud"),
        (RETINA_POINTS, "foxglove.PointCloud"),
        (SCENE, "foxglove.SceneUpdate"),
        (SUMMARY, "subretinal.RunSummary"),
        (OCT_BSCAN, "foxglove.CompressedImage"),
        (OCT_BSCAN_ANNOTATIONS, "foxglove.ImageAnnotations"),
        (OCT_ENFACE, "foxglove.CompressedImage"),
        (OCT_ENFACE_ANNOTATIONS, "foxglove.ImageAnnotations"),
        (OCT_VOLUME, "subretinal.OctVolume"),
    ];

    /// The channel of a point cloud by its record name: names mentioning the needle go to
    /// [`NEEDLE_POINTS`], the retina/ILM to [`RETINA_POINTS`], anything else to its own channel.
    pub fn point_cloud(name: &str) -> String {
        let lower = name.to_ascii_lowercase();
        if lower.contains("needle") {
            NEEDLE_POINTS.to_string()
        } else if lower.contains("retina") || lower.contains("ilm") {
            RETINA_POINTS.to_string()
        } else {
            let clean: String = lower.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' { c } else { '_' }).collect();
            format!("/perception/{clean}_points")
        }
    }
}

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

/// Unboxed: the bounded channel preallocates its slots, so `record` never allocates.
#[allow(clippy::large_enum_variant)]
enum Command {
    Event(RecordEvent),
    Finish,
}

/// Whole volumes queued for the writer at most: each is megabytes, and the writer compresses them
/// more slowly than a simulated run renders them.
pub const MAX_QUEUED_VOLUMES: usize = 4;

/// Where the writer thread leaves its outcome for `finish` and `join`, and the volumes queued.
struct Shared {
    outcome: Mutex<Option<std::result::Result<RecordingStats, String>>>,
    done: Condvar,
    volumes_queued: std::sync::atomic::AtomicUsize,
}

impl Shared {
    fn finished(&self) -> bool {
        self.outcome.lock().unwrap_or_else(|p| p.into_inner()).is_some()
    }

    /// Take a volume's place in the queue; with `wait`, until there is one or the writer stopped.
    fn reserve_volume(&self, wait: bool) -> bool {
        loop {
            let queued = self.volumes_queued.load(Ordering::Acquire);
            if queued < MAX_QUEUED_VOLUMES {
                if self.volumes_queued.compare_exchange(queued, queued + 1, Ordering::AcqRel, Ordering::Acquire).is_ok() {
                    return true;
                }
                continue;
            }
            if !wait || self.finished() {
                return false;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn release_volume(&self) {
        self.volumes_queued.fetch_sub(1, Ordering::AcqRel);
    }

    fn set(&self, outcome: std::result::Result<RecordingStats, String>) {
        let mut slot = self.outcome.lock().unwrap_or_else(|p| p.into_inner());
        if slot.is_none() {
            *slot = Some(outcome);
        }
        self.done.notify_all();
    }

    fn wait(&self) -> Result<RecordingStats> {
        let mut slot = self.outcome.lock().unwrap_or_else(|p| p.into_inner());
        while slot.is_none() {
            slot = self.done.wait(slot).unwrap_or_else(|p| p.into_inner());
        }
        match slot.as_ref() {
            Some(Ok(stats)) => Ok(stats.clone()),
            Some(Err(message)) if message == PANICKED => Err(RecordingError::Panicked),
            Some(Err(message)) => Err(RecordingError::Writer(message.clone())),
            None => Err(RecordingError::Panicked),
        }
    }
}

const PANICKED: &str = "writer thread panicked";

/// Sets the outcome even if the writer thread unwinds, so `finish` never waits forever.
struct OutcomeGuard(Arc<Shared>);

impl Drop for OutcomeGuard {
    fn drop(&mut self) {
        self.0.set(Err(PANICKED.to_string()));
    }
}

/// The sending side of a recorder. Clone it for every thread that records.
#[derive(Clone)]
pub struct RecorderHandle {
    tx: SyncSender<Command>,
    dropped: Arc<AtomicU64>,
    shared: Arc<Shared>,
}

impl std::fmt::Debug for RecorderHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecorderHandle").field("dropped", &self.dropped()).finish()
    }
}

impl RecorderHandle {
    /// Queue an event; never blocks. A full queue (or a writer that already stopped) drops the
    /// event and counts it; so does a whole volume beyond [`MAX_QUEUED_VOLUMES`].
    pub fn record(&self, event: RecordEvent) {
        let volume = matches!(event, RecordEvent::OctVolume(_));
        if volume && !self.shared.reserve_volume(false) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        }
        if self.tx.try_send(Command::Event(event)).is_err() {
            if volume {
                self.shared.release_volume();
            }
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Queue an event, waiting for room when the queue is full. For lockstep simulation, where
    /// the run clock is not wall time and a complete, deterministic recording matters more than
    /// latency; never call it from a real-time control thread. Counts a drop only when the
    /// writer has already stopped.
    pub fn record_blocking(&self, event: RecordEvent) {
        let volume = matches!(event, RecordEvent::OctVolume(_));
        if volume && !self.shared.reserve_volume(true) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        }
        if self.tx.send(Command::Event(event)).is_err() {
            if volume {
                self.shared.release_volume();
            }
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Events dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Ask the writer to finish after everything queued before this call, wait for it and
    /// return what it wrote. Blocks (call it from the supervisor, not the control thread).
    /// Other clones still alive see their later events dropped.
    pub fn finish(self) -> Result<RecordingStats> {
        // A writer that already stopped has set its outcome; a failed send is fine.
        let _ = self.tx.send(Command::Finish);
        drop(self.tx);
        self.shared.wait()
    }
}

/// The writer thread; `join` waits for it (after `finish`, or after every handle dropped).
pub struct RecorderJoin {
    thread: JoinHandle<()>,
    shared: Arc<Shared>,
}

impl RecorderJoin {
    /// Wait for the writer thread to finish the file and return what it wrote.
    pub fn join(self) -> Result<RecordingStats> {
        if self.thread.join().is_err() {
            return Err(RecordingError::Panicked);
        }
        self.shared.wait()
    }

    pub fn is_finished(&self) -> bool {
        self.thread.is_finished()
    }
}

/// Starts recorders (SPEC §10).
pub struct Recorder;

impl Recorder {
    /// Create `path`, write the run metadata and the static scene, and start the writer thread
    /// with a queue of `queue_capacity` events and default options.
    pub fn start(path: &Path, metadata: RunMetadata, scene: SceneRecord, queue_capacity: usize) -> Result<(RecorderHandle, RecorderJoin)> {
        Self::start_with(path, metadata, scene, RecorderOptions { queue_capacity, ..RecorderOptions::default() })
    }

    /// As [`Recorder::start`], with all options.
    pub fn start_with(path: &Path, metadata: RunMetadata, scene: SceneRecord, options: RecorderOptions) -> Result<(RecorderHandle, RecorderJoin)> {
        if options.queue_capacity == 0 {
            return Err(RecordingError::Options("queue_capacity must be at least 1".into()));
        }
        if !(options.scene_rate_hz.is_finite() && options.scene_rate_hz > 0.0) {
            return Err(RecordingError::Options(format!("scene_rate_hz must be positive, got {}", options.scene_rate_hz)));
        }
        // Open and write the header on the caller's thread so errors surface here.
        let mut state = WriterState::create(path, &metadata, scene, &options)?;
        let (tx, rx) = std::sync::mpsc::sync_channel(options.queue_capacity);
        let dropped = Arc::new(AtomicU64::new(0));
        let shared = Arc::new(Shared { outcome: Mutex::new(None), done: Condvar::new(), volumes_queued: Default::default() });
        let thread_shared = Arc::clone(&shared);
        let thread_dropped = Arc::clone(&dropped);
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || {
                let guard = OutcomeGuard(Arc::clone(&thread_shared));
                let outcome = state.run(rx, &thread_dropped, &thread_shared, &options);
                let exit = outcome.as_ref().map(|s| s.finished_by == FinishedBy::CtrlC && options.exit_on_ctrlc).unwrap_or(false);
                if let Ok(stats) = &outcome {
                    if exit {
                        let signal = ctrlc::last_signal_name().unwrap_or("a signal");
                        eprintln!("recording finished after {signal}: {} ({} messages)", stats.path.display(), stats.total_messages);
                    }
                }
                thread_shared.set(outcome.map_err(|e| e.to_string()));
                drop(guard);
                if exit {
                    std::process::exit(ctrlc::signal_exit_status());
                }
            })
            .map_err(RecordingError::Spawn)?;
        Ok((RecorderHandle { tx, dropped, shared: Arc::clone(&shared) }, RecorderJoin { thread, shared }))
    }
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

fn nanos(t: f64) -> Option<u64> {
    if (0.0..1.8e10).contains(&t) {
        Some((t * 1e9).round() as u64)
    } else {
        None
    }
}

fn stamp(log_time: u64) -> Stamp {
    Stamp { sec: log_time / 1_000_000_000, nsec: (log_time % 1_000_000_000) as u32 }
}

#[derive(Serialize, Clone, Copy)]
struct Stamp {
    sec: u64,
    nsec: u32,
}

#[derive(Serialize, Clone, Copy)]
struct Vec3 {
    x: f64,
    y: f64,
    z: f64,
}

impl From<[f64; 3]> for Vec3 {
    fn from(v: [f64; 3]) -> Self {
        Vec3 { x: v[0], y: v[1], z: v[2] }
    }
}

#[derive(Serialize, Clone, Copy)]
struct Quat {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

const IDENTITY: Quat = Quat { x: 0.0, y: 0.0, z: 0.0, w: 1.0 };

#[derive(Serialize, Clone, Copy)]
struct Pose {
    position: Vec3,
    orientation: Quat,
}

fn unit(v: [f64; 3]) -> Option<[f64; 3]> {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    (n.is_finite() && n > 1e-12).then(|| [v[0] / n, v[1] / n, v[2] / n])
}

/// The shortest rotation taking the unit vector `from` (+x or +z) onto `to`.
fn rotation_onto(from: [f64; 3], to: [f64; 3]) -> Quat {
    let Some(a) = unit(to) else { return IDENTITY };
    let dot = from[0] * a[0] + from[1] * a[1] + from[2] * a[2];
    let cross = [from[1] * a[2] - from[2] * a[1], from[2] * a[0] - from[0] * a[2], from[0] * a[1] - from[1] * a[0]];
    if dot < -1.0 + 1e-9 {
        // Opposite: half a turn about any axis perpendicular to `from`.
        let perp = if from[0].abs() < 0.5 { [1.0, 0.0, 0.0] } else { [0.0, 0.0, 1.0] };
        return Quat { x: perp[0], y: perp[1], z: perp[2], w: 0.0 };
    }
    let (x, y, z, w) = (cross[0], cross[1], cross[2], 1.0 + dot);
    let n = (x * x + y * y + z * z + w * w).sqrt();
    Quat { x: x / n, y: y / n, z: z / n, w: w / n }
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Value {
    json!({ "r": r, "g": g, "b": b, "a": a })
}

fn pose_value(position: [f64; 3], orientation: Quat) -> Value {
    json!({
        "position": { "x": position[0], "y": position[1], "z": position[2] },
        "orientation": { "x": orientation.x, "y": orientation.y, "z": orientation.z, "w": orientation.w }
    })
}

fn sphere(center: [f64; 3], diameter: f64, rgba: Value) -> Value {
    json!({ "pose": pose_value(center, IDENTITY), "size": { "x": diameter, "y": diameter, "z": diameter }, "color": rgba })
}

fn entity(log_time: u64, id: &str, extra: Value) -> Value {
    let mut e = json!({
        "timestamp": stamp(log_time),
        "frame_id": FRAME,
        "id": id,
        "lifetime": { "sec": 0, "nsec": 0 },
        "frame_locked": false,
        "metadata": [],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [], "texts": []
    });
    if let (Some(target), Value::Object(fields)) = (e.as_object_mut(), extra) {
        for (k, v) in fields {
            target.insert(k, v);
        }
    }
    e
}

#[derive(Serialize)]
struct RobotStateMsg<'a> {
    cycle: u64,
    t: f64,
    phase: &'a str,
    mode: &'a str,
    encoders: [f64; 5],
    setpoint: [f64; 5],
    tip_w: [f64; 3],
    base_w: [f64; 3],
    axis_w: [f64; 3],
}

#[derive(Serialize)]
struct SafetyStatusMsg {
    cycle: u64,
    t: f64,
    d_rcm: f64,
    lambda: f64,
    tip_speed: f64,
    angular_speed: f64,
    slider_speed: f64,
    predicted_depth: f64,
    depth_margin: f64,
    true_depth: f64,
    true_rpe_margin: f64,
    true_d_rcm: f64,
    gate_held: bool,
    tripped: bool,
}

#[derive(Serialize)]
struct PoseInFrameMsg {
    timestamp: Stamp,
    frame_id: &'static str,
    pose: Pose,
}

#[derive(Serialize)]
struct FrameTransformMsg {
    timestamp: Stamp,
    parent_frame_id: &'static str,
    child_frame_id: &'static str,
    translation: Vec3,
    rotation: Quat,
}

#[derive(Serialize)]
struct LogMsg<'a> {
    timestamp: Stamp,
    level: u8,
    message: &'a str,
    name: &'a str,
    file: &'a str,
    line: u32,
}

#[derive(Serialize)]
struct EstimateMsg<'a> {
    t: f64,
    tip_w: Option<[f64; 3]>,
    #[serde(flatten)]
    result: &'a perception::PerceptionResult,
}

const LOG_INFO: u8 = 2;
const LOG_WARNING: u8 = 3;
const LOG_ERROR: u8 = 4;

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
            RecordEvent::OctImages(images) => self.write_oct_images(images),
            RecordEvent::OctVolume(volume) => self.write_oct_volume(volume),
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
                    if matches!(event, RecordEvent::OctVolume(_)) {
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
