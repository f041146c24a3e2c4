//! Recording and replay (SPEC §10).
//!
//! The control thread hands [`events::RecordEvent`]s to a [`RecorderHandle`], which never blocks
//! (a full queue drops and counts the event). A dedicated writer thread owns the MCAP writer,
//! turns the events into JSON messages with Foxglove's well-known schemas where one fits, and
//! finishes the file (summary section included) when the run finishes, when every handle is
//! dropped (abort, error, panic unwinding), or on Ctrl-C after [`install_ctrlc_flush`].
//! Chunks are closed at least every [`RecorderOptions::flush_interval`], so even a killed process
//! leaves a readable prefix. [`read_recording`] reads a file back (also a truncated one) and
//! [`replay_text`] summarises it for `subretinal replay`.

pub mod events;
pub mod live;
pub mod messages;
pub mod oct_images;

mod base64;
mod bounded_records;
mod ctrlc;
pub mod reader;
pub mod schemas;
pub mod writer;

pub use ctrlc::{ctrlc_requested, exit_on_second_signal, install_ctrlc_flush, last_signal_name, second_signal, signal_exit_status};
pub use reader::{
    check_monotonic_log_times, read_recording, read_recording_with, replay_text, ChannelInfo, CycleSeries, EstimateEntry, PhaseSpan, PointCloudInfo,
    ReadOptions, RecordingContents, SummaryStats,
};
pub use writer::{topics, FinishedBy, Recorder, RecorderHandle, RecorderJoin, RecorderOptions, RecordingStats};

pub use base64::{decode as base64_decode, encode as base64_encode};

use std::path::PathBuf;

/// What an imaging estimator kept of one acquisition for the recording: its pictures with the
/// estimate drawn on them, the whole volume when asked for (`run --record-volumes`), and the
/// inputs that went into the estimate beside the volume, so the pipeline can run on it again.
#[derive(Debug, Clone, PartialEq)]
pub struct AcquisitionPictures {
    pub volume_seq: u64,
    pub inputs: devices::oct_device::AcquisitionInputs,
    pub images: Vec<oct_images::OctImage>,
    pub volume: Option<perception::Volume>,
}

/// Everything that can go wrong while recording or reading a recording.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("cannot {action} recording {path}: {source}")]
    File {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file does not start with the MCAP magic: not a recording at all.
    #[error("{path} is not an MCAP recording (it does not start with the MCAP magic bytes)")]
    NotARecording { path: PathBuf },
    #[error("recording I/O: {0}")]
    Io(#[from] std::io::Error),
    #[error("MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// The writer thread stopped with an error (its message; the file was finished if possible).
    #[error("recorder writer thread: {0}")]
    Writer(String),
    #[error("recorder writer thread panicked")]
    Panicked,
    #[error("cannot spawn the recorder writer thread: {0}")]
    Spawn(std::io::Error),
    #[error("cannot install the Ctrl-C handler: {0}")]
    Signal(std::io::Error),
    #[error("invalid recorder options: {0}")]
    Options(String),
    /// The file is damaged or ends early (where, and what was wrong).
    #[error("{0}")]
    Damaged(String),
}

pub type Result<T, E = RecordingError> = std::result::Result<T, E>;
