//! How the control core reaches the robot: in-line (the simulator stepped in lockstep on the
//! control thread, the default for runs, tests and campaigns), through the robot adapter task
//! (bounded channels to an async task that owns the device behind [`devices::Robot`], the same
//! trait real hardware implements), or over the network to a robot server
//! ([`devices::link`], one UDP exchange per cycle on the control thread).
//!
//! The channel protocol is one FIFO, so the adapter sees faults, samples, commands and clock
//! advances in the order the control core issued them; only `Sample` waits for a reply. With
//! the simulated clock the adapter advances the simulator by exactly the period it is told,
//! which keeps a channel run bit-identical to the in-line one.

use devices::link::chaos::ChaosControl;
use devices::link::{ClientStats, LinkClient};
use devices::{MotorCommand, MotorVector, Robot, RobotFaults, RobotState, SimRobot};
use std::sync::atomic::AtomicBool;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;

/// What the control thread tells the robot adapter.
#[derive(Debug, Clone, Copy)]
pub enum ToRobot {
    /// Read the encoders now and reply with a [`RobotPacket`].
    Sample,
    Command(MotorCommand),
    /// Let `dt` seconds of robot time pass (the simulator's clock follows the control clock).
    Advance(f64),
    /// New simulated hardware faults (fault injection; a real adapter ignores them).
    Faults(RobotFaults),
    /// E-stop: cut the drive.
    Stop,
}

/// What the adapter sends back: a state packet (reply to [`ToRobot::Sample`]) or, after each
/// [`ToRobot::Advance`], the simulator's ground truth alone. Ground truth (the true motor
/// positions) is for the recording and the referee only — never for control.
#[derive(Debug, Clone, Copy)]
pub enum RobotPacket {
    State { state: RobotState, truth: Option<MotorVector> },
    Truth(MotorVector),
}

/// The control-side end of the robot adapter's channels.
pub struct RemoteRobot {
    to_robot: mpsc::Sender<ToRobot>,
    from_robot: Receiver<RobotPacket>,
    /// How long a sample may take before the state counts as missing.
    reply_timeout: Duration,
    last_state: Option<RobotState>,
    /// Ground truth as of the last packet; `truth_behind` while an advance's update is unread.
    truth: std::cell::Cell<Option<MotorVector>>,
    truth_behind: std::cell::Cell<bool>,
    faults: RobotFaults,
    /// Messages that could not be queued (full queue or adapter gone).
    pub lost_messages: u64,
}

impl RemoteRobot {
    pub fn new(to_robot: mpsc::Sender<ToRobot>, from_robot: Receiver<RobotPacket>, reply_timeout: Duration) -> Self {
        Self {
            to_robot,
            from_robot,
            reply_timeout,
            last_state: None,
            truth: std::cell::Cell::new(None),
            truth_behind: std::cell::Cell::new(false),
            faults: RobotFaults::default(),
            lost_messages: 0,
        }
    }

    fn send(&mut self, message: ToRobot) {
        if self.to_robot.try_send(message).is_err() {
            self.lost_messages += 1;
        }
    }
}

/// The robot behind the wire protocol (`run --robot-link`): a [`LinkClient`] on the control
/// thread, one exchange per cycle, and the simulated-hardware fault switches it forwards.
pub struct NetworkRobot {
    pub client: LinkClient,
    faults: RobotFaults,
    switches: Option<LinkFaultSwitches>,
}

/// What the catalogue's link faults act on in a run over a loopback link: the chaos proxy
/// between client and server, and the server thread's stop (its death).
#[derive(Debug, Clone)]
pub struct LinkFaultSwitches {
    pub chaos: Arc<ChaosControl>,
    pub server_stop: Arc<AtomicBool>,
}

impl NetworkRobot {
    pub fn new(client: LinkClient) -> Self {
        Self { client, faults: RobotFaults::default(), switches: None }
    }

    pub fn has_fault_switches(&self) -> bool {
        self.switches.is_some()
    }

