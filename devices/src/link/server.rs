//! The robot server: the simulated robot behind the wire protocol, in its own process
//! (`subretinal robot-server`).
//!
//! One session at a time. Every datagram is checked in order — framing and CRC (corrupt), tag
//! (forged), session id (stale: another session's), sequence window (duplicate, out of order,
//! stale) — and only a datagram that passes all is executed; each refusal is counted.
//!
//! Its own command watchdog, like the dVRK's FPGA: once commanding has begun, when no valid command came for
//! `link.command_timeout_ms` (wall time in a wall-clock session, robot time in a stepped one;
//! and in a stepped session also no valid datagram at all for `link.stepped_idle_timeout_ms` of
//! wall time) it stops the motors and reports the hold in every state packet until a fresh
//! session re-arms it. Commands that arrive while it holds are refused and counted.

use super::key::{LinkKey, SessionKey};
use super::protocol::{encode, Frame, Hello, Kind, Message, Op, SeqVerdict, SeqWindow, SessionMode, StateReport, Step, Welcome, MAX_DATAGRAM, NONCE_LEN};
use crate::params::RobotParams;
use crate::robot::{poll_ready, MotorCommand, Robot};
use crate::sim_robot::SimRobot;
use serde::Serialize;
use std::io::Write;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How often the server loop wakes without traffic to run its watchdog.
const POLL: Duration = Duration::from_millis(1);
/// How often the executed-command log is flushed at the latest.
const LOG_FLUSH: Duration = Duration::from_millis(10);
/// Executed commands the log's queue holds before the server counts them dropped (about a minute
/// at 1 kHz, should the disk stall).
const LOG_QUEUE: usize = 1 << 16;

/// One executed command on its way to the log writer.
struct LoggedCommand {
    session: u64,
    step_seq: u64,
    command: MotorCommand,
}

/// The executed-command log: the server loop only queues each executed command (no formatting,
/// no I/O, no allocation there, so a slow disk never delays the watchdog); a writer thread
/// formats, writes and flushes every [`LOG_FLUSH`].
struct CommandLog {
    queue: Option<std::sync::mpsc::SyncSender<LoggedCommand>>,
    writer: Option<std::thread::JoinHandle<()>>,
}

impl Drop for CommandLog {
    fn drop(&mut self) {
        self.close();
    }
}

impl CommandLog {
    fn start(mut out: Box<dyn Write + Send>) -> std::io::Result<Self> {
        let (queue, inbox) = std::sync::mpsc::sync_channel::<LoggedCommand>(LOG_QUEUE);
        let writer = std::thread::Builder::new().name("command-log".into()).spawn(move || loop {
            match inbox.recv_timeout(LOG_FLUSH) {
                Ok(LoggedCommand { session, step_seq, command: c }) => {
                    let s = &c.setpoint;
                    let _ = writeln!(
                        out,
                        "{session:016x} {step_seq} {} {:.6} {} {:e} {:e} {:e} {:e} {:e}",
                        c.seq,
                        c.time,
                        c.mode.name(),
                        s[0],
                        s[1],
                        s[2],
                        s[3],
                        s[4]
                    );
                }
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                    let _ = out.flush();
                }
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    let _ = out.flush();
                    return;
                }
            }
        })?;
        Ok(CommandLog { queue: Some(queue), writer: Some(writer) })
    }

    /// Queue one command; false when the queue is full (or the log already closed).
    fn log(&self, entry: LoggedCommand) -> bool {
        self.queue.as_ref().is_some_and(|q| q.try_send(entry).is_ok())
    }

    /// Write out everything queued and close the log (also on drop).
    fn close(&mut self) {
        self.queue = None;
        if let Some(writer) = self.writer.take() {
            let _ = writer.join();
        }
    }
}

/// Why the server's watchdog held the motors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HoldReason {
    /// No valid command for `command_timeout_ms`.
    CommandTimeout,
    /// Stepped session: no valid datagram for `stepped_idle_timeout_ms` of wall time.
    ClientSilent,
}

/// One hold, as reported in the stats.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HoldEvent {
    pub session: u64,
    pub reason: HoldReason,
    /// Wall time since the server started (s).
    pub at_s: f64,
    /// Robot time at the hold (s).
    pub robot_time_s: f64,
    /// How long the silence had lasted when the watchdog acted (ms; on the clock of `reason`).
    pub silence_ms: f64,
    pub timeout_ms: f64,
}

