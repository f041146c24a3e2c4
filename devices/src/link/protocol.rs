//! The robot link's wire protocol, version 1: one fixed little-endian layout (docs/protocol.md).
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

use super::key::{Mac, SessionKey};
pub use super::window::{SeqVerdict, SeqWindow};
use crate::kinematics::MotorVector;
use crate::robot::{MotionMode, MotorCommand, RobotState, RobotStatus};
use crate::sim_robot::RobotFaults;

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

/// A structurally valid datagram whose CRC holds; its tag is checked by [`Frame::verify`].
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    pub header: Header,
    payload: &'a [u8],
    authenticated: &'a [u8],
    tag: &'a [u8],
}

impl<'a> Frame<'a> {
    /// Check the framing and the CRC.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, DecodeError> {
        if bytes.len() < OVERHEAD {
            return Err(DecodeError::TooShort(bytes.len()));
        }
        if bytes[0..2] != MAGIC {
            return Err(DecodeError::Magic);
        }
        if bytes[2] != VERSION {
            return Err(DecodeError::Version(bytes[2]));
        }
        let kind = Kind::from_byte(bytes[3]).ok_or(DecodeError::Kind(bytes[3]))?;
        let mut r = Reader::new(&bytes[4..HEADER_LEN]);
        let (session, seq, send_time_ns) = (r.u64(), r.u64(), r.u64());
        let declared = r.u16() as usize;
        if declared > MAX_PAYLOAD || bytes.len() != OVERHEAD + declared {
            return Err(DecodeError::Length { declared, actual: bytes.len() });
        }
        let crc_at = HEADER_LEN + declared;
        let crc = u32::from_le_bytes([bytes[crc_at], bytes[crc_at + 1], bytes[crc_at + 2], bytes[crc_at + 3]]);
        if crc32fast::hash(&bytes[..crc_at]) != crc {
            return Err(DecodeError::Crc);
        }
        Ok(Frame {
            header: Header { kind, session, seq, send_time_ns },
            payload: &bytes[HEADER_LEN..crc_at],
            authenticated: &bytes[..crc_at + CRC_LEN],
            tag: &bytes[crc_at + CRC_LEN..],
        })
    }

    /// Check the tag under `key` (constant time).
    pub fn verify(&self, key: &SessionKey) -> Result<(), DecodeError> {
        if key.verify(self.authenticated, self.tag) {
            Ok(())
        } else {
            Err(DecodeError::Tag)
        }
    }

    pub fn hello(&self) -> Result<Hello, DecodeError> {
        let mut r = self.reader(Kind::Hello, HELLO_LEN)?;
        let client_nonce = r.array();
        let mode = match r.u8() {
            1 => SessionMode::Stepped,
            2 => SessionMode::WallClock,
            _ => return Err(DecodeError::Payload(Kind::Hello)),
        };
        let sim_seed = r.u64();
        let flags = r.u8();
        if flags & !1 != 0 {
            return Err(DecodeError::Payload(Kind::Hello));
        }
        Ok(Hello { client_nonce, mode, sim_seed, reset_simulator: flags & 1 != 0 })
    }

    pub fn welcome(&self) -> Result<Welcome, DecodeError> {
        let bad = DecodeError::Payload(Kind::Welcome);
        if self.header.kind != Kind::Welcome || !(self.payload.len() == WELCOME_LEN || self.payload.len() == WELCOME_LEN + TRUTH_LEN) {
            return Err(bad);
        }
        let mut r = Reader::new(self.payload);
        let (client_nonce, server_nonce) = (r.array(), r.array());
        let has_truth = match r.u8() {
            0 => false,
            1 => true,
            _ => return Err(bad),
        };
        if has_truth != (self.payload.len() == WELCOME_LEN + TRUTH_LEN) {
            return Err(bad);
        }
        let truth = if has_truth { Some(r.vector()) } else { None };
        Ok(Welcome { client_nonce, server_nonce, truth })
    }

    pub fn step(&self) -> Result<Step, DecodeError> {
        let bad = DecodeError::Payload(Kind::Step);
        if self.header.kind != Kind::Step || self.payload.len() < 2 {
            return Err(bad);
        }
        let mut r = Reader::new(self.payload);
        let flags = r.u8();
        let count = r.u8() as usize;
        if flags & !1 != 0 || count > MAX_OPS {
            return Err(bad);
        }
        let mut step = Step { want_state: flags & 1 != 0, ..Step::default() };
        for _ in 0..count {
            let op = match r.try_u8().ok_or(bad)? {
                1 => {
                    r.need(COMMAND_LEN).ok_or(bad)?;
                    let (seq, time, setpoint) = (r.u64(), r.f64(), r.vector());
                    let mode = MotionMode::from_code(r.u8()).ok_or(bad)?;
                    Op::Command(MotorCommand { seq, time, setpoint, mode })
                }
                2 => {
                    r.need(16).ok_or(bad)?;
                    let (dt, until) = (r.f64(), r.f64());
                    Op::Advance { dt, until }
                }
                3 => Op::Stop,
                4 => {
                    r.need(FAULTS_LEN).ok_or(bad)?;
                    Op::SimFaults(read_faults(&mut r).ok_or(bad)?)
                }
                _ => return Err(bad),
            };
            step.push(op).map_err(|_| bad)?;
        }
        if r.remaining() != 0 {
            return Err(bad);
        }
        Ok(step)
    }

    pub fn state(&self) -> Result<StateReport, DecodeError> {
        let bad = DecodeError::Payload(Kind::State);
        if self.header.kind != Kind::State || self.payload.len() < STATE_LEN {
            return Err(bad);
        }
        let mut r = Reader::new(self.payload);
        let reply_to = r.u64();
        let (seq, time, encoders) = (r.u64(), r.f64(), r.vector());
        let status = match r.u8() {
            0 => RobotStatus::Ok,
            1 => RobotStatus::Stopped,
            2 => RobotStatus::Fault,
            3 => RobotStatus::LinkLost,
            _ => return Err(bad),
        };
        let flags = r.u8();
        let commands_executed = r.u64();
        let (has_truth, has_drive) = (flags & STATE_TRUTH != 0, flags & STATE_DRIVE != 0);
        let expected = STATE_LEN + if has_drive { VECTOR_LEN } else { 0 } + if has_truth { VECTOR_LEN } else { 0 };
        if flags & !(STATE_HELD | STATE_TRUTH | STATE_DRIVE) != 0 || self.payload.len() != expected {
            return Err(bad);
        }
        let drive_travel = if has_drive { Some(r.vector()) } else { None };
        let truth = if has_truth { Some(r.vector()) } else { None };
        Ok(StateReport { reply_to, state: RobotState { seq, time, encoders, status, drive_travel }, held: flags & STATE_HELD != 0, commands_executed, truth })
    }

    fn reader(&self, kind: Kind, len: usize) -> Result<Reader<'a>, DecodeError> {
        // Fixed-length payloads only (the hello).
        if self.header.kind != kind || self.payload.len() != len {
            return Err(DecodeError::Payload(kind));
        }
        Ok(Reader::new(self.payload))
    }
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

