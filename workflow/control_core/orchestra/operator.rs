//! The operator's console as an input device: an async task that turns typed answers into
//! [`OperatorCommand`]s on a bounded channel the control core polls each cycle (never
//! blocking it), so approvals and acknowledgements wait in held control cycles, under a timeout.

use std::sync::mpsc::SyncSender;
use tokio::io::AsyncBufReadExt;

/// What the operator can say.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OperatorCommand {
    /// "y": approve the insertion.
    Approve,
    /// "n": reject the insertion.
    Reject,
    /// "ack": acknowledge a latched trip.
    Acknowledge,
    /// "abort" (or SIGINT/SIGTERM, which the engine polls itself): abort the procedure (hold,
    /// retract when permitted).
    Abort,
}

impl OperatorCommand {
    /// Parse one typed line; `None` for anything else.
    pub fn parse(line: &str) -> Option<Self> {
        match line.trim().to_ascii_lowercase().as_str() {
            "y" | "yes" | "approve" => Some(Self::Approve),
            "n" | "no" | "reject" => Some(Self::Reject),
            "a" | "ack" | "acknowledge" => Some(Self::Acknowledge),
            "abort" | "stop" => Some(Self::Abort),
            _ => None,
        }
    }
}

/// Turn typed lines into commands when `read_stdin` (SIGINT/SIGTERM reach the engine directly,
/// see [`crate::control_core::procedure::RunMode::abort_on_signal`]). Ends when the control core's end of the
/// channel closes or the orchestra aborts the task.
pub async fn operator_console(commands: SyncSender<OperatorCommand>, read_stdin: bool) {
    let Some(mut lines) = read_stdin.then(|| tokio::io::BufReader::new(tokio::io::stdin()).lines()) else {
        return std::future::pending().await;
    };
    while let Ok(Some(text)) = lines.next_line().await {
        match OperatorCommand::parse(&text) {
            Some(command) => {
                if commands.try_send(command).is_err() {
                    break;
                }
            }
            None => eprintln!("operator: '{}' not understood (y, n, ack, abort)", text.trim()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn typed_answers_parse_and_others_do_not() {
        assert_eq!(OperatorCommand::parse(" Y\n"), Some(OperatorCommand::Approve));
        assert_eq!(OperatorCommand::parse("no"), Some(OperatorCommand::Reject));
        assert_eq!(OperatorCommand::parse("ack"), Some(OperatorCommand::Acknowledge));
        assert_eq!(OperatorCommand::parse("abort"), Some(OperatorCommand::Abort));
        assert_eq!(OperatorCommand::parse("maybe"), None);
        assert_eq!(OperatorCommand::parse(""), None);
    }
}
