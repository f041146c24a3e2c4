//! The control core: the per-cycle controller (`control`), the engine that runs one control
//! cycle of the world and its devices (`engine`, split into its roles), how it reaches its
//! devices (`orchestra`), the workflow's supervisor and typestate phases with their planners,
//! one whole run (`procedure`), the scan plan, and the real-time clock and thread layout.

pub mod control;
pub mod engine;
pub mod orchestra;
pub mod phases;
pub mod planner;
pub mod procedure;
pub mod realtime;
pub mod realtime_layout;
pub mod scan_plan;
pub mod supervisor;
pub mod tuning;