    /// A robot whose link the fault schedule can attack (link faults).
    pub fn with_fault_switches(client: LinkClient, switches: LinkFaultSwitches) -> Self {
        Self { client, faults: RobotFaults::default(), switches: Some(switches) }
    }
}

impl From<LinkClient> for NetworkRobot {
    fn from(client: LinkClient) -> Self {
        NetworkRobot::new(client)
    }
}

/// The robot as the engine sees it.
pub enum RobotLink {
    Inline(SimRobot),
    Remote(RemoteRobot),
    Network(Box<NetworkRobot>),
}

/// A state for a robot that never answered: non-finite, which SR-PLAUS refuses.
const NO_STATE: RobotState = RobotState {
    seq: 0,
    time: 0.0,
    encoders: MotorVector::new(f64::NAN, f64::NAN, f64::NAN, f64::NAN, f64::NAN),
    status: devices::RobotStatus::Stopped,
    drive_travel: None,
};

impl RobotLink {
    /// The next raw state packet. A remote robot that does not answer in time repeats its last
    /// packet (same sequence number and time stamp), which the watchdog's stale-state check sees.
    pub fn sample_state(&mut self) -> RobotState {
        match self {
            RobotLink::Inline(robot) => robot.sample_state(),
            RobotLink::Remote(remote) => {
                // A reply that came after its deadline is stale: never use it for this cycle.
                while remote.from_robot.try_recv().is_ok() {}
                remote.send(ToRobot::Sample);
                let deadline = std::time::Instant::now() + remote.reply_timeout;
                loop {
                    let left = deadline.saturating_duration_since(std::time::Instant::now());
                    match remote.from_robot.recv_timeout(left) {
                        Ok(RobotPacket::State { state, truth }) => {
                            remote.last_state = Some(state);
                            remote.truth.set(Some(truth.unwrap_or(state.encoders)));
                            remote.truth_behind.set(false);
                            return state;
                        }
                        Ok(RobotPacket::Truth(_)) => continue,
                        Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => {
                            remote.lost_messages += 1;
                            return remote.last_state.unwrap_or(NO_STATE);
                        }
                    }
                }
            }
            // A lost exchange repeats the last packet, as for the channel adapter.
            RobotLink::Network(network) => network.client.exchange().unwrap_or_else(|_| network.client.last_state().unwrap_or(NO_STATE)),
        }
    }

    pub fn apply_command(&mut self, command: &MotorCommand) {
        match self {
            RobotLink::Inline(robot) => {
                // A rejected (non-finite) setpoint leaves the old one: the robot keeps its
                // position, which is what the watchdog and the referee then see.
                let _ = robot.apply_command(command);
            }
            RobotLink::Remote(remote) => remote.send(ToRobot::Command(*command)),
            RobotLink::Network(network) => {
                let _ = devices::robot::poll_ready(network.client.send_command(command));
            }
        }
    }

    pub fn advance(&mut self, dt: f64) {
        match self {
            RobotLink::Inline(robot) => robot.advance(dt),
            RobotLink::Remote(remote) => {
                remote.send(ToRobot::Advance(dt));
                remote.truth_behind.set(true);
            }
            RobotLink::Network(network) => network.client.queue_advance(dt),
        }
    }

    /// The simulator's true motor positions now (ground truth side channel; a remote robot's
    /// truth after an advance is read when first asked for; a network robot's is that of its
    /// last state report). A link without ground truth reports the encoders.
    pub fn true_positions(&self) -> MotorVector {
        match self {
            RobotLink::Inline(robot) => robot.true_positions(),
            RobotLink::Remote(remote) => {
                if remote.truth_behind.get() {
                    let deadline = std::time::Instant::now() + remote.reply_timeout;
                    while let Ok(packet) = remote.from_robot.recv_timeout(deadline.saturating_duration_since(std::time::Instant::now())) {
                        match packet {
                            RobotPacket::Truth(truth) => {
                                remote.truth.set(Some(truth));
                                break;
                            }
                            RobotPacket::State { .. } => continue,
                        }
                    }
                    remote.truth_behind.set(false);
                }
                remote.truth.get().unwrap_or(MotorVector::from_element(f64::NAN))
            }
            RobotLink::Network(network) => {
                network.client.truth().or(network.client.last_state().map(|s| s.encoders)).unwrap_or(MotorVector::from_element(f64::NAN))
            }
        }
    }

