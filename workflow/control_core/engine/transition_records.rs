//! The supervisor's transitions as the engine records them. A transition can happen inside a
//! control cycle (a trip's, an abort's), which must not allocate: each record's text is written
//! into the room of one of the records made with the engine.

use crate::recording::events::TransitionRecord;

/// Transitions a run keeps room for (a run makes a dozen or two).
pub(super) const TRANSITIONS: usize = 64;
/// Room for a state's name and for a reason (the in-cycle reasons are short).
const NAME_ROOM: usize = 32;
const REASON_ROOM: usize = 128;

/// Records with room made in advance: two per transition (the kept one, the recorded one).
pub(super) struct TransitionRecords {
    spare: Vec<TransitionRecord>,
}

impl TransitionRecords {
    pub(super) fn new() -> Self {
        let blank = || TransitionRecord {
            t: 0.0,
            from: String::with_capacity(NAME_ROOM),
            to: String::with_capacity(NAME_ROOM),
            reason: String::with_capacity(REASON_ROOM),
        };
        Self { spare: (0..2 * TRANSITIONS).map(|_| blank()).collect() }
    }

    /// The record of a transition at `t`, written into a spare record's room while any is left
    /// (a reason longer than the room grows it: only phases between cycles give such reasons).
    pub(super) fn record(&mut self, t: f64, from: &str, to: &str, reason: &str) -> TransitionRecord {
        let mut record = self.spare.pop().unwrap_or(TransitionRecord { t, from: String::new(), to: String::new(), reason: String::new() });
        record.t = t;
        for (text, value) in [(&mut record.from, from), (&mut record.to, to), (&mut record.reason, reason)] {
            text.clear();
            text.push_str(value);
        }
        record
    }
}
