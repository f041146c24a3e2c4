//! A run's injected faults as the control cycle consults them: each waits for its trigger (a run
//! time, or seconds after the supervisor first enters a phase), decided without allocating, with
//! what its activation records prepared when the run is set up.

use super::{FaultSpec, Trigger};
use crate::recording::events::FaultRecord;

/// The supervisor states a run can enter (the phase-entry table's capacity).
const PHASES: usize = 32;

/// A fault waiting for its trigger, with its recording prepared.
struct WaitingFault {
    spec: FaultSpec,
    record_id: String,
    record_params: String,
}

/// A fault whose trigger has come: activate `spec`, record `record`, then file it as fired.
pub struct DueFault {
    pub spec: FaultSpec,
    pub record: FaultRecord,
}

/// The waiting faults in the order given, when each phase was first seen, and what fired.
pub struct FaultTimeline {
    waiting: Vec<Option<WaitingFault>>,
    waiting_count: usize,
    phase_entered: Vec<(&'static str, f64)>,
    /// (fault, activation time), in activation order.
    pub fired: Vec<(FaultSpec, f64)>,
}

impl FaultTimeline {
    /// The run's `faults`, all waiting, in the order given.
    pub fn new(faults: Vec<FaultSpec>) -> Self {
        let waiting: Vec<Option<WaitingFault>> = faults
            .iter()
            .map(|spec| Some(WaitingFault { spec: spec.clone(), record_id: spec.id.as_str().to_string(), record_params: spec.params_text() }))
            .collect();
        // Each fault fires once; the run may file the configuration's faults once more itself.
        let fired = Vec::with_capacity(2 * waiting.len());
        Self { waiting_count: waiting.len(), waiting, phase_entered: Vec::with_capacity(PHASES), fired }
    }

    /// Faults still waiting for their trigger.
    pub fn pending(&self) -> impl Iterator<Item = &FaultSpec> {
        self.waiting.iter().flatten().map(|w| &w.spec)
    }

    /// The first waiting fault (in the order given) whose trigger has come at `time` in `phase`;
    /// call until `None`. While any fault waits, the first time `phase` is seen is its entry.
    pub fn take_due(&mut self, time: f64, phase: &'static str) -> Option<DueFault> {
        if self.waiting_count == 0 {
            return None;
        }
        if !self.phase_entered.iter().any(|(name, _)| *name == phase) {
            self.phase_entered.push((phase, time));
        }
        let entered = &self.phase_entered;
        let is_due = |spec: &FaultSpec| match &spec.trigger {
            Trigger::Time { t } => time >= *t,
            Trigger::Phase { phase: p, after } => entered.iter().find(|(name, _)| name == p).is_some_and(|(_, start)| time >= start + after),
        };
        let slot = self.waiting.iter_mut().find(|slot| slot.as_ref().is_some_and(|w| is_due(&w.spec)))?;
        let due = slot.take()?;
        self.waiting_count -= 1;
        Some(DueFault { record: FaultRecord { t: time, id: due.record_id, params: due.record_params }, spec: due.spec })
    }
}
