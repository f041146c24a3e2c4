//! Device models and adapters: the robot's kinematic model, its parameters, the eye, and the
//! simulated hardware behind the same traits as real devices.
//!
//! `devices` depends on neither the workflow nor the safety monitor.

pub mod config;
pub mod eye;
pub mod kinematics;
pub mod link;
pub mod master;
pub mod oct;
pub mod oct_device;
pub mod params;
pub mod robot;
pub mod sim_robot;
pub mod surrogate;

pub use config::ConfigError;
pub use eye::{EyeModel, EyeParams};
pub use kinematics::{IkError, MotorVector, NeedlePose, RobotGeometry};
pub use master::{MasterInput, MasterSample, ScriptedOperator};
pub use oct_device::{Acquisition, OctDevice, OctDeviceError, PerceptionFaults, ReplayOct, ScanMetadata, ScanPattern, ScanRequest, SimulatedOct};
pub use params::{LinkParams, RobotParams};
pub use robot::{DeviceError, MotionMode, MotorCommand, Robot, RobotState, RobotStatus};
pub use sim_robot::{RobotFaults, SimRobot};
pub use surrogate::SurrogateEstimator;
