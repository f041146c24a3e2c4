//! The protocol's round trips, rejections and the decoder's property test.

use super::*;
use crate::link::key::{LinkKey, SessionKey};
use crate::robot::{MotionMode, RobotStatus};
use proptest::prelude::*;

fn key() -> SessionKey {
    LinkKey::from_bytes(&[7u8; 32]).unwrap().derive_session(1, &[1; NONCE_LEN], &[2; NONCE_LEN])
}

fn sample_step() -> Step {
    let mut step = Step { want_state: true, ..Step::default() };
    let setpoint = MotorVector::new(0.001, -0.002, 0.003, 0.0, 0.01);
    step.push(Op::SimFaults(RobotFaults { encoder_noise: 1e-7, motor_stall: [false, true, false, false, false], ..Default::default() })).unwrap();
    step.push(Op::Command(MotorCommand { seq: 9, time: 0.125, setpoint, mode: MotionMode::Rcm })).unwrap();
    step.push(Op::Advance { dt: 1e-3, until: 2e-3 }).unwrap();
    step.push(Op::Stop).unwrap();
    step
}

#[test]
fn every_message_round_trips_bit_exactly() {
    let key = key();
    let mut buf = [0u8; MAX_DATAGRAM];
    let step = sample_step();
    let n = encode(Message::Step(&step), 42, 7, 123, &key, &mut buf);
    let frame = Frame::parse(&buf[..n]).unwrap();
    frame.verify(&key).unwrap();
    assert_eq!(frame.header, Header { kind: Kind::Step, session: 42, seq: 7, send_time_ns: 123 });
    assert_eq!(frame.step().unwrap(), step);

    let state = StateReport {
        reply_to: 7,
        state: RobotState { seq: 3, time: 0.5, encoders: MotorVector::repeat(1.25e-3), status: RobotStatus::Stopped, drive_travel: None },
        held: true,
        commands_executed: 11,
        truth: Some(MotorVector::repeat(-3e-3)),
    };
    let n = encode(Message::State(&state), 42, 8, 124, &key, &mut buf);
    assert_eq!(n, OVERHEAD + STATE_LEN + TRUTH_LEN);
    assert_eq!(Frame::parse(&buf[..n]).unwrap().state().unwrap(), state);
    let with_drive = StateReport { state: RobotState { drive_travel: Some(MotorVector::new(1e-6, -2e-6, 0.0, 3.5e-3, 7e-3)), ..state.state }, ..state };
    let n = encode(Message::State(&with_drive), 42, 9, 125, &key, &mut buf);
    assert_eq!(n, OVERHEAD + STATE_LEN + 2 * TRUTH_LEN);
    assert_eq!(Frame::parse(&buf[..n]).unwrap().state().unwrap(), with_drive);

    let hello = Hello { client_nonce: [5; NONCE_LEN], mode: SessionMode::WallClock, sim_seed: 99, reset_simulator: true };
    let n = encode(Message::Hello(&hello), 0, 1, 1, &key, &mut buf);
    assert_eq!(Frame::parse(&buf[..n]).unwrap().hello().unwrap(), hello);
}

#[test]
fn a_flipped_bit_is_corruption_and_a_wrong_key_is_forgery() {
    let key = key();
    let mut buf = [0u8; MAX_DATAGRAM];
    let n = encode(Message::Step(&sample_step()), 42, 7, 123, &key, &mut buf);
    for i in 0..n - TAG_LEN {
        let mut damaged = buf;
        damaged[i] ^= 0x10;
        let e = Frame::parse(&damaged[..n]).and_then(|f| f.verify(&key)).unwrap_err();
        assert!(e.is_corruption(), "byte {i}: {e}");
    }
    let other = LinkKey::from_bytes(&[8u8; 32]).unwrap().derive_session(1, &[1; NONCE_LEN], &[2; NONCE_LEN]);
    let mut forged = [0u8; MAX_DATAGRAM];
    let n = encode(Message::Step(&sample_step()), 42, 7, 123, &other, &mut forged);
    assert_eq!(Frame::parse(&forged[..n]).unwrap().verify(&key), Err(DecodeError::Tag));
}

#[test]
fn sequence_window_tells_duplicates_late_and_stale() {
    let mut w = SeqWindow::default();
    assert_eq!(w.check(10), SeqVerdict::Fresh);
    assert_eq!(w.check(12), SeqVerdict::Fresh);
    assert_eq!(w.check(12), SeqVerdict::Duplicate);
    assert_eq!(w.check(11), SeqVerdict::OutOfOrder);
    assert_eq!(w.check(11), SeqVerdict::Duplicate);
    assert_eq!(w.check(10), SeqVerdict::Duplicate);
    assert_eq!(w.check(200), SeqVerdict::Fresh);
    assert_eq!(w.check(100), SeqVerdict::Stale);
    assert_eq!(w.check(u64::MAX), SeqVerdict::Fresh);
    assert_eq!(w.check(0), SeqVerdict::Stale);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 4000, ..ProptestConfig::default() })]

    /// Arbitrary bytes never panic the decoder.
    #[test]
    fn decoding_arbitrary_bytes_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..MAX_DATAGRAM + 8)) {
        let _ = decode_any(&bytes, &key());
    }

    /// Valid framing around arbitrary payloads (so the payload parsers see them) never panics.
    #[test]
    fn decoding_framed_arbitrary_payloads_never_panics(kind in 0u8..6, payload in proptest::collection::vec(any::<u8>(), 0..MAX_PAYLOAD)) {
        let mut bytes = vec![b'S', b'R', VERSION, kind];
        bytes.extend_from_slice(&[0u8; 24]);
        bytes.extend_from_slice(&(payload.len() as u16).to_le_bytes());
        bytes.extend_from_slice(&payload);
        let crc = crc32fast::hash(&bytes);
        bytes.extend_from_slice(&crc.to_le_bytes());
        bytes.extend_from_slice(&[0u8; TAG_LEN]);
        let result = decode_any(&bytes, &key());
        prop_assert!(result.is_err());
    }
}