/// Encode `message` with `header` fields into `out`; returns the datagram's length.
pub fn encode(message: Message<'_>, session: u64, seq: u64, send_time_ns: u64, key: &SessionKey, out: &mut [u8; MAX_DATAGRAM]) -> usize {
    let mut w = Writer { buf: &mut out[..], at: HEADER_LEN };
    let kind = match message {
        Message::Hello(h) => {
            w.bytes(&h.client_nonce);
            w.u8(match h.mode {
                SessionMode::Stepped => 1,
                SessionMode::WallClock => 2,
            });
            w.u64(h.sim_seed);
            w.u8(h.reset_simulator as u8);
            Kind::Hello
        }
        Message::Welcome(m) => {
            w.bytes(&m.client_nonce);
            w.bytes(&m.server_nonce);
            w.u8(m.truth.is_some() as u8);
            if let Some(truth) = &m.truth {
                w.vector(truth);
            }
            Kind::Welcome
        }
        Message::Step(s) => {
            w.u8(s.want_state as u8);
            w.u8(s.len as u8);
            for op in s.ops() {
                match op {
                    Op::Command(c) => {
                        w.u8(1);
                        w.u64(c.seq);
                        w.f64(c.time);
                        w.vector(&c.setpoint);
                        w.u8(c.mode.code());
                    }
                    Op::Advance { dt, until } => {
                        w.u8(2);
                        w.f64(*dt);
                        w.f64(*until);
                    }
                    Op::Stop => w.u8(3),
                    Op::SimFaults(f) => {
                        w.u8(4);
                        write_faults(&mut w, f);
                    }
                }
            }
            Kind::Step
        }
        Message::State(s) => {
            w.u64(s.reply_to);
            w.u64(s.state.seq);
            w.f64(s.state.time);
            w.vector(&s.state.encoders);
            w.u8(match s.state.status {
                RobotStatus::Ok => 0,
                RobotStatus::Stopped => 1,
                RobotStatus::Fault => 2,
                RobotStatus::LinkLost => 3,
            });
            let drive = if s.state.drive_travel.is_some() { STATE_DRIVE } else { 0 };
            w.u8(if s.held { STATE_HELD } else { 0 } | if s.truth.is_some() { STATE_TRUTH } else { 0 } | drive);
            w.u64(s.commands_executed);
            if let Some(drive_travel) = &s.state.drive_travel {
                w.vector(drive_travel);
            }
            if let Some(truth) = &s.truth {
                w.vector(truth);
            }
            Kind::State
        }
    };
    let end = w.at;
    let payload_len = end - HEADER_LEN;
    let mut h = Writer { buf: &mut out[..], at: 0 };
    h.bytes(&MAGIC);
    h.u8(VERSION);
    h.u8(kind as u8);
    h.u64(session);
    h.u64(seq);
    h.u64(send_time_ns);
    h.u16(payload_len as u16);
    let crc = crc32fast::hash(&out[..end]);
    out[end..end + CRC_LEN].copy_from_slice(&crc.to_le_bytes());
    let tag = key.tag(&out[..end + CRC_LEN]);
    out[end + CRC_LEN..end + OVERHEAD - HEADER_LEN].copy_from_slice(&tag);
    end + CRC_LEN + TAG_LEN
}