/// The server's counters (written as JSON to `--stats`).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ServerStats {
    pub datagrams: u64,
    pub sessions_opened: u64,
    /// Session requests refused because another session is live.
    pub hellos_refused_busy: u64,
    pub steps_accepted: u64,
    /// Failed framing or CRC.
    pub corrupt: u64,
    /// Well-formed, but the tag does not verify.
    pub forged: u64,
    /// Sequence number seen before.
    pub duplicate: u64,
    /// Older than the newest accepted, not seen before.
    pub out_of_order: u64,
    /// Older than the sequence window, or of another session.
    pub stale: u64,
    pub commands_executed: u64,
    /// Valid commands refused because the watchdog holds.
    pub commands_refused_held: u64,
    pub replies_sent: u64,
    pub send_errors: u64,
    pub holds: Vec<HoldEvent>,
    /// Robot time advanced to catch up with advances lost in transit (s).
    pub robot_time_caught_up_s: f64,
    /// Executed commands missing from the command log (its queue was full).
    pub command_log_dropped: u64,
    /// Whether the server loop ran real-time (SCHED_FIFO), set by the process that runs it.
    pub sched_fifo: bool,
}

/// Options of a server.
#[derive(Debug, Clone)]
pub struct ServerOptions {
    pub params: RobotParams,
    /// Whether to send the simulator's ground truth with each state (clearly separated in the
    /// packet; for the client's recording and referee only).
    pub send_truth: bool,
}

struct Session {
    id: u64,
    peer: SocketAddr,
    key: SessionKey,
    mode: SessionMode,
    window: SeqWindow,
    send_seq: u64,
    last_datagram: Instant,
    /// The command watchdog arms with the session's first command (a robot at rest before it
    /// has nothing to hold).
    last_command_wall: Option<Instant>,
    last_command_robot: Option<f64>,
    held: bool,
    commands_executed: u64,
    /// The session's robot time as the client reckons it (the `until` of its last advance).
    advanced: f64,
}

/// The robot server.
pub struct RobotServer {
    socket: UdpSocket,
    key: LinkKey,
    hello_key: SessionKey,
    options: ServerOptions,
    robot: SimRobot,
    session: Option<Session>,
    pub stats: ServerStats,
    started: Instant,
    command_log: Option<CommandLog>,
    buf: [u8; MAX_DATAGRAM],
    out: [u8; MAX_DATAGRAM],
}

impl RobotServer {
    /// Bind `listen`; `command_log` receives one line per executed command (written by a thread
    /// of its own, complete once [`RobotServer::run`] has returned).
    pub fn bind(listen: SocketAddr, key: LinkKey, options: ServerOptions, command_log: Option<Box<dyn Write + Send>>) -> std::io::Result<Self> {
        let socket = UdpSocket::bind(listen)?;
        // Waits go through `super::wait_for_datagram`; the socket itself never blocks.
        socket.set_nonblocking(true)?;
        let robot = SimRobot::new(options.params.clone(), 0);
        Ok(Self {
            socket,
            hello_key: key.hello_key(),
            key,
            options,
            robot,
            session: None,
            stats: ServerStats::default(),
            started: Instant::now(),
            command_log: command_log.map(CommandLog::start).transpose()?,
            buf: [0; MAX_DATAGRAM],
            out: [0; MAX_DATAGRAM],
        })
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// Serve until `stop` is set (SIGTERM) or `deadline` passes.
    pub fn run(&mut self, stop: &AtomicBool, deadline: Option<Instant>) -> std::io::Result<()> {
        while !stop.load(Ordering::Relaxed) && deadline.map_or(true, |d| Instant::now() < d) {
            if !super::wait_for_datagram(&self.socket, POLL) {
                self.watch_wall_clock();
                continue;
            }
            match self.socket.recv_from(&mut self.buf) {
                // A stop that came while waiting drops what arrived: a stopped server answers nothing.
                Ok(_) if stop.load(Ordering::Relaxed) => break,
                Ok((n, from)) => self.handle(n, from),
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut | std::io::ErrorKind::Interrupted) => {}
                Err(e) => return Err(e),
            }
            self.watch_wall_clock();
        }
        if let Some(log) = self.command_log.as_mut() {
            log.close();
        }
        Ok(())
    }

