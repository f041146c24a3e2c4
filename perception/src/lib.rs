//! OCT perception (SPEC §5): volumes in, estimates out. Every stage is a pure function.
//!
//! `perception` depends on no device or simulator code.

pub mod estimate;
pub mod needle;
pub mod volume;

pub use estimate::{EstimatorKind, PerceptionResult, Rejection};
pub use needle::{NeedleKind, NeedleModel};
pub use volume::{Distortion, GroundTruth, Volume, VolumeMeta};
