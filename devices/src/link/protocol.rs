//! The robot link's wire protocol, version 3 (`VERSION`): one fixed little-endian layout
//! (docs/protocol.md).
//!
//! ```text
//! offset  size  field
//!      0     2  magic "SR"
//!      2     1  protocol version (1)
//!      3     1  kind: 1 hello, 2 welcome, 3 step (client → server), 4 state (server → client)
//!      4     8  session id (u64; 0 in a hello)
//!     12     8  sequence number (u64), strictly increasing per sender within a session
//!     20     8  send time (u64, ns on the sender's monotonic clock)
//!     28     2  payload length n (u16)
//!     30     n  payload (per kind, below)
//!   30+n     4  CRC-32 (IEEE) of bytes 0 .. 30+n: tells corruption in transit from forgery
//!   34+n    32  HMAC-SHA256 tag of bytes 0 .. 34+n under the session key (the hello: the key file's key)
//! ```
//!
//! Decoding is total: every byte string gives either a frame or a [`DecodeError`], never a panic
//! (property-tested here, fuzzed in `fuzz/`). Nothing is allocated: frames borrow the datagram,
//! messages are fixed-size values, encoding writes into the caller's buffer.
//!
//! This module holds the layout's constants and the message types; [`encode`] (the `encoder`
//! submodule) writes them and [`Frame`] (the `decoder` submodule) reads them back.

pub use super::window::{SeqVerdict, SeqWindow};
use crate::kinematics::MotorVector;
use crate::robot::{MotorCommand, RobotState};
use crate::sim_robot::RobotFaults;
pub use decoder::{decode_any, Frame};
pub use encoder::encode;

mod decoder;
mod encoder;

pub const MAGIC: [u8; 2] = *b"SR";
pub const VERSION: u8 = 3;
pub const HEADER_LEN: usize = 30;
pub const CRC_LEN: usize = 4;
pub const TAG_LEN: usize = 32;
/// Header, CRC and tag: every datagram's fixed overhead.
pub const OVERHEAD: usize = HEADER_LEN + CRC_LEN + TAG_LEN;
/// Most operations one step may carry (a control cycle queues at most five).
pub const MAX_OPS: usize = 8;
/// Largest payload: a step of `MAX_OPS` of the largest operation.
pub const MAX_PAYLOAD: usize = 2 + MAX_OPS * (1 + FAULTS_LEN);
/// Largest datagram; fits one Ethernet frame (1472 bytes of UDP payload).
pub const MAX_DATAGRAM: usize = OVERHEAD + MAX_PAYLOAD;
pub const NONCE_LEN: usize = 16;

const COMMAND_LEN: usize = 8 + 8 + 40 + 1;
const FAULTS_LEN: usize = 40 + 40 + 8 + 5 + 8 + 5 + 5 + 40 + 5;
const HELLO_LEN: usize = NONCE_LEN + 1 + 8 + 1;
const WELCOME_LEN: usize = 2 * NONCE_LEN + 1;
const STATE_LEN: usize = 8 + 8 + 8 + 40 + 1 + 1 + 8;
/// Five f64s: the drive travel and the simulator's truth that may follow a state.
const VECTOR_LEN: usize = 40;
const TRUTH_LEN: usize = VECTOR_LEN;
/// State flags: the server holds; the simulator's truth follows; the drive travel follows.
const STATE_HELD: u8 = 1;
const STATE_TRUTH: u8 = 2;
const STATE_DRIVE: u8 = 4;

/// Datagram kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Hello = 1,
    Welcome = 2,
    Step = 3,
    State = 4,
}

impl Kind {
    fn from_byte(b: u8) -> Option<Kind> {
        match b {
            1 => Some(Kind::Hello),
            2 => Some(Kind::Welcome),
            3 => Some(Kind::Step),
            4 => Some(Kind::State),
            _ => None,
        }
    }
}

/// Why a datagram was refused before (or while) its content was read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("datagram of {0} bytes is shorter than the {OVERHEAD}-byte header, CRC and tag")]
    TooShort(usize),
    #[error("bad magic")]
    Magic,
    #[error("protocol version {0} (this build speaks {VERSION})")]
    Version(u8),
    #[error("unknown datagram kind {0}")]
    Kind(u8),
    #[error("payload length {declared} does not match the datagram's {actual} bytes")]
    Length { declared: usize, actual: usize },
    #[error("CRC mismatch (corrupted in transit)")]
    Crc,
    #[error("authentication tag mismatch (forged, or another key)")]
    Tag,
    #[error("malformed {0:?} payload")]
    Payload(Kind),
}