fn write_faults(w: &mut Writer<'_>, f: &RobotFaults) {
    w.vector(&f.encoder_bias);
    w.vector(&f.encoder_drift);
    w.f64(f.drift_since);
    w.flags(&f.encoder_freeze);
    w.f64(f.encoder_noise);
    w.flags(&f.encoder_dropout);
    w.flags(&f.motor_stall);
    w.vector(&f.motor_runaway);
    w.flags(&f.motor_sign_flip);
}

fn read_faults(r: &mut Reader<'_>) -> Option<RobotFaults> {
    Some(RobotFaults {
        encoder_bias: r.vector(),
        encoder_drift: r.vector(),
        drift_since: r.f64(),
        encoder_freeze: r.flags()?,
        encoder_noise: r.f64(),
        encoder_dropout: r.flags()?,
        motor_stall: r.flags()?,
        motor_runaway: r.vector(),
        motor_sign_flip: r.flags()?,
    })
}

/// Little-endian reads from a slice whose length the caller has checked ([`Reader::need`]);
/// a read past the end yields zeros rather than panicking.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8]) -> Self {
        Self { bytes, at: 0 }
    }

    fn remaining(&self) -> usize {
        self.bytes.len().saturating_sub(self.at)
    }

    fn need(&self, n: usize) -> Option<()> {
        (self.remaining() >= n).then_some(())
    }

    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        if let Some(src) = self.bytes.get(self.at..self.at + N) {
            out.copy_from_slice(src);
        }
        self.at += N;
        out
    }

    fn array<const N: usize>(&mut self) -> [u8; N] {
        self.take()
    }

    fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }

    fn try_u8(&mut self) -> Option<u8> {
        self.need(1)?;
        Some(self.u8())
    }

    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }

    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }

    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take())
    }

    fn vector(&mut self) -> MotorVector {
        MotorVector::from_fn(|_, _| self.f64())
    }

    fn flags(&mut self) -> Option<[bool; 5]> {
        let bytes: [u8; 5] = self.take();
        if bytes.iter().any(|&b| b > 1) {
            return None;
        }
        Some(bytes.map(|b| b == 1))
    }
}

/// Little-endian writes into the fixed datagram buffer (sized for the largest message).
struct Writer<'a> {
    buf: &'a mut [u8],
    at: usize,
}

impl Writer<'_> {
    fn bytes(&mut self, b: &[u8]) {
        self.buf[self.at..self.at + b.len()].copy_from_slice(b);
        self.at += b.len();
    }

    fn u8(&mut self, v: u8) {
        self.bytes(&[v]);
    }

    fn u16(&mut self, v: u16) {
        self.bytes(&v.to_le_bytes());
    }

    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }

    fn f64(&mut self, v: f64) {
        self.bytes(&v.to_le_bytes());
    }

    fn vector(&mut self, v: &MotorVector) {
        for x in v.iter() {
            self.f64(*x);
        }
    }

    fn flags(&mut self, f: &[bool; 5]) {
        for &b in f {
            self.u8(b as u8);
        }
    }
}

/// Decode everything a receiver would from `bytes` under `key`; used by the fuzz target and the
/// property test to drive every parser path.
pub fn decode_any(bytes: &[u8], key: &SessionKey) -> Result<Kind, DecodeError> {
    let frame = Frame::parse(bytes)?;
    let kind = frame.header.kind;
    // Payload parsing runs before the tag check here only to exercise it on arbitrary input;
    // receivers verify first.
    let parsed = match kind {
        Kind::Hello => frame.hello().map(|_| ()),
        Kind::Welcome => frame.welcome().map(|_| ()),
        Kind::Step => frame.step().map(|_| ()),
        Kind::State => frame.state().map(|_| ()),
    };
    frame.verify(key)?;
    parsed.map(|_| kind)
}

#[cfg(test)]
mod tests;
