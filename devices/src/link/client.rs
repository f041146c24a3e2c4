//! The client adapter: [`crate::Robot`] over the wire protocol.
//!
//! One exchange per control cycle: [`LinkClient::exchange`] sends every operation queued since
//! the last one (commands, robot-time advances, stops, simulated-hardware faults) in one step
//! datagram, in the order they were issued, and waits for the state report. Because the server
//! executes them in that order before it samples the encoders, a stepped session reproduces the
//! in-process simulator bit for bit. A stop is sent at once (with whatever was queued before it).
//!
//! The socket is a non-blocking `std` UDP socket waited on with `ppoll(2)` (microsecond
//! deadlines), so the `Robot` futures are always ready ([`crate::robot::poll_ready`]); encoding writes into fixed buffers and nothing is
//! allocated per exchange, so the client may run on the control thread.

use super::key::{LinkKey, SessionKey};
use super::protocol::{encode, Frame, Hello, Kind, Message, Op, SeqVerdict, SeqWindow, SessionMode, Step, MAX_DATAGRAM, NONCE_LEN};
use crate::kinematics::MotorVector;
use crate::robot::{DeviceError, MotorCommand, Robot, RobotState, RobotStatus};
use crate::sim_robot::RobotFaults;
use serde::Serialize;
use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

/// How a client connects.
#[derive(Debug, Clone, Copy)]
pub struct ClientOptions {
    pub mode: SessionMode,
    /// Simulator only: reset the simulated robot to its home position with this seed.
    pub reset_simulator: Option<u64>,
    /// How long an exchange waits for its state report before it counts as lost.
    pub reply_timeout: Duration,
    /// After this many exchanges in a row without a report the robot counts as lost: the state
    /// the adapter repeats says [`RobotStatus::LinkLost`] (the watchdog trips on it) and each
    /// later exchange waits only `degraded_timeout`, so a dead server costs each cycle little.
    /// The first report that arrives in time restores both.
    pub lost_after_exchanges: u32,
    pub degraded_timeout: Duration,
    pub handshake_timeout: Duration,
}

/// Why a session could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    #[error("robot link to {addr}: {source}")]
    Io { addr: SocketAddr, source: std::io::Error },
    #[error("robot link to {addr}: no valid answer to the session request within {timeout_ms} ms (is `subretinal robot-server` running there with the same key file, and free?)")]
    NoAnswer { addr: SocketAddr, timeout_ms: u128 },
}

/// The client's counters (in `summary.json` under `link`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ClientStats {
    pub session: u64,
    pub exchanges: u64,
    /// Exchanges whose state report did not come within the timeout.
    pub replies_lost: u64,
    /// Reports that answered an older step (arrived after their exchange gave up).
    pub replies_late: u64,
    pub corrupt: u64,
    pub forged: u64,
    /// Duplicated, out-of-order or stale reports.
    pub replayed_or_reordered: u64,
    /// Operations that did not fit a step (more than the protocol's maximum per cycle).
    pub ops_dropped: u64,
    pub bytes_sent: u64,
    pub bytes_received: u64,
    /// The largest request and report (bytes on the wire, UDP payload).
    pub max_request_bytes: u64,
    pub max_report_bytes: u64,
    /// The server reported its watchdog's hold.
    pub server_held: bool,
    pub server_commands_executed: u64,
}

/// An open session with a robot server.
pub struct LinkClient {
    socket: UdpSocket,
    server: SocketAddr,
    session: u64,
    key: SessionKey,
    options: ClientOptions,
    send_seq: u64,
    window: SeqWindow,
    pending: Step,
    last_state: Option<RobotState>,
    truth: Option<MotorVector>,
    /// Exchanges in a row that got no report.
    lost_in_a_row: u32,
    /// The session's robot time as the client reckons it: the sum of its advances.
    advanced: f64,
    started: Instant,
    stats: ClientStats,
    buf: [u8; MAX_DATAGRAM],
    out: [u8; MAX_DATAGRAM],
}