    fn handle(&mut self, n: usize, from: SocketAddr) {
        self.stats.datagrams += 1;
        let buf = self.buf;
        let frame = match Frame::parse(&buf[..n]) {
            Ok(frame) => frame,
            Err(_) => {
                self.stats.corrupt += 1;
                return;
            }
        };
        match frame.header.kind {
            Kind::Hello => {
                if frame.verify(&self.hello_key).is_err() {
                    self.stats.forged += 1;
                    return;
                }
                match frame.hello() {
                    Ok(hello) => self.open_session(&hello, from),
                    Err(_) => self.stats.corrupt += 1,
                }
            }
            Kind::Step => {
                let Some(session) = self.session.as_mut().filter(|s| s.id == frame.header.session) else {
                    // Another session's datagram (an old one, or a guess) cannot be verified
                    // under this session's key; if it is tagged at all it is out of date.
                    if frame.verify(&self.hello_key).is_ok() {
                        self.stats.forged += 1;
                    } else {
                        self.stats.stale += 1;
                    }
                    return;
                };
                if frame.verify(&session.key).is_err() {
                    self.stats.forged += 1;
                    return;
                }
                match session.window.check(frame.header.seq) {
                    SeqVerdict::Fresh => {}
                    SeqVerdict::Duplicate => return self.stats.duplicate += 1,
                    SeqVerdict::OutOfOrder => return self.stats.out_of_order += 1,
                    SeqVerdict::Stale => return self.stats.stale += 1,
                }
                match frame.step() {
                    Ok(step) => self.execute(&step, frame.header.seq),
                    Err(_) => self.stats.corrupt += 1,
                }
            }
            // Server-bound traffic is hellos and steps only.
            Kind::Welcome | Kind::State => self.stats.forged += 1,
        }
    }

    fn open_session(&mut self, hello: &Hello, from: SocketAddr) {
        if let Some(live) = &self.session {
            let idle = live.last_datagram.elapsed() > self.idle_timeout(live.mode);
            if !live.held && !idle {
                self.stats.hellos_refused_busy += 1;
                return;
            }
        }
        let mut server_nonce = [0u8; NONCE_LEN];
        server_nonce.copy_from_slice(&rand::random::<[u8; NONCE_LEN]>());
        let id = rand::random::<u64>().max(1);
        let key = self.key.derive_session(id, &hello.client_nonce, &server_nonce);
        if hello.reset_simulator {
            self.robot = SimRobot::new(self.options.params.clone(), hello.sim_seed);
        } else {
            // A fresh session re-arms a held robot where it stands.
            self.robot.release();
        }
        let now = Instant::now();
        let mut session = Session {
            id,
            peer: from,
            key,
            mode: hello.mode,
            window: SeqWindow::default(),
            send_seq: 1,
            last_datagram: now,
            last_command_wall: None,
            last_command_robot: None,
            held: false,
            commands_executed: 0,
            advanced: 0.0,
        };
        let welcome = Welcome { client_nonce: hello.client_nonce, server_nonce, truth: self.options.send_truth.then(|| self.robot.true_positions()) };
        let n = encode(Message::Welcome(&welcome), id, session.send_seq, self.now_ns(), &session.key, &mut self.out);
        session.send_seq += 1;
        self.stats.sessions_opened += 1;
        if self.socket.send_to(&self.out[..n], from).is_err() {
            self.stats.send_errors += 1;
        }
        self.session = Some(session);
    }

    fn idle_timeout(&self, mode: SessionMode) -> Duration {
        let link = &self.options.params.link;
        Duration::from_secs_f64(
            match mode {
                SessionMode::Stepped => link.stepped_idle_timeout_ms,
                SessionMode::WallClock => link.command_timeout_ms,
            } * 1e-3,
        )
    }

