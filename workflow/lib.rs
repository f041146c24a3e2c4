//! subretinal: robot-assisted subretinal injection — the control core, the typestate surgical
//! workflow and its orchestration, and the command-line tool.

pub mod alloc_count;
pub mod bench;
pub mod cli_support;
pub mod control;
pub mod pivot;
pub mod planner;
pub mod realtime;
pub mod run;
pub mod report;
pub mod scenario;
pub mod supervisor;
pub mod estimator;
pub mod image_estimator;
pub mod engine;
pub mod recording;
pub mod faults;
pub mod phases;
pub mod procedure;
pub mod realtime_run;
pub mod recording_glue;
pub mod bounds;
pub mod campaign;
pub mod calibration_cli;
pub mod perception_cli;
