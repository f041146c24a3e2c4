//! The `subretinal` command's exit statuses, so scripts and CI can gate on them (README "Exit
//! statuses"). Commands return an [`ExitStatus`]; errors are classified by their cause chain:
//! bad input (a file, flag or value the user can fix) or an internal error.

/// How a command ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExitStatus {
    /// The command did what was asked (`run`: the procedure is done).
    Done,
    /// It ran, and the result is negative: a campaign run failed, `replay --verify` mismatched.
    Failed,
    /// Bad input: an unreadable or invalid file, flag or value (the message names it).
    BadInput,
    /// `run`: the procedure aborted and the robot reached a safe state (hold or retracted).
    AbortedSafely,
    /// `run`: the procedure ended in an emergency stop (motor drive cut).
    EmergencyStop,
    /// `run`: the procedure aborted and did not reach a safe state.
    AbortedUnsafe,
    /// A failure of the program or its environment (an I/O error writing results, a thread
    /// that could not start or panicked).
    Internal,
}

impl ExitStatus {
    /// The process exit code. 2 matches clap's own code for a bad command line.
    pub fn code(self) -> i32 {
        match self {
            ExitStatus::Done => 0,
            ExitStatus::Failed => 1,
            ExitStatus::BadInput => 2,
            ExitStatus::AbortedSafely => 3,
            ExitStatus::EmergencyStop => 4,
            ExitStatus::AbortedUnsafe => 5,
            ExitStatus::Internal => 70,
        }
    }

    /// The status of a finished run from its summary.
    pub fn of_run(summary: &crate::control_core::procedure::RunSummary) -> Self {
        if summary.outcome == crate::control_core::procedure::Outcome::Done {
            ExitStatus::Done
        } else if summary.final_state == "estop" {
            ExitStatus::EmergencyStop
        } else if summary.safe_state_reached {
            ExitStatus::AbortedSafely
        } else {
            ExitStatus::AbortedUnsafe
        }
    }

    /// Bad input when any cause in the chain is an input error, otherwise internal.
    pub fn of_error(error: &anyhow::Error) -> Self {
        let input = error.chain().any(|cause| {
            cause.is::<InputError>()
                || cause.is::<devices::config::ConfigError>()
                || cause.is::<safety::WatchdogError>()
                || cause.is::<crate::campaign::faults::FaultError>()
                || cause.is::<crate::campaign::plan::CampaignError>()
                || cause.is::<perception::io::VolumeIoError>()
                || cause.is::<perception::calibration::CalibrationFileError>()
                || cause.is::<perception::distortion::CalibrationError>()
                || cause.is::<devices::link::KeyError>()
                || cause.is::<devices::kinematics::IkError>()
                || cause.is::<clap::Error>()
                || matches!(cause.downcast_ref::<crate::recording::RecordingError>(), Some(crate::recording::RecordingError::NotARecording { .. }))
        });
        if input {
            ExitStatus::BadInput
        } else {
            ExitStatus::Internal
        }
    }
}

/// A flag, file or value the user gave that cannot be used; the message says which and the
/// allowed range.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct InputError(pub String);

/// An `anyhow::Error` holding an [`InputError`] from a format string.
#[macro_export]
macro_rules! input_error {
    ($($arg:tt)*) => {
        anyhow::Error::new($crate::cli::exit_status::InputError(format!($($arg)*)))
    };
}

/// `bail!` with an [`InputError`], so the command exits with [`ExitStatus::BadInput`].
#[macro_export]
macro_rules! bail_input {
    ($($arg:tt)*) => {
        return Err($crate::input_error!($($arg)*))
    };
}
