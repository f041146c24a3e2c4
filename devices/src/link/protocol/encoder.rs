//! Encoding: a message, its header, CRC and tag written into the caller's datagram buffer.

use super::*;
use crate::link::key::{Mac, SessionKey};
use crate::robot::RobotStatus;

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
