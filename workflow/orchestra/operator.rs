//! The operator's console as an input device: an async task that turns typed answers and Ctrl-C
//! into [`OperatorCommand`]s on a bounded channel the control core polls each cycle (never
//! blocking it), so approvals and acknowledgements wait in held control cycles, under a timeout.

use std::sync::mpsc::SyncSender;
use std::time::Duration;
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
    /// Ctrl-C, SIGTERM or "abort": abort the procedure (hold, retract when permitted).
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

/// Watch for Ctrl-C (the recording's signal flag) and, when `read_stdin`, typed commands.
/// Ctrl-C is sent as one `Abort`; a second Ctrl-C ends the process (the handler resets itself).
pub async fn operator_console(commands: SyncSender<OperatorCommand>, read_stdin: bool) {
    let mut lines = read_stdin.then(|| tokio::io::BufReader::new(tokio::io::stdin()).lines());
    let mut poll = tokio::time::interval(Duration::from_millis(20));
    let mut abort_sent = false;
    loop {
        tokio::select! {
            line = async { match lines.as_mut() { Some(l) => l.next_line().await, None => std::future::pending().await } } => {
                match line {
                    Ok(Some(text)) => match OperatorCommand::parse(&text) {
                        Some(command) => {
                            if commands.try_send(command).is_err() {
                                break;
                            }
                        }
                        None => eprintln!("operator: '{}' not understood (y, n, ack, abort)", text.trim()),
                    },
                    // End of input: keep watching Ctrl-C only.
                    _ => lines = None,
                }
            }
            _ = poll.tick() => {
                if !abort_sent && crate::recording::ctrlc_requested() {
                    abort_sent = true;
                    if commands.try_send(OperatorCommand::Abort).is_err() {
                        break;
                    }
                }
            }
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
