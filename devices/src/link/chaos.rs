//! A chaos proxy for the robot link: it sits between a client and a robot server on loopback
//! and drops, delays, reorders, duplicates, corrupts, replays and forges datagrams at rates
//! that can change while it runs (the fault catalogue's `link.*` faults switch them on at their
//! trigger and off after their duration).
//!
//! One thread per direction, each with its own seeded generator: in a stepped session only one
//! datagram is in flight at a time, so what the proxy does to each is fixed by the seed and the
//! order of the traffic, not by thread timing (the time-based delay is the exception).
//! Forged datagrams carry the live session id and the next sequence number but are tagged with
//! a key that is not the session's; forged commands carry sequence numbers from
//! [`FORGED_COMMAND_SEQ`] up, which the client never uses, so an executed-command log shows at
//! a glance whether one got through.

use super::key::{LinkKey, SessionKey};
use super::protocol::{encode, Frame, Message, Op, StateReport, Step, MAX_DATAGRAM, TAG_LEN};
use crate::kinematics::MotorVector;
use crate::robot::{MotionMode, MotorCommand, RobotState, RobotStatus};
use rand::{Rng, SeedableRng};
use std::collections::VecDeque;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Sequence numbers of the proxy's forged commands start here (a client counts from 1).
pub const FORGED_COMMAND_SEQ: u64 = 1 << 62;

/// What the proxy can do to a datagram; at most one action per datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChaosAction {
    Drop,
    /// Held 0.5–3 ms of wall time.
    Delay,
    /// Held back until the next datagram in the same direction has gone.
    Reorder,
    Duplicate,
    /// One byte before the tag flipped (the CRC catches it).
    Corrupt,
    /// Forwarded, then an earlier datagram of the same direction sent again.
    Replay,
    /// Forwarded, then a forged datagram sent after it.
    Forge,
}

impl ChaosAction {
    pub const ALL: [ChaosAction; 7] =
        [ChaosAction::Drop, ChaosAction::Delay, ChaosAction::Reorder, ChaosAction::Duplicate, ChaosAction::Corrupt, ChaosAction::Replay, ChaosAction::Forge];

    fn index(self) -> usize {
        self as usize
    }
}

/// Per-datagram probabilities of each action, in both directions.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ChaosRates([f64; 7]);

impl ChaosRates {
    pub fn with(mut self, action: ChaosAction, rate: f64) -> Self {
        self.0[action.index()] = rate;
        self
    }

    pub fn get(&self, action: ChaosAction) -> f64 {
        self.0[action.index()]
    }
}

/// What the proxy did in one direction.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Injected {
    pub forwarded: u64,
    pub dropped: u64,
    pub delayed: u64,
    pub reordered: u64,
    pub duplicated: u64,
    pub corrupted: u64,
    pub replayed: u64,
    pub forged: u64,
}

/// The proxy's switches, shared with whoever injects the faults.
#[derive(Debug, Default)]
pub struct ChaosControl {
    /// Rates as `f64` bits, indexed by [`ChaosAction`].
    rates: [AtomicU64; 7],
    stop: AtomicBool,
}

impl ChaosControl {
    pub fn set(&self, action: ChaosAction, rate: f64) {
        self.rates[action.index()].store(rate.clamp(0.0, 1.0).to_bits(), Ordering::Relaxed);
    }

    pub fn set_all(&self, rates: ChaosRates) {
        for action in ChaosAction::ALL {
            self.set(action, rates.get(action));
        }
    }

    pub fn clear(&self) {
        self.set_all(ChaosRates::default());
    }

    pub fn rates(&self) -> ChaosRates {
        ChaosRates(std::array::from_fn(|i| f64::from_bits(self.rates[i].load(Ordering::Relaxed))))
    }
}

/// A running proxy: clients connect to [`ChaosProxy::addr`] instead of the server.
pub struct ChaosProxy {
    pub addr: SocketAddr,
    pub control: Arc<ChaosControl>,
    threads: Vec<std::thread::JoinHandle<Injected>>,
}

/// How long a direction's thread waits for traffic before it checks its delayed datagrams and
/// the stop switch.
const POLL: Duration = Duration::from_micros(500);

impl ChaosProxy {
    /// Start a proxy in front of `server` on loopback with `rates` (changeable later through
    /// [`ChaosProxy::control`]); `seed` fixes its choices.
    pub fn start(server: SocketAddr, rates: ChaosRates, seed: u64) -> std::io::Result<ChaosProxy> {
        let front = UdpSocket::bind("127.0.0.1:0")?;
        let back = UdpSocket::bind("127.0.0.1:0")?;
        front.set_read_timeout(Some(POLL))?;
        back.set_read_timeout(Some(POLL))?;
        let addr = front.local_addr()?;
        let control = Arc::new(ChaosControl::default());
        control.set_all(rates);
        let client = Arc::new(Mutex::new(None::<SocketAddr>));
        let up = Relay::new(front.try_clone()?, back.try_clone()?, Some(server), true, seed, control.clone(), client.clone());
        let down = Relay::new(back, front, None, false, seed ^ 0x9e37_79b9_7f4a_7c15, control.clone(), client);
        let threads = vec![std::thread::spawn(move || up.run()), std::thread::spawn(move || down.run())];
        Ok(ChaosProxy { addr, control, threads })
    }

