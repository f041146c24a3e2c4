//! The independent safety monitor: its own validated limits, the watchdog's monitors, and the
//! safety gate between the controller and the robot adapter (SPEC §8).
//!
//! `safety` never depends on the workflow: it reads raw device streams and perception results.

pub mod limits;

pub use limits::Limits;