impl LinkClient {
    /// Open a session with the server at `server`.
    pub fn connect(server: SocketAddr, key: &LinkKey, options: ClientOptions) -> Result<Self, ConnectError> {
        let io = |source| ConnectError::Io { addr: server, source };
        let any: std::net::IpAddr = match (server.is_ipv6(), server.ip().is_loopback()) {
            (false, true) => std::net::Ipv4Addr::LOCALHOST.into(),
            (false, false) => std::net::Ipv4Addr::UNSPECIFIED.into(),
            (true, true) => std::net::Ipv6Addr::LOCALHOST.into(),
            (true, false) => std::net::Ipv6Addr::UNSPECIFIED.into(),
        };
        let socket = UdpSocket::bind(SocketAddr::new(any, 0)).map_err(io)?;
        let started = Instant::now();
        let client_nonce: [u8; NONCE_LEN] = rand::random();
        let hello =
            Hello { client_nonce, mode: options.mode, sim_seed: options.reset_simulator.unwrap_or(0), reset_simulator: options.reset_simulator.is_some() };
        let mut out = [0u8; MAX_DATAGRAM];
        let n = encode(Message::Hello(&hello), 0, 1, 0, &key.hello_key(), &mut out);
        let deadline = started + options.handshake_timeout;
        let mut buf = [0u8; MAX_DATAGRAM];
        // The hello is resent every 100 ms until answered (it may be lost).
        while Instant::now() < deadline {
            socket.send_to(&out[..n], server).map_err(io)?;
            let resend = (Instant::now() + Duration::from_millis(100)).min(deadline);
            while let Some(left) = resend.checked_duration_since(Instant::now()).filter(|d| !d.is_zero()) {
                socket.set_read_timeout(Some(left)).map_err(io)?;
                let Ok((len, from)) = socket.recv_from(&mut buf) else { continue };
                if from != server {
                    continue;
                }
                let Ok(frame) = Frame::parse(&buf[..len]) else { continue };
                let Ok(welcome) = frame.welcome() else { continue };
                if welcome.client_nonce != client_nonce {
                    continue;
                }
                let session_key = key.derive_session(frame.header.session, &client_nonce, &welcome.server_nonce);
                if frame.verify(&session_key).is_err() {
                    continue;
                }
                let mut window = SeqWindow::default();
                window.check(frame.header.seq);
                // From here on waits go through `super::wait_for_datagram` (microsecond timeouts).
                socket.set_nonblocking(true).map_err(io)?;
                return Ok(Self {
                    socket,
                    server,
                    session: frame.header.session,
                    key: session_key,
                    options,
                    send_seq: 1,
                    window,
                    pending: Step::default(),
                    last_state: None,
                    truth: welcome.truth,
                    lost_in_a_row: 0,
                    advanced: 0.0,
                    started,
                    stats: ClientStats { session: frame.header.session, bytes_sent: n as u64, ..ClientStats::default() },
                    buf,
                    out,
                });
            }
        }
        Err(ConnectError::NoAnswer { addr: server, timeout_ms: options.handshake_timeout.as_millis() })
    }

    fn queue(&mut self, op: Op) {
        if self.pending.push(op).is_err() {
            self.stats.ops_dropped += 1;
        }
    }

    /// Let `dt` seconds of robot time pass.
    pub fn queue_advance(&mut self, dt: f64) {
        self.advanced += dt;
        // A long run of advances without an exchange merges rather than overflows.
        if self.pending.push_advance(dt, self.advanced).is_err() {
            self.stats.ops_dropped += 1;
        }
    }

    /// Simulator only: set the simulated hardware's fault switches.
    pub fn queue_faults(&mut self, faults: RobotFaults) {
        self.queue(Op::SimFaults(faults));
    }

    fn send_pending(&mut self, want_state: bool) -> u64 {
        self.pending.want_state = want_state;
        self.send_seq += 1;
        let seq = self.send_seq;
        let n = encode(Message::Step(&self.pending), self.session, seq, self.started.elapsed().as_nanos() as u64, &self.key, &mut self.out);
        self.pending.clear();
        self.stats.bytes_sent += n as u64;
        self.stats.max_request_bytes = self.stats.max_request_bytes.max(n as u64);
        // A failed send is a lost exchange; the caller sees the missing report.
        let _ = self.socket.send_to(&self.out[..n], self.server);
        seq
    }