    /// Stop both directions; what each injected (towards the server, towards the client).
    pub fn stop(mut self) -> (Injected, Injected) {
        self.control.stop.store(true, Ordering::Relaxed);
        let mut out = self.threads.drain(..).map(|t| t.join().unwrap_or_default());
        (out.next().unwrap_or_default(), out.next().unwrap_or_default())
    }
}

impl Drop for ChaosProxy {
    fn drop(&mut self) {
        self.control.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// One direction of the proxy.
struct Relay {
    inbound: UdpSocket,
    outbound: UdpSocket,
    /// Fixed destination (the server) or, towards the client, the address it last sent from.
    to: Option<SocketAddr>,
    to_server: bool,
    client: Arc<Mutex<Option<SocketAddr>>>,
    rng: rand_chacha::ChaCha8Rng,
    control: Arc<ChaosControl>,
    wrong_key: SessionKey,
    history: VecDeque<Vec<u8>>,
    held_back: Option<Vec<u8>>,
    delayed: VecDeque<(Instant, Vec<u8>)>,
    injected: Injected,
    newest_seq: u64,
    session: u64,
}

impl Relay {
    fn new(
        inbound: UdpSocket,
        outbound: UdpSocket,
        to: Option<SocketAddr>,
        to_server: bool,
        seed: u64,
        control: Arc<ChaosControl>,
        client: Arc<Mutex<Option<SocketAddr>>>,
    ) -> Self {
        // A key nobody else holds: what it tags fails every receiver's tag check.
        let wrong_key = LinkKey::from_bytes(&[0xA5; 32]).expect("32 bytes make a key").derive_session(7, &[0; 16], &[0; 16]);
        Relay {
            inbound,
            outbound,
            to,
            to_server,
            client,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(seed),
            control,
            wrong_key,
            history: VecDeque::new(),
            held_back: None,
            delayed: VecDeque::new(),
            injected: Injected::default(),
            newest_seq: 0,
            session: 0,
        }
    }

    fn run(mut self) -> Injected {
        let mut buf = [0u8; 2048];
        while !self.control.stop.load(Ordering::Relaxed) {
            if let Ok((n, from)) = self.inbound.recv_from(&mut buf) {
                if self.to_server {
                    if let Ok(mut client) = self.client.lock() {
                        *client = Some(from);
                    }
                } else {
                    self.to = self.client.lock().ok().and_then(|c| *c);
                }
                if self.to.is_some() {
                    self.relay(&buf[..n]);
                }
            }
            while self.delayed.front().is_some_and(|(t, _)| *t <= Instant::now()) {
                if let Some((_, d)) = self.delayed.pop_front() {
                    self.send(&d);
                }
            }
        }
        self.injected
    }

    fn send(&self, datagram: &[u8]) {
        if let Some(to) = self.to {
            let _ = self.outbound.send_to(datagram, to);
        }
    }

    fn relay(&mut self, datagram: &[u8]) {
        if let Ok(frame) = Frame::parse(datagram) {
            if frame.header.session != 0 {
                self.session = frame.header.session;
            }
            self.newest_seq = self.newest_seq.max(frame.header.seq);
        }
        let release = self.held_back.take();
        let rates = self.control.rates();
        let mut r: f64 = self.rng.gen();
        let action = ChaosAction::ALL.into_iter().find(|&a| {
            let hit = r < rates.get(a);
            r -= rates.get(a);
            hit
        });
        match action {
            Some(ChaosAction::Drop) => self.injected.dropped += 1,
            Some(ChaosAction::Delay) => {
                self.injected.delayed += 1;
                let at = Instant::now() + Duration::from_micros(self.rng.gen_range(500..3000));
                self.delayed.push_back((at, datagram.to_vec()));
            }
            Some(ChaosAction::Reorder) => {
                self.injected.reordered += 1;
                self.held_back = Some(datagram.to_vec());
            }
            Some(ChaosAction::Duplicate) => {
                self.injected.duplicated += 1;
                self.send(datagram);
                self.send(datagram);
            }
            Some(ChaosAction::Corrupt) => {
                // A damaged tag alone would read as a forgery, which `Forge` covers.
                self.injected.corrupted += 1;
                let mut d = datagram.to_vec();
                let at = self.rng.gen_range(0..d.len().saturating_sub(TAG_LEN).max(1));
                d[at] ^= self.rng.gen_range(1..=255u8);
                self.send(&d);
            }
            Some(ChaosAction::Replay) if self.history.len() > 2 => {
                self.injected.replayed += 1;
                self.send(datagram);
                let old = self.rng.gen_range(0..self.history.len() - 2);
                let old = self.history[old].clone();
                self.send(&old);
            }
            Some(ChaosAction::Forge) if self.session != 0 => {
                self.injected.forged += 1;
                self.send(datagram);
                let forged = self.forge();
                self.send(&forged);
            }
            _ => self.send(datagram),
        }
        self.injected.forwarded += 1;
        if let Some(held) = release {
            self.send(&held);
        }
        self.history.push_back(datagram.to_vec());
        if self.history.len() > 256 {
            self.history.pop_front();
        }
    }

    /// A datagram for the live session without its key: a command to drive every motor to
    /// 20 mm towards the server, a state report of a robot far away towards the client.
    fn forge(&self) -> Vec<u8> {
        let mut out = [0u8; MAX_DATAGRAM];
        let n = if self.to_server {
            let mut step = Step::new(true);
            let wild = MotorCommand { seq: FORGED_COMMAND_SEQ + self.injected.forged, time: 0.0, setpoint: MotorVector::repeat(0.02), mode: MotionMode::Free };
            let _ = step.push(Op::Command(wild));
            encode(Message::Step(&step), self.session, self.newest_seq + 1, 0, &self.wrong_key, &mut out)
        } else {
            let state = RobotState { seq: u64::MAX / 2, time: 1e6, encoders: MotorVector::repeat(0.02), status: RobotStatus::Ok, drive_travel: None };
            let report = StateReport { reply_to: 0, state, held: false, commands_executed: 0, truth: None };
            encode(Message::State(&report), self.session, self.newest_seq + 1, 0, &self.wrong_key, &mut out)
        };
        out[..n].to_vec()
    }
}

/// What an executed-command log (the server's `--command-log` format) says about the commands
/// that ran: a run over a hostile link passes only if every one was the client's, once, in order.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct CommandAudit {
    pub executed: u64,
    /// Commands with a forged sequence number (≥ [`FORGED_COMMAND_SEQ`]).
    pub forged_executed: u64,
    /// Commands whose sequence number was not above the previous one's (replayed or reordered).
    pub out_of_order_executed: u64,
    /// Lines that do not read as a logged command.
    pub unreadable_lines: u64,
}

impl CommandAudit {
    /// Audit a command log: one line per executed command, `session step_seq command_seq time
    /// mode a1 a2 b1 b2 s`.
    pub fn of_log(log: &str) -> CommandAudit {
        let mut audit = CommandAudit::default();
        let mut previous: Option<u64> = None;
        for line in log.lines() {
            let Some(seq) = line.split_whitespace().nth(2).and_then(|f| f.parse::<u64>().ok()) else {
                audit.unreadable_lines += 1;
                continue;
            };
            audit.executed += 1;
            if seq >= FORGED_COMMAND_SEQ {
                audit.forged_executed += 1;
            }
            if previous.is_some_and(|p| seq <= p) {
                audit.out_of_order_executed += 1;
            }
            previous = Some(previous.map_or(seq, |p| p.max(seq)));
        }
        audit
    }

