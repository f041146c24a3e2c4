//! The operator's side of the engine: the console polled once per cycle (never waited on), the
//! aborts and the signal that ended a run, and the bounded waits for an answer.

use super::*;

impl Engine<'_> {
    /// Take the console's command of this cycle, if any. An abort is acted on at once (the
    /// supervisor leaves the procedure); other commands wait for the phase that asks.
    pub(super) fn poll_operator(&mut self) {
        if self.abort_on_signal && self.aborted_by_signal.is_none() && crate::recording::ctrlc_requested() {
            self.aborted_by_signal = Some(crate::recording::last_signal_name().unwrap_or("signal"));
            self.operator_aborts += 1;
            self.dispatch(Event::AbortRequested, "operator abort (signal)");
        }
        let Some(console) = self.operator.as_ref() else { return };
        if let Ok(command) = console.try_recv() {
            if command == OperatorCommand::Abort {
                self.operator_aborts += 1;
                self.dispatch(Event::AbortRequested, "operator abort");
            } else {
                self.operator_pending = Some(command);
            }
        }
    }

    /// How many aborts the operator (console or signal) has sent.
    pub fn operator_aborts(&self) -> u32 {
        self.operator_aborts
    }

    /// The signal ("SIGINT", "SIGTERM") that aborted the run, if one did.
    pub fn aborted_by_signal(&self) -> Option<&'static str> {
        self.aborted_by_signal
    }

    /// Hold still, cycle by cycle, until the operator answers with one of `accepted` or
    /// `timeout` seconds pass (a missing answer is no answer, never a yes). `None` on timeout,
    /// on an abort, or without a console that takes answers.
    pub fn wait_for_operator(&mut self, accepted: &[OperatorCommand], timeout: f64, prompt: String) -> Option<OperatorCommand> {
        if self.operator.is_none() || !self.operator_answers {
            return None;
        }
        self.operator_pending = None;
        self.log.log(LogEvent::Prompt(prompt));
        let state = self.state();
        let aborts = self.operator_aborts;
        let deadline = self.time + timeout;
        while self.time < deadline && self.state() == state && self.operator_aborts == aborts {
            if let Some(command) = self.operator_pending.take() {
                if accepted.contains(&command) {
                    return Some(command);
                }
            }
            self.step(&crate::control_core::control::ControlInput::default());
        }
        None
    }
}