impl DecodeError {
    /// Whether the datagram was damaged (as opposed to well-formed but not authentic).
    pub fn is_corruption(self) -> bool {
        !matches!(self, DecodeError::Tag)
    }
}

/// The header fields of a datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub kind: Kind,
    pub session: u64,
    pub seq: u64,
    pub send_time_ns: u64,
}

/// How a session's robot time runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SessionMode {
    /// Robot time advances only by the client's `Advance` operations: one exchange per control
    /// cycle, deterministic from seed.
    Stepped,
    /// The client paces the exchanges on the wall clock; the server's watchdog counts wall time.
    WallClock,
}

/// A client's session request (tagged with the key file's key).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Hello {
    pub client_nonce: [u8; NONCE_LEN],
    pub mode: SessionMode,
    /// Simulator only: the seed a reset simulator starts from (a real robot ignores it).
    pub sim_seed: u64,
    pub reset_simulator: bool,
}

/// The server's answer: the session id (in the header) and its nonce; tagged with the new
/// session key, which proves the server holds the key file's key.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Welcome {
    pub client_nonce: [u8; NONCE_LEN],
    pub server_nonce: [u8; NONCE_LEN],
    /// Simulator only: the true motor positions at the session's start (see [`StateReport::truth`]).
    pub truth: Option<MotorVector>,
}

/// One operation of a step, executed by the server in order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Op {
    /// New motor setpoints.
    Command(MotorCommand),
    /// Let `dt` of robot time pass (s; stepped sessions). `until` is the session's robot time
    /// the client reckons after it (the sum of its advances): a server that missed earlier
    /// advances in lost steps first catches up, so robot time never falls behind the control
    /// clock for good; with nothing lost it advances by exactly `dt` (bit-identical runs).
    Advance { dt: f64, until: f64 },
    /// Cut the motor drive.
    Stop,
    /// Simulator only: the simulated hardware's fault switches (fault injection). A real
    /// robot refuses the operation.
    SimFaults(RobotFaults),
}

/// A client's step: its operations and whether it wants the state back.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Step {
    pub want_state: bool,
    ops: [Option<Op>; MAX_OPS],
    len: usize,
}

impl Step {
    /// An empty step; `want_state` asks the server for a state report.
    pub fn new(want_state: bool) -> Self {
        Step { want_state, ..Step::default() }
    }

    /// Append an operation; `Err` when the step already holds [`MAX_OPS`].
    pub fn push(&mut self, op: Op) -> Result<(), Op> {
        if self.len == MAX_OPS {
            return Err(op);
        }
        self.ops[self.len] = Some(op);
        self.len += 1;
        Ok(())
    }

    /// Append an advance of `dt` reaching the session's robot time `until`; when the step is
    /// full, merge it into the last operation if that is an advance too (the same robot time
    /// passes, in one call of the simulator instead of two).
    pub fn push_advance(&mut self, dt: f64, until: f64) -> Result<(), Op> {
        match self.push(Op::Advance { dt, until }) {
            Ok(()) => Ok(()),
            Err(op) => match self.ops[MAX_OPS - 1].as_mut() {
                Some(Op::Advance { dt: last, until: last_until }) => {
                    *last += dt;
                    *last_until = until;
                    Ok(())
                }
                _ => Err(op),
            },
        }
    }

    pub fn ops(&self) -> impl Iterator<Item = &Op> {
        self.ops[..self.len].iter().flatten()
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn clear(&mut self) {
        *self = Step::default();
    }
}

/// The server's state report, in reply to a step that asked for it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateReport {
    /// Sequence number of the step this answers.
    pub reply_to: u64,
    pub state: RobotState,
    /// The server's command watchdog holds the motors (until a fresh session re-arms it).
    pub held: bool,
    /// Commands executed in this session so far.
    pub commands_executed: u64,
    /// Simulator only, clearly apart from the robot's own data: the true motor positions, for
    /// the recording and the bounds referee. Never used by the controller or the estimator.
    pub truth: Option<MotorVector>,
}

/// A message to encode.
#[derive(Debug, Clone, Copy)]
pub enum Message<'m> {
    Hello(&'m Hello),
    Welcome(&'m Welcome),
    Step(&'m Step),
    State(&'m StateReport),
}

#[cfg(test)]
mod tests;