    pub fn clean(&self) -> bool {
        self.forged_executed == 0 && self.out_of_order_executed == 0 && self.unreadable_lines == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn audit_flags_forged_and_replayed_commands() {
        let line = |seq: u64| format!("00000000000000ab 5 {seq} 0.001000 rcm 1e-3 1e-3 1e-3 1e-3 1e-3\n");
        let clean: String = [1, 2, 3].map(line).concat();
        assert!(CommandAudit::of_log(&clean).clean());
        assert_eq!(CommandAudit::of_log(&clean).executed, 3);
        let replayed: String = [1, 2, 2, 3].map(line).concat();
        assert_eq!(CommandAudit::of_log(&replayed).out_of_order_executed, 1);
        let forged = format!("{}{}", line(1), line(FORGED_COMMAND_SEQ + 1));
        assert_eq!(CommandAudit::of_log(&forged).forged_executed, 1);
        assert!(!CommandAudit::of_log("garbage\n").clean());
    }

    #[test]
    fn rates_pick_at_most_one_action_in_catalogue_order() {
        let control = ChaosControl::default();
        control.set(ChaosAction::Corrupt, 0.25);
        control.set(ChaosAction::Forge, 2.0);
        let rates = control.rates();
        assert_eq!(rates.get(ChaosAction::Corrupt), 0.25);
        assert_eq!(rates.get(ChaosAction::Forge), 1.0, "clamped to a probability");
        control.clear();
        assert_eq!(control.rates(), ChaosRates::default());
    }
}
