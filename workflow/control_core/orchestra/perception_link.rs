//! How acquisitions reach perception: a perception worker thread, fed scan orders (the request
//! and what the workflow knows, no ground truth) at the end of each scan and answering on a
//! bounded channel, so that the control thread never runs the estimator. In lockstep the worker
//! is a thread of its own and the control thread waits for each result when it is due (the
//! hand-off is deterministic); in the orchestra the OCT adapter task buffers at most
//! [`FRAME_QUEUE`] orders for a worker on tokio's blocking pool and drops (and counts) the rest,
//! as a frame grabber does.
//!
//! The engine keeps the scan schedule (a volume is complete `a_scans × b_scans` A-scans at the
//! OCT's A-scan rate after its request). The worker has the pipeline take the acquisition from
//! its OCT device (`devices::OctDevice`) and estimates.

use crate::estimator::{AcquisitionPictures, Estimator, PictureRequest, ScanOrder};
use perception::EstimatorKind;
use perception::PerceptionResult;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError};
use std::sync::Arc;
use std::thread::Thread;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// Volumes the OCT adapter holds for a busy perception worker before it drops frames.
pub const FRAME_QUEUE: usize = 4;

/// Scan orders the lockstep worker's queue holds: more than the engine ever has outstanding,
/// so that none is dropped and the run stays deterministic.
pub const LOCKSTEP_SCAN_QUEUE: usize = 32;

/// Results held for the engine (arrived before it asked, or waiting in the channel).
const RESULT_QUEUE: usize = LOCKSTEP_SCAN_QUEUE;

/// How long a waiting control thread sleeps between looks at the results when no worker wakes it.
const WAIT_POLL: Duration = Duration::from_millis(1);

/// One completed scan for perception.
#[derive(Debug, Clone, Copy)]
pub struct PerceptionJob {
    pub order: ScanOrder,
    /// What the recording keeps of the acquisition.
    pub pictures: PictureRequest,
}

impl PerceptionJob {
    pub fn volume_seq(&self) -> u64 {
        self.order.request.sequence
    }
}

/// A finished estimate.
#[derive(Debug, Clone)]
pub struct PerceptionDone {
    pub volume_seq: u64,
    pub result: PerceptionResult,
    pub pictures: Option<Box<AcquisitionPictures>>,
}

/// Where the control thread sends its scan orders.
pub enum ScanQueue {
    /// The orchestra's OCT adapter task.
    Adapter(mpsc::Sender<PerceptionJob>),
    /// The lockstep perception worker thread, woken with each order.
    Worker { sender: SyncSender<PerceptionJob>, worker: Thread },
}

impl ScanQueue {
    /// Queue `job` without waiting; false if the queue is full or closed.
    fn try_send(&self, job: PerceptionJob) -> bool {
        match self {
            ScanQueue::Adapter(sender) => sender.try_send(job).is_ok(),
            ScanQueue::Worker { sender, worker } => {
                let sent = sender.try_send(job).is_ok();
                worker.unpark();
                sent
            }
        }
    }
}

/// The control-side end of the perception pipeline's channels.
pub struct RemotePerception {
    pub kind: EstimatorKind,
    pub scans: ScanQueue,
    pub results: Receiver<PerceptionDone>,
    /// Results that arrived before the engine asked for them (room for [`RESULT_QUEUE`], made
    /// when the link is, so that keeping one does not allocate in the cycle).
    pub arrived: std::collections::VecDeque<PerceptionDone>,
    /// Scan orders dropped on a full queue (the OCT adapter's or the lockstep worker's).
    pub dropped: Arc<AtomicU64>,
    /// The lockstep worker thread, which returns the estimator when its queue closes.
    worker: Option<std::thread::JoinHandle<Box<dyn Estimator>>>,
}

impl RemotePerception {
    /// The control side of a worker fed through `scans`, answering on `results`.
    pub fn new(kind: EstimatorKind, scans: ScanQueue, results: Receiver<PerceptionDone>, dropped: Arc<AtomicU64>) -> Self {
        Self { kind, scans, results, arrived: std::collections::VecDeque::with_capacity(RESULT_QUEUE), dropped, worker: None }
    }

    /// Start the lockstep perception worker thread on `estimator`. The calling thread is the one
    /// the worker wakes with each result (the control thread).
    pub fn spawn_worker(estimator: Box<dyn Estimator>) -> std::io::Result<Self> {
        let kind = estimator.kind();
        let (scans, jobs) = std::sync::mpsc::sync_channel(LOCKSTEP_SCAN_QUEUE);
        let (results_tx, results) = std::sync::mpsc::sync_channel(RESULT_QUEUE);
        let waiter = std::thread::current();
        let worker = std::thread::Builder::new()
            .name("perception".into())
            .spawn(move || perception_worker(estimator, || super::log::next_unparked(&jobs), results_tx, false, Some(waiter)))?;
        let scans = ScanQueue::Worker { sender: scans, worker: worker.thread().clone() };
        let mut link = Self::new(kind, scans, results, Arc::new(AtomicU64::new(0)));
        link.worker = Some(worker);
        Ok(link)
    }

