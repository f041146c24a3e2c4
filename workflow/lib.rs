//! subretinal: robot-assisted subretinal injection — the control core, the typestate surgical
//! workflow and its orchestration, and the command-line tool.

pub mod accuracy;
pub mod alloc_count;
pub mod bench;
pub mod campaign;
pub mod cli;
pub mod control_core;
pub mod estimator;
pub mod image_estimator;
pub mod image_retina;
pub mod pivot;
pub mod recorded_config;
pub mod scenario;
pub mod summary_plot;

/// The evidence report and the provenance of results, a crate of their own.
pub use report;
pub use report::provenance;

/// The recording, its OCT pictures and the live view, a crate of their own.
pub use recording;
pub use recording::{live, oct_images};