    /// Send the queued operations and wait for the state report. A report that does not come in
    /// time is `Err(LinkLost)`; the caller holds the last state (see [`LinkClient::last_state`]).
    pub fn exchange(&mut self) -> Result<RobotState, DeviceError> {
        self.stats.exchanges += 1;
        let seq = self.send_pending(true);
        let timeout = if self.link_lost() { self.options.degraded_timeout } else { self.options.reply_timeout };
        let deadline = Instant::now() + timeout;
        loop {
            let Some(left) = deadline.checked_duration_since(Instant::now()).filter(|d| !d.is_zero()) else { break };
            if !super::wait_for_datagram(&self.socket, left) {
                continue;
            }
            let Ok((n, from)) = self.socket.recv_from(&mut self.buf) else { continue };
            if from != self.server {
                continue;
            }
            self.stats.bytes_received += n as u64;
            if let Some(state) = self.accept(n, seq) {
                self.lost_in_a_row = 0;
                return Ok(state);
            }
        }
        self.stats.replies_lost += 1;
        self.lost_in_a_row = self.lost_in_a_row.saturating_add(1);
        Err(DeviceError::LinkLost(format!("no state report within {:.1} ms", timeout.as_secs_f64() * 1e3)))
    }

    /// Check one received datagram; the report answering step `seq`, if it is one.
    fn accept(&mut self, n: usize, seq: u64) -> Option<RobotState> {
        let frame = match Frame::parse(&self.buf[..n]) {
            Ok(frame) => frame,
            Err(_) => {
                self.stats.corrupt += 1;
                return None;
            }
        };
        if frame.header.kind != Kind::State {
            // A welcome once the session is open: repeated or replayed.
            self.stats.replayed_or_reordered += 1;
            return None;
        }
        if frame.header.session != self.session || frame.verify(&self.key).is_err() {
            self.stats.forged += 1;
            return None;
        }
        if self.window.check(frame.header.seq) != SeqVerdict::Fresh {
            self.stats.replayed_or_reordered += 1;
            return None;
        }
        let Ok(report) = frame.state() else {
            self.stats.corrupt += 1;
            return None;
        };
        self.stats.max_report_bytes = self.stats.max_report_bytes.max(n as u64);
        self.stats.server_held = report.held;
        self.stats.server_commands_executed = report.commands_executed;
        if report.truth.is_some() {
            self.truth = report.truth;
        }
        if report.reply_to != seq {
            self.stats.replies_late += 1;
            return None;
        }
        self.last_state = Some(report.state);
        Some(report.state)
    }

    /// The last state report received; its status says [`RobotStatus::LinkLost`] once
    /// `lost_after_exchanges` exchanges in a row went unanswered.
    pub fn last_state(&self) -> Option<RobotState> {
        let lost = self.link_lost();
        self.last_state.map(|state| if lost { RobotState { status: RobotStatus::LinkLost, ..state } } else { state })
    }

    /// Whether the last `lost_after_exchanges` exchanges all went unanswered.
    pub fn link_lost(&self) -> bool {
        self.lost_in_a_row >= self.options.lost_after_exchanges
    }

    /// Simulator only: the true motor positions as of the last report (for the recording and
    /// the referee; never for control).
    pub fn truth(&self) -> Option<MotorVector> {
        self.truth
    }

    pub fn stats(&self) -> ClientStats {
        self.stats
    }

    pub fn session(&self) -> u64 {
        self.session
    }
}

impl Robot for LinkClient {
    /// One exchange: the queued operations go out, the state report comes back.
    async fn read_state(&mut self) -> Result<RobotState, DeviceError> {
        self.exchange()
    }

    /// Queued; it travels with the next exchange (one per control cycle).
    async fn send_command(&mut self, command: &MotorCommand) -> Result<(), DeviceError> {
        self.queue(Op::Command(*command));
        Ok(())
    }

    /// Sent at once, after whatever was queued before it.
    async fn stop(&mut self) -> Result<(), DeviceError> {
        self.queue(Op::Stop);
        self.send_pending(false);
        Ok(())
    }
}