    /// The simulated hardware faults, to be changed and then [`RobotLink::commit_faults`]ed.
    pub fn faults_mut(&mut self) -> &mut RobotFaults {
        match self {
            RobotLink::Inline(robot) => &mut robot.faults,
            RobotLink::Remote(remote) => &mut remote.faults,
            RobotLink::Network(network) => &mut network.faults,
        }
    }

    pub fn commit_faults(&mut self) {
        match self {
            RobotLink::Inline(_) => {}
            RobotLink::Remote(remote) => {
                let faults = remote.faults;
                remote.send(ToRobot::Faults(faults));
            }
            RobotLink::Network(network) => {
                let faults = network.faults;
                network.client.queue_faults(faults);
            }
        }
    }

    /// Cut the drive (e-stop).
    pub fn stop(&mut self) {
        match self {
            RobotLink::Inline(robot) => {
                let _ = devices::robot::poll_ready(Robot::stop(robot));
            }
            RobotLink::Remote(remote) => remote.send(ToRobot::Stop),
            RobotLink::Network(network) => {
                let _ = devices::robot::poll_ready(Robot::stop(&mut network.client));
            }
        }
    }

    /// The low-level PID state (in-line simulator only; for debugging output).
    pub fn pid_state(&self) -> Option<[(f64, f64); 5]> {
        match self {
            RobotLink::Inline(robot) => Some(robot.pid_state()),
            RobotLink::Remote(_) | RobotLink::Network(_) => None,
        }
    }

    /// Messages lost on the link so far (always 0 in-line).
    pub fn lost_messages(&self) -> u64 {
        match self {
            RobotLink::Inline(_) => 0,
            RobotLink::Remote(remote) => remote.lost_messages,
            RobotLink::Network(network) => network.client.stats().replies_lost,
        }
    }

    /// The switches of the link faults, in a run over a link that has them.
    pub fn link_fault_switches(&self) -> Option<&LinkFaultSwitches> {
        match self {
            RobotLink::Network(network) => network.switches.as_ref(),
            _ => None,
        }
    }

    /// The network link's counters (`run --robot-link` only).
    pub fn network_stats(&self) -> Option<ClientStats> {
        match self {
            RobotLink::Network(network) => Some(network.client.stats()),
            _ => None,
        }
    }
}

/// The robot adapter task: owns the simulated robot, serves the control thread's messages in
/// order through the [`devices::Robot`] trait, and returns the robot when the control side hangs
/// up. The simulator advances by the period the control core tells it, under either clock, so
/// its time stamps stay on the control clock (a missed real-time cycle is a cycle in which the
/// simulated robot did not move either); real hardware keeps its own time.
pub async fn robot_adapter(mut robot: SimRobot, mut inbox: mpsc::Receiver<ToRobot>, outbox: SyncSender<RobotPacket>) -> SimRobot {
    while let Some(message) = inbox.recv().await {
        match message {
            ToRobot::Sample => {
                let Ok(state) = robot.read_state().await else { continue };
                // A full or closed reply queue: the control side is gone or not reading; the
                // control side counts the missing reply itself.
                let _ = outbox.try_send(RobotPacket::State { state, truth: Some(robot.true_positions()) });
            }
            ToRobot::Command(command) => {
                let _ = robot.send_command(&command).await;
            }
            ToRobot::Advance(dt) => {
                robot.advance(dt);
                let _ = outbox.try_send(RobotPacket::Truth(robot.true_positions()));
            }
            ToRobot::Faults(faults) => robot.faults = faults,
            ToRobot::Stop => {
                let _ = robot.stop().await;
            }
        }
    }
    robot
}
