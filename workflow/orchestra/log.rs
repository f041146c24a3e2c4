//! Logging from the control core without logging on the control thread (SPEC §4): with the
//! orchestra running, the core hands [`LogEvent`]s to a logger task through a bounded queue
//! (counting what a full queue drops) and the task emits the `tracing` events; in lockstep the
//! core logs in-line (there is no real-time thread to protect).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use tokio::sync::mpsc;

/// One loggable thing that happened in the control core.
#[derive(Debug, Clone)]
pub enum LogEvent {
    Transition {
        t: f64,
        from: &'static str,
        to: &'static str,
        reason: String,
    },
    Trip {
        t: f64,
        requirement: safety::RequirementId,
        message: String,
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
    /// Emit at once (lockstep runs).
    Inline,
    /// Queue for the logger task; `dropped` counts events a full queue refused.
    Queued { sender: mpsc::Sender<LogEvent>, dropped: Arc<AtomicU64> },
}

impl LogPort {
    pub fn log(&self, event: LogEvent) {
        match self {
            LogPort::Inline => event.emit(),
            LogPort::Queued { sender, dropped } => {
                if sender.try_send(event).is_err() {
                    dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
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
