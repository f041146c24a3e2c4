//! How acquisitions reach perception: in-line (the estimator runs on the control thread at the
//! end of the simulated acquisition, the deterministic default) or through the OCT adapter task
//! and a perception worker on tokio's blocking pool, off the runtime's core threads.
//!
//! The engine keeps the scan schedule (a volume is complete `a_scans × b_scans` A-scans at the
//! OCT's A-scan rate after its request) and sends a scan order (the request and what the workflow knows, no
//! ground truth) at the end of each scan. The OCT adapter task buffers at most [`FRAME_QUEUE`]
//! orders for the worker and drops (and counts) the rest, as a frame grabber does; the worker
//! has the pipeline take the acquisition from its OCT device (`devices::OctDevice`), estimates
//! and sends the result back on a bounded channel.

use crate::estimator::{AcquisitionPictures, Estimator, PictureRequest, ScanOrder};
use perception::EstimatorKind;
use perception::PerceptionResult;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::Arc;
use tokio::sync::mpsc;

/// Volumes the OCT adapter holds for a busy perception worker before it drops frames.
pub const FRAME_QUEUE: usize = 4;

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

/// The control-side end of the perception pipeline's channels.
pub struct RemotePerception {
    pub kind: EstimatorKind,
    pub scans: mpsc::Sender<PerceptionJob>,
    pub results: Receiver<PerceptionDone>,
    /// Results that arrived before the engine asked for them.
    pub arrived: std::collections::VecDeque<PerceptionDone>,
    /// Frames the OCT adapter dropped because the worker was behind.
    pub dropped: Arc<AtomicU64>,
}

impl RemotePerception {
    /// Take the result of `volume_seq` if it has arrived; results of other volumes stay queued.
    pub fn take(&mut self, volume_seq: u64) -> Option<PerceptionDone> {
        while let Ok(done) = self.results.try_recv() {
            self.arrived.push_back(done);
        }
        let index = self.arrived.iter().position(|d| d.volume_seq == volume_seq)?;
        self.arrived.remove(index)
    }

    /// Wait up to `timeout` for the result of `volume_seq` (simulated clock: perception time is
    /// modelled, so the control core waits for the worker rather than run ahead of it).
    pub fn wait_for(&mut self, volume_seq: u64, timeout: std::time::Duration) -> Option<PerceptionDone> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            if let Some(result) = self.take(volume_seq) {
                return Some(result);
            }
            let left = deadline.checked_duration_since(std::time::Instant::now())?;
            match self.results.recv_timeout(left) {
                Ok(done) => self.arrived.push_back(done),
                Err(_) => return None,
            }
        }
    }
}

/// Perception as the engine sees it.
pub enum PerceptionLink<'s> {
    Inline(Box<dyn Estimator + 's>),
    Remote(RemotePerception),
}

impl PerceptionLink<'_> {
    pub fn kind(&self) -> EstimatorKind {
        match self {
            PerceptionLink::Inline(estimator) => estimator.kind(),
            PerceptionLink::Remote(remote) => remote.kind,
        }
    }

    /// Frames dropped between the OCT adapter and the worker.
    pub fn dropped_frames(&self) -> u64 {
        match self {
            PerceptionLink::Inline(_) => 0,
            PerceptionLink::Remote(remote) => remote.dropped.load(Ordering::Relaxed),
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

/// The perception worker (a blocking-pool thread): one estimate per job, a span per job, the
/// result back to the control thread. Returns the estimator when the queue closes. With
/// `background` (the wall clock) it moves to the background core(s) at SCHED_BATCH
/// ([`crate::realtime_layout`]); otherwise it runs at normal scheduling.
pub fn perception_worker(
    mut estimator: Box<dyn Estimator>,
    mut jobs: mpsc::Receiver<PerceptionJob>,
    results: SyncSender<PerceptionDone>,
    background: bool,
) -> Box<dyn Estimator> {
    if background {
        crate::realtime_layout::enter_background();
    } else {
        crate::realtime::set_normal_scheduling();
    }
    while let Some(job) = jobs.blocking_recv() {
        let volume_seq = job.volume_seq();
        let _span = tracing::debug_span!("perception", volume_seq, estimator = ?estimator.kind()).entered();
        let started = std::time::Instant::now();
        let result = estimator.estimate(&job.order);
        tracing::debug!(target: "subretinal::perception", volume_seq, wall_ms = started.elapsed().as_secs_f64() * 1e3, rejected = ?result.rejected, "estimate");
        let pictures = job.pictures.any().then(|| estimator.pictures(&job.pictures)).flatten().map(Box::new);
        if results.send(PerceptionDone { volume_seq, result, pictures }).is_err() {
            break;
        }
    }
    estimator
}
