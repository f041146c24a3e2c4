//! Decoding: framing and CRC checks ([`Frame::parse`]), the tag check, and the payload parsers.
//! Total on any input: every byte string gives a frame or a [`DecodeError`], never a panic.

use super::*;
use crate::link::key::{Mac, SessionKey};
use crate::robot::{MotionMode, RobotStatus};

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
