//! OCT perception (SPEC §5): volumes in, estimates out. Every stage is a pure function.
//!
//! `perception` depends on no device or simulator code.

pub mod axis;
pub mod calibration;
pub mod distortion;
pub mod estimate;
pub mod geometry;
pub mod io;
pub mod localize;
pub mod needle;
pub mod pose;
pub mod quality;
pub mod segmentation;
pub mod shape;
pub mod surface;
pub mod synthetic;
pub mod volume;

pub use calibration::NeedleCalibration;
pub use estimate::{EstimatorKind, PerceptionResult, Rejection};
pub use localize::{calibrate_needle, localize, Localization, LocalizeOptions, StageTimings};
pub use needle::{NeedleKind, NeedleModel};
pub use volume::{Distortion, GroundTruth, Volume, VolumeMeta};
