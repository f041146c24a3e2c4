//! OCT perception (SPEC §5): volumes in, estimates out. Every stage is a pure function.
//!
//! `perception` depends on no device or simulator code.
//!
//! The pipeline, stage by stage (each module has its own tests on synthetic volumes):
//! - [`io`]: NIfTI-1 `.nii`/`.nii.gz` + sidecar JSON, raw Cirrus `.img`, typed errors.
//! - [`quality`]: blank / saturated / noise-burst gates → [`Rejection`].
//! - [`distortion`]: Eq. 4.1 correction and its flat-slide calibration.
//! - [`segmentation`]: per-B-scan threshold, median + Gaussian, topmost contours, ellipse fit with
//!   the Eq. 3.1 filters, point cloud, fixed-origin voxel grid, Euclidean clustering (kiddo),
//!   needle cluster, visual tip, retina points.
//! - [`axis`]: Eq. 3.2 centres, RANSAC line. [`pose`]: SR-ICP (Eq. 3.3–3.13, LM / grid) and
//!   6-DOF ICP. [`calibration`]: Ch. 5 needle calibration and Eq. 5.7.
//! - [`surface`]: ILM by XY sampling, outlier removal, natural-neighbour filling (spade),
//!   tangent planes (Eq. 5.8), signed depth (Eq. 5.9); the RPE.
//! - [`localize()`]: all of it on one volume → [`PerceptionResult`] + [`StageTimings`].
//! - [`deformed`], [`detector`], [`bend`]: a flexible needle under the retina (Ch. 6): the
//!   Eq. 6.1 curve, ROI crops, the learned detector, and the bend its boxes measure.
//!
//! [`synthetic`] is a TEST FIXTURE (a small generator with ground truth for these tests and the
//! bench), not the product's simulator.

pub mod axis;
pub mod bend;
pub mod calibration;
pub mod deformed;
pub mod detector;
pub mod distortion;
pub mod estimate;
pub mod fusion;
pub mod geometry;
pub mod handeye;
pub mod io;
pub mod localize;
pub mod micro_trajectory;
pub mod model_fit;
pub mod needle;
pub mod pose;
pub mod quality;
pub mod retina_motion;
pub mod segmentation;
pub mod shape;
pub mod slide_scan;
pub mod stats;
pub mod surface;
pub mod synthetic;
pub mod tip_track;
pub mod volume;

pub use calibration::NeedleCalibration;
pub use estimate::{EstimatorKind, PerceptionResult, Rejection, RetinaMotion};
pub use localize::{calibrate_needle, localize, Localization, LocalizeOptions, StageTimings};
pub use needle::{NeedleKind, NeedleModel};
pub use volume::{Distortion, GroundTruth, Volume, VolumeMeta};
