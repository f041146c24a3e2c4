//! The robot adapter trait and the values that cross it.
//!
//! The same trait fronts real hardware and the simulator ([`crate::sim_robot::SimRobot`]).
//! Its methods are async so a network adapter can await its link; the simulator's futures are
//! always ready, which lets the deterministic lockstep runner poll them without a runtime.

use crate::kinematics::MotorVector;
use serde::{Deserialize, Serialize};

/// Motion modes of SPEC §4. The supervisor grants one per phase; the safety gate checks every
/// command against the granted mode (SR-MODE).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MotionMode {
    /// Tip displacement applied directly; only outside the eye.
    Free,
    /// Pivoting and advancing about the registered RCM point (Algorithm 1).
    Rcm,
    /// Only the slider advances (or withdraws).
    Insertion,
    /// No motion: the setpoint is frozen.
    Hold,
    /// Slider outward only.
    Retract,
}

impl MotionMode {
    pub const ALL: [MotionMode; 5] = [MotionMode::Free, MotionMode::Rcm, MotionMode::Insertion, MotionMode::Hold, MotionMode::Retract];

    /// One byte per mode, its index in [`Self::ALL`]: how the gate's atomic and the wire
    /// protocol carry it.
    pub fn code(self) -> u8 {
        match self {
            MotionMode::Free => 0,
            MotionMode::Rcm => 1,
            MotionMode::Insertion => 2,
            MotionMode::Hold => 3,
            MotionMode::Retract => 4,
        }
    }

    /// The mode of a [`Self::code`]; `None` for any other byte.
    pub fn from_code(code: u8) -> Option<MotionMode> {
        Self::ALL.get(code as usize).copied()
    }

    pub fn name(self) -> &'static str {
        match self {
            MotionMode::Free => "free",
            MotionMode::Rcm => "rcm",
            MotionMode::Insertion => "insertion",
            MotionMode::Hold => "hold",
            MotionMode::Retract => "retract",
        }
    }
}

/// Health the robot controller reports with each state packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RobotStatus {
    #[default]
    Ok,
    /// The low-level controller stopped the motors (end stop, e-stop, lost link).
    Stopped,
    /// A motor reported an internal fault.
    Fault,
    /// The adapter has lost the robot: no state report came for its link's loss threshold of
    /// consecutive exchanges (`specs/robot.toml` `link.lost_after_exchanges`). The encoders are
    /// the last ones received, the sequence number repeats.
    LinkLost,
}

/// One raw state packet from the robot: what the encoders read, stamped by the robot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    /// Packet sequence number, +1 per packet; gaps reveal lost packets.
    pub seq: u64,
    /// Robot-side time stamp of the encoder sample (s).
    pub time: f64,
    /// Encoder positions (m), quantised to the encoder resolution.
    pub encoders: MotorVector,
    pub status: RobotStatus,
    /// Net travel each motor's drive has issued (m, signed, cumulative): a stick-slip drive
    /// counts the steps it emits in open loop, independent of the encoder. `None` for a robot
    /// that does not report it. A drive that issues travel while its encoder reads bit-identical
    /// has a frozen encoder or a stalled carriage (SR-PLAUS).
    #[serde(default)]
    pub drive_travel: Option<MotorVector>,
}

/// One motion command: absolute motor setpoints for the low-level PID, tagged with the mode the
/// controller believes it is in (the gate checks the tag against the granted mode).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MotorCommand {
    pub seq: u64,
    /// Controller time at which the command was produced (s).
    pub time: f64,
    pub setpoint: MotorVector,
    pub mode: MotionMode,
}

/// Why a device call failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeviceError {
    #[error("robot link lost: {0}")]
    LinkLost(String),
    #[error("no state packet available yet")]
    NoData,
    #[error("command rejected by the device: {0}")]
    Rejected(String),
}

/// A robot: real hardware over a link, or the simulator.
#[allow(async_fn_in_trait)]
pub trait Robot: Send {
    /// The latest encoder state.
    async fn read_state(&mut self) -> Result<RobotState, DeviceError>;
    /// Send new setpoints to the low-level controller.
    async fn send_command(&mut self, command: &MotorCommand) -> Result<(), DeviceError>;
    /// Stop all motors where they are (setpoint := current position).
    async fn stop(&mut self) -> Result<(), DeviceError>;
}

/// Poll a future that is known to complete without waiting (the simulator's), without a
/// runtime. Returns `None` if it would have blocked.
pub fn poll_ready<F: std::future::Future>(future: F) -> Option<F::Output> {
    let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
    let mut future = std::pin::pin!(future);
    match future.as_mut().poll(&mut cx) {
        std::task::Poll::Ready(v) => Some(v),
        std::task::Poll::Pending => None,
    }
}
