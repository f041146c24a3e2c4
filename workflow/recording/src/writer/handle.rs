//! The recorder's two ends: the handle every recording thread queues events on (bounded, never
//! blocking unless asked), and the writer thread that owns the file and leaves its outcome for
//! `finish` and `join`.

use super::{ctrlc, FinishedBy, RecordEvent, RecorderOptions, RecordingError, RecordingStats, Result, RunMetadata, SceneRecord, WriterState};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// How long a lockstep record waits before it looks again for room in the full queue.
const QUEUE_FULL_NAP: Duration = Duration::from_micros(100);

/// Unboxed: the bounded channel preallocates its slots, so `record` never allocates.
#[allow(clippy::large_enum_variant)]
pub(super) enum Command {
    Event(RecordEvent),
    Finish,
}

/// Whole volumes queued for the writer at most: each is megabytes, and the writer compresses them
/// more slowly than a simulated run renders them.
pub const MAX_QUEUED_VOLUMES: usize = 4;

/// Where the writer thread leaves its outcome for `finish` and `join`, and the volumes queued.
pub(super) struct Shared {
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

    pub(super) fn release_volume(&self) {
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
        self.queue(event, false);
    }

    /// Queue an event, waiting for room when the queue is full. For lockstep simulation, where
    /// the run clock is not wall time and a complete, deterministic recording matters more than
    /// latency; never call it from a real-time control thread. Counts a drop only when the
    /// writer has already stopped.
    pub fn record_blocking(&self, event: RecordEvent) {
        self.queue(event, true);
    }

    fn queue(&self, event: RecordEvent, wait: bool) {
        let volume = event.carries_volume();
        if volume && !self.shared.reserve_volume(wait) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let command = Command::Event(event);
        let queued = if wait { self.send_waiting(command) } else { self.tx.try_send(command).is_ok() };
        if !queued {
            if volume {
                self.shared.release_volume();
            }
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Queue `command`, waiting for room in short sleeps rather than in the channel's blocking
    /// send, whose first wait allocates the thread's waker context (the lockstep control cycle
    /// calls this and must not allocate). False once the writer has stopped.
    fn send_waiting(&self, mut command: Command) -> bool {
        loop {
            match self.tx.try_send(command) {
                Ok(()) => return true,
                Err(TrySendError::Full(back)) => {
                    command = back;
                    std::thread::sleep(QUEUE_FULL_NAP);
                }
                Err(TrySendError::Disconnected(_)) => return false,
            }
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
