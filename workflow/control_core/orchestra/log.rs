//! Logging from the control core without logging on the control thread (SPEC §4): the core
//! hands [`LogEvent`]s through a bounded queue (counting what a full queue drops) to a logger
//! that emits the `tracing` events — the orchestra's logger task, or in lockstep a logger thread
//! of its own. In-line logging is left for engines that run without either.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, TryRecvError};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;

/// Capacity of the lockstep logger thread's queue.
const LOG_THREAD_QUEUE: usize = 1024;

/// How long an idle consumer thread (the lockstep logger, the perception worker) sleeps before
/// it looks again without being woken (it is woken with each item, and so sees a closed queue).
pub(crate) const CONSUMER_NAP: Duration = Duration::from_millis(100);

/// The next item from `queue` for a consumer thread that its producer unparks after each send,
/// so that the producer never takes the channel's waker lock; `None` once the queue is closed.
pub(crate) fn next_unparked<T>(queue: &std::sync::mpsc::Receiver<T>) -> Option<T> {
    loop {
        match queue.try_recv() {
            Ok(item) => return Some(item),
            Err(TryRecvError::Empty) => std::thread::park_timeout(CONSUMER_NAP),
            Err(TryRecvError::Disconnected) => return None,
        }
    }
}

/// One loggable thing that happened in the control core.
#[derive(Debug, Clone)]
pub enum LogEvent {
    Transition {
        t: f64,
        from: &'static str,
        to: &'static str,
        reason: safety::InlineText,
    },
    Trip {
        t: f64,
        requirement: safety::RequirementId,
        message: safety::InlineText,
    },
    Fault {
        t: f64,
        id: crate::campaign::faults::FaultKind,
    },
    EmergencyStop {
        t: f64,
    },
    PhaseEntered {
        t: f64,
        name: &'static str,
    },
    InsertionApproved {
        t: f64,
    },
    /// A question for the operator (printed, not logged).
    Prompt(String),
}

impl LogEvent {
    /// Emit as a `tracing` event (or print a prompt), on whatever thread calls it.
    pub fn emit(&self) {
        match self {
            LogEvent::Transition { t, from, to, reason } => tracing::info!(target: "subretinal::workflow", t, from, to, reason = reason.as_str(), "transition"),
            LogEvent::Trip { t, requirement, message } => {
                tracing::warn!(target: "subretinal::safety", t, requirement = requirement.as_str(), message = message.as_str(), "safety trip")
            }
            LogEvent::Fault { t, id } => tracing::warn!(target: "subretinal::campaign::faults", t, id = id.as_str(), "fault injected"),
            LogEvent::EmergencyStop { t } => tracing::warn!(target: "subretinal::safety", t, "emergency stop: motor drive cut"),
            LogEvent::PhaseEntered { t, name } => tracing::info!(target: "subretinal::workflow", t, phase = name, "phase"),
            LogEvent::InsertionApproved { t } => tracing::info!(target: "subretinal::workflow", t, "insertion approved"),
            LogEvent::Prompt(text) => {
                use std::io::Write;
                let mut out = std::io::stdout().lock();
                let _ = writeln!(out, "{text}");
                let _ = out.flush();
            }
        }
    }
}

/// Where the control core's log events go.
pub enum LogPort {
    /// Emit at once (engines without a logger).
    Inline,
    /// Queue for the orchestra's logger task; `dropped` counts events a full queue refused.
    Queued { sender: mpsc::Sender<LogEvent>, dropped: Arc<AtomicU64> },
    /// Queue for the lockstep logger thread, woken with each event.
    Thread { sender: SyncSender<LogEvent>, dropped: Arc<AtomicU64>, logger: std::thread::JoinHandle<()> },
}

impl LogPort {
    /// Start the lockstep logger thread.
    pub fn spawn_thread() -> std::io::Result<Self> {
        let (sender, events) = std::sync::mpsc::sync_channel::<LogEvent>(LOG_THREAD_QUEUE);
        let logger = std::thread::Builder::new().name("logger".into()).spawn(move || {
            while let Some(event) = next_unparked(&events) {
                event.emit();
            }
        })?;
        Ok(LogPort::Thread { sender, dropped: Arc::new(AtomicU64::new(0)), logger })
    }

    pub fn log(&self, event: LogEvent) {
        match self {
            LogPort::Inline => event.emit(),
            LogPort::Queued { sender, dropped } => {
                if sender.try_send(event).is_err() {
                    dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
            LogPort::Thread { sender, dropped, logger } => {
                if sender.try_send(event).is_err() {
                    dropped.fetch_add(1, Ordering::Relaxed);
                }
                logger.thread().unpark();
            }
        }
    }

    /// Let the lockstep logger thread emit what is queued and stop (logging in-line after).
    pub fn finish(&mut self) {
        if let LogPort::Thread { sender, logger, .. } = std::mem::replace(self, LogPort::Inline) {
            drop(sender);
            logger.thread().unpark();
            let _ = logger.join();
        }
    }

    pub fn is_inline(&self) -> bool {
        matches!(self, LogPort::Inline)
    }
}

/// The logger task: emits what the control core queued.
pub async fn logger(mut events: mpsc::Receiver<LogEvent>) {
    while let Some(event) = events.recv().await {
        event.emit();
    }
}