    /// Send one scan order to the worker; a full queue loses the volume (counted as dropped).
    pub fn send(&self, job: PerceptionJob) {
        if !self.scans.try_send(job) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Move what the channel holds into `arrived`; false once the worker has gone.
    fn collect(&mut self) -> bool {
        loop {
            match self.results.try_recv() {
                Ok(done) => self.arrived.push_back(done),
                Err(TryRecvError::Empty) => return true,
                Err(TryRecvError::Disconnected) => return false,
            }
        }
    }

    /// Take the result of `volume_seq` if it has arrived; results of other volumes stay queued.
    pub fn take(&mut self, volume_seq: u64) -> Option<PerceptionDone> {
        self.collect();
        let index = self.arrived.iter().position(|d| d.volume_seq == volume_seq)?;
        self.arrived.remove(index)
    }

    /// Wait up to `timeout` for the result of `volume_seq` (simulated clock: perception time is
    /// modelled, so the control core waits for the worker rather than run ahead of it). Parks
    /// between looks (the worker unparks its waiter with each result): no lock, no allocation.
    pub fn wait_for(&mut self, volume_seq: u64, timeout: Duration) -> Option<PerceptionDone> {
        let deadline = Instant::now() + timeout;
        loop {
            let connected = self.collect();
            if let Some(index) = self.arrived.iter().position(|d| d.volume_seq == volume_seq) {
                return self.arrived.remove(index);
            }
            let left = deadline.checked_duration_since(Instant::now()).filter(|_| connected)?;
            std::thread::park_timeout(left.min(WAIT_POLL));
        }
    }

    /// Close the lockstep worker's queue and take its estimator back (`None` for the
    /// orchestra's worker, or when the worker panicked).
    fn stop_worker(self) -> Option<Box<dyn Estimator>> {
        let Self { scans, worker, .. } = self;
        drop(scans);
        let worker = worker?;
        worker.thread().unpark();
        worker.join().ok()
    }
}

/// Perception as the engine sees it: a worker behind channels while the run lasts; the
/// estimator itself once the run is over (for inspection: cycles then get no estimates).
pub enum PerceptionLink<'s> {
    Stopped(Box<dyn Estimator + 's>),
    Remote(RemotePerception),
}

impl PerceptionLink<'_> {
    pub fn kind(&self) -> EstimatorKind {
        match self {
            PerceptionLink::Stopped(estimator) => estimator.kind(),
            PerceptionLink::Remote(remote) => remote.kind,
        }
    }

    /// Frames dropped between the control thread and the worker.
    pub fn dropped_frames(&self) -> u64 {
        match self {
            PerceptionLink::Stopped(_) => 0,
            PerceptionLink::Remote(remote) => remote.dropped.load(Ordering::Relaxed),
        }
    }

    /// Stop a lockstep worker and hold its estimator (the orchestra's worker stops with the
    /// orchestra, [`super::Orchestra::shutdown`]).
    pub fn stop_worker(&mut self) {
        let PerceptionLink::Remote(remote) = self else { return };
        if remote.worker.is_none() {
            return;
        }
        let placeholder = PerceptionLink::Stopped(Box::new(crate::image_estimator::RejectingEstimator::new("perception worker stopped")));
        if let PerceptionLink::Remote(remote) = std::mem::replace(self, placeholder) {
            if let Some(estimator) = remote.stop_worker() {
                *self = PerceptionLink::Stopped(estimator);
            }
        }
    }
}

/// The OCT engine's adapter task: passes completed scans to the perception worker through a
/// bounded queue, dropping (and counting) frames the worker cannot take.
pub async fn oct_adapter(mut scans: mpsc::Receiver<PerceptionJob>, worker: mpsc::Sender<PerceptionJob>, dropped: Arc<AtomicU64>) {
    while let Some(job) = scans.recv().await {
        match worker.try_send(job) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(job)) => {
                dropped.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(target: "subretinal::oct", volume_seq = job.volume_seq(), "perception behind: OCT frame dropped");
            }
            Err(mpsc::error::TrySendError::Closed(_)) => break,
        }
    }
}

/// The perception worker (its own thread in lockstep, a blocking-pool thread in the orchestra):
/// one estimate per job from `next_job`, a span per job, the result back to the control thread,
/// which `waiter` (when given) is woken for. Returns the estimator when the jobs end. With
/// `background` (the wall clock) it moves to the background core(s) at SCHED_BATCH
/// ([`crate::control_core::realtime_layout`]); otherwise it runs at normal scheduling.
pub fn perception_worker(
    mut estimator: Box<dyn Estimator>,
    mut next_job: impl FnMut() -> Option<PerceptionJob>,
    results: SyncSender<PerceptionDone>,
    background: bool,
    waiter: Option<Thread>,
) -> Box<dyn Estimator> {
    if background {
        crate::control_core::realtime_layout::enter_background();
    } else {
        crate::control_core::realtime::set_normal_scheduling();
    }
    while let Some(job) = next_job() {
        let volume_seq = job.volume_seq();
        let _span = tracing::debug_span!("perception", volume_seq, estimator = ?estimator.kind()).entered();
        let started = std::time::Instant::now();
        let result = estimator.estimate(&job.order);
        tracing::debug!(target: "subretinal::perception", volume_seq, wall_ms = started.elapsed().as_secs_f64() * 1e3, rejected = ?result.rejected, "estimate");
        let pictures = job.pictures.any().then(|| estimator.pictures(&job.pictures)).flatten().map(Box::new);
        if results.send(PerceptionDone { volume_seq, result, pictures }).is_err() {
            break;
        }
        if let Some(waiter) = &waiter {
            waiter.unpark();
        }
    }
    estimator
}
