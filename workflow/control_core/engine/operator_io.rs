//! The operator's side of the engine: the console polled once per cycle (never waited on), the
//! aborts and the signal that ended a run, and the bounded waits for an answer.

use super::*;

/// The operator console as the engine keeps it.
#[derive(Default)]
pub struct OperatorConsole {
    /// The console, when one is attached (polled once per cycle, never waited on).
    pub commands: Option<std::sync::mpsc::Receiver<OperatorCommand>>,
    /// Whether the console takes typed answers (approval, acknowledgement); otherwise the
    /// phases ask their closures.
    pub answers: bool,
    /// Treat SIGINT/SIGTERM as the operator's abort (the CLI's runs; never tests or campaigns).
    pub abort_on_signal: bool,
    /// An operator command a phase has not consumed yet.
    pending: Option<OperatorCommand>,
    /// Operator aborts received so far.
    aborts: u32,
    /// The signal that aborted the run, once one has.
    aborted_by_signal: Option<&'static str>,
}

impl Engine<'_> {
    /// Take the console's command of this cycle, if any. An abort is acted on at once (the
    /// supervisor leaves the procedure); other commands wait for the phase that asks.
    pub(super) fn poll_operator(&mut self) {
        let operator = &mut self.operator;
        if operator.abort_on_signal && operator.aborted_by_signal.is_none() && crate::recording::ctrlc_requested() {
            operator.aborted_by_signal = Some(crate::recording::last_signal_name().unwrap_or("signal"));
            operator.aborts += 1;
            self.dispatch(Event::AbortRequested, "operator abort (signal)");
        }
        let Some(console) = self.operator.commands.as_ref() else { return };
        if let Ok(command) = console.try_recv() {
            if command == OperatorCommand::Abort {
                self.operator.aborts += 1;
                self.dispatch(Event::AbortRequested, "operator abort");
            } else {
                self.operator.pending = Some(command);
            }
        }
    }

    /// How many aborts the operator (console or signal) has sent.
    pub fn operator_aborts(&self) -> u32 {
        self.operator.aborts
    }

    /// The signal ("SIGINT", "SIGTERM") that aborted the run, if one did.
    pub fn aborted_by_signal(&self) -> Option<&'static str> {
        self.operator.aborted_by_signal
    }

    /// Hold still, cycle by cycle, until the operator answers with one of `accepted` or
    /// `timeout` seconds pass (a missing answer is no answer, never a yes). `None` on timeout,
    /// on an abort, or without a console that takes answers.
    pub fn wait_for_operator(&mut self, accepted: &[OperatorCommand], timeout: f64, prompt: String) -> Option<OperatorCommand> {
        if self.operator.commands.is_none() || !self.operator.answers {
            return None;
        }
        self.operator.pending = None;
        self.log.log(LogEvent::Prompt(prompt));
        let state = self.state();
        let aborts = self.operator.aborts;
        let deadline = self.time + timeout;
        while self.time < deadline && self.state() == state && self.operator.aborts == aborts {
            if let Some(command) = self.operator.pending.take() {
                if accepted.contains(&command) {
                    return Some(command);
                }
            }
            self.step(&crate::control_core::control::ControlInput::default());
        }
        None
    }
}
