//! Each monitor trips on a constructed violation of its requirement and stays quiet on a nominal
//! trajectory.
//!
//! The tests are grouped by theme in `monitors/*.rs` and included here at the crate root rather
//! than as modules, so that their names stay `monitors::<test>`: the `verified_by.tests` globs
//! of specs/requirements.toml (`monitors::depth_*`, ...) and the report fixtures name them so.

mod common;

use common::*;
use devices::kinematics::{MotorVector, A1, A2, B1, SLIDER};
use devices::MotionMode;
use nalgebra::{Point3, Vector3};
use perception::{EstimatorKind, PerceptionResult};
use safety::{RequirementId, SafetyContext, Watchdog};

include!("monitors/motion.rs");
include!("monitors/depth.rs");
include!("monitors/perception.rs");
include!("monitors/rules.rs");