    fn execute(&mut self, step: &Step, step_seq: u64) {
        self.stats.steps_accepted += 1;
        let timeout = self.options.params.link.command_timeout_ms * 1e-3;
        let Some(mut session) = self.session.take() else { return };
        session.last_datagram = Instant::now();
        for op in step.ops() {
            match op {
                Op::Command(command) => {
                    if session.held {
                        self.stats.commands_refused_held += 1;
                        continue;
                    }
                    // A real controller refuses non-finite setpoints; the robot keeps its own.
                    let _ = poll_ready(self.robot.send_command(command));
                    session.commands_executed += 1;
                    self.stats.commands_executed += 1;
                    session.last_command_wall = Some(Instant::now());
                    session.last_command_robot = Some(self.robot.time());
                    self.log_command(session.id, step_seq, command);
                }
                Op::Advance { dt, until } => {
                    // Bounded: an advance never moves the simulator by more than a second.
                    if dt.is_finite() && *dt > 0.0 && until.is_finite() {
                        // Advances of steps that were lost on the way: caught up first, so the
                        // robot's clock keeps up with the client's.
                        let missed = until - (session.advanced + dt);
                        if missed > 0.5 * dt {
                            self.robot.advance(missed.min(1.0));
                            self.stats.robot_time_caught_up_s += missed.min(1.0);
                        }
                        self.robot.advance(dt.min(1.0));
                        session.advanced = until.max(session.advanced);
                    }
                    if let (SessionMode::Stepped, false, Some(last)) = (session.mode, session.held, session.last_command_robot) {
                        let silence = self.robot.time() - last;
                        if silence > timeout {
                            self.hold(&mut session, HoldReason::CommandTimeout, silence);
                        }
                    }
                }
                Op::Stop => {
                    let _ = poll_ready(self.robot.stop());
                }
                Op::SimFaults(faults) => self.robot.faults = *faults,
            }
        }
        if step.want_state {
            let state = self.robot.sample_state();
            let report = StateReport {
                reply_to: step_seq,
                state,
                held: session.held,
                commands_executed: session.commands_executed,
                truth: self.options.send_truth.then(|| self.robot.true_positions()),
            };
            let n = encode(Message::State(&report), session.id, session.send_seq, self.now_ns(), &session.key, &mut self.out);
            session.send_seq += 1;
            match self.socket.send_to(&self.out[..n], session.peer) {
                Ok(_) => self.stats.replies_sent += 1,
                Err(_) => self.stats.send_errors += 1,
            }
        }
        self.session = Some(session);
    }

    fn watch_wall_clock(&mut self) {
        let Some(mut session) = self.session.take() else { return };
        if !session.held {
            let link = &self.options.params.link;
            match session.mode {
                SessionMode::WallClock => {
                    let silence = session.last_command_wall.map_or(0.0, |t| t.elapsed().as_secs_f64());
                    if silence > link.command_timeout_ms * 1e-3 {
                        self.hold(&mut session, HoldReason::CommandTimeout, silence);
                    }
                }
                SessionMode::Stepped => {
                    let silence = session.last_datagram.elapsed().as_secs_f64();
                    if silence > link.stepped_idle_timeout_ms * 1e-3 {
                        self.hold(&mut session, HoldReason::ClientSilent, silence);
                    }
                }
            }
        }
        self.session = Some(session);
    }

    fn hold(&mut self, session: &mut Session, reason: HoldReason, silence_s: f64) {
        let _ = poll_ready(self.robot.stop());
        session.held = true;
        let link = &self.options.params.link;
        let timeout_ms = match reason {
            HoldReason::CommandTimeout => link.command_timeout_ms,
            HoldReason::ClientSilent => link.stepped_idle_timeout_ms,
        };
        self.stats.holds.push(HoldEvent {
            session: session.id,
            reason,
            at_s: self.started.elapsed().as_secs_f64(),
            robot_time_s: self.robot.time(),
            silence_ms: silence_s * 1e3,
            timeout_ms,
        });
    }

    fn log_command(&mut self, session: u64, step_seq: u64, c: &MotorCommand) {
        if let Some(log) = &self.command_log {
            if !log.log(LoggedCommand { session, step_seq, command: *c }) {
                self.stats.command_log_dropped += 1;
            }
        }
    }

    fn now_ns(&self) -> u64 {
        self.started.elapsed().as_nanos() as u64
    }

    /// The simulated robot (for inspection after a run).
    pub fn robot(&self) -> &SimRobot {
        &self.robot
    }
}
