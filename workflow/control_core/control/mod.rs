//! Control (SPEC §4, thesis Ch. 2): input shaping, the soft-RCM step, and the per-cycle
//! controller that runs on the control thread.

pub mod controller;
pub mod rate_limit;
pub mod rcm;

pub use controller::{needle_frame, ControlInput, ControlTelemetry, Controller, ControllerConfig};
pub use rate_limit::{InputLimits, RateLimiter};
pub use rcm::{rcm_deviation, rcm_error, rcm_fraction, RcmSolver, RcmStep, RcmStepStatus, RcmTolerances, TipMotion};
