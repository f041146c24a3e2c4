//! SR-TIMING: robot state updates, the control loop, perception results and the watchdog's own
//! cycle within their deadlines. A late value is a wrong value for a moving robot. A robot
//! adapter that reports its link lost trips it at once.

use crate::limits::Limits;
use crate::requirement::Verdict;
use devices::{MotorCommand, RobotState, RobotStatus};

/// Control time is a sum of periods: a gap of exactly a deadline (16 periods) can come out a few
/// picoseconds longer. Gaps within a microsecond of the deadline count as meeting it.
const TIME_ROUNDING: f64 = 1e-6;

#[derive(Debug, Clone, PartialEq)]
pub struct TimingMonitor {
    pub state_deadline: f64,
    pub loop_deadline: f64,
    pub perception_deadline: f64,
    last_packet_time: Option<f64>,
    last_command: Option<(u64, f64)>,
    last_tick: Option<f64>,
    /// Time of the last perception result, or when results started being required.
    perception_reference: Option<f64>,
}

/// Per-cycle timing values.
#[derive(Debug, Clone, PartialEq)]
pub struct TimingOutcome {
    /// `time − state.time` (s).
    pub state_age: f64,
    pub verdict: Verdict,
}

impl TimingMonitor {
    pub fn new(limits: &Limits) -> Self {
        let f = &limits.safety;
        Self {
            state_deadline: f.state_deadline,
            loop_deadline: f.loop_deadline,
            perception_deadline: f.perception_deadline,
            last_packet_time: None,
            last_command: None,
            last_tick: None,
            perception_reference: None,
        }
    }

    pub fn reset(&mut self) {
        self.last_packet_time = None;
        self.last_command = None;
        self.last_tick = None;
        self.perception_reference = None;
    }

    /// Check one cycle. `new_packet` tells whether `state` is a packet not seen before.
    pub fn check(&mut self, time: f64, state: &RobotState, new_packet: bool, command: Option<&MotorCommand>, perception_required: bool) -> TimingOutcome {
        let state_age = time - state.time;
        let mut verdict = Verdict::Nominal;
        if state.status == RobotStatus::LinkLost {
            // The adapter has given the robot up (its link's loss threshold): no need to wait for
            // the state to age past the deadline.
            verdict = Verdict::violation(
                state_age,
                self.state_deadline,
                crate::inline_text!("robot link lost: no state report since packet {} ({:.2} ms ago)", state.seq, state_age * 1e3),
            );
        } else if !(state_age <= self.state_deadline + TIME_ROUNDING) {
            verdict = Verdict::violation(
                state_age,
                self.state_deadline,
                crate::inline_text!("robot state {:.2} ms old (deadline {:.2} ms)", state_age * 1e3, self.state_deadline * 1e3),
            );
        }
        if new_packet {
            if let Some(previous) = self.last_packet_time {
                let period = state.time - previous;
                if period > self.state_deadline + TIME_ROUNDING && !verdict.is_violation() {
                    verdict = Verdict::violation(
                        period,
                        self.state_deadline,
                        crate::inline_text!("robot packets {:.2} ms apart (deadline {:.2} ms)", period * 1e3, self.state_deadline * 1e3),
                    );
                }
            }
            self.last_packet_time = Some(state.time);
        }
        if let Some(previous_tick) = self.last_tick {
            let period = time - previous_tick;
            if period > self.loop_deadline + TIME_ROUNDING && !verdict.is_violation() {
                verdict = Verdict::violation(
                    period,
                    self.loop_deadline,
                    crate::inline_text!("watchdog cycle took {:.2} ms (deadline {:.2} ms)", period * 1e3, self.loop_deadline * 1e3),
                );
            }
        }
        self.last_tick = Some(time);
        if let Some(command) = command {
            if let Some((seq, previous_time)) = self.last_command {
                if command.seq != seq {
                    let period = command.time - previous_time;
                    if period > self.loop_deadline + TIME_ROUNDING && !verdict.is_violation() {
                        verdict = Verdict::violation(
                            period,
                            self.loop_deadline,
                            crate::inline_text!("control loop period {:.2} ms (deadline {:.2} ms)", period * 1e3, self.loop_deadline * 1e3),
                        );
                    }
                }
            }
            let command_age = time - command.time;
            if command_age > self.loop_deadline + TIME_ROUNDING && !verdict.is_violation() {
                verdict = Verdict::violation(
                    command_age,
                    self.loop_deadline,
                    crate::inline_text!(
                        "no motion command for {:.2} ms: control loop stalled (deadline {:.2} ms)",
                        command_age * 1e3,
                        self.loop_deadline * 1e3
                    ),
                );
            }
            self.last_command = Some((command.seq, command.time));
        }
        if perception_required {
            let reference = *self.perception_reference.get_or_insert(time);
            let silence = time - reference;
            if silence > self.perception_deadline && !verdict.is_violation() {
                verdict = Verdict::violation(
                    silence,
                    self.perception_deadline,
                    crate::inline_text!("no perception result for {:.2} s (deadline {:.2} s)", silence, self.perception_deadline),
                );
            }
        } else {
            self.perception_reference = None;
        }
        TimingOutcome { state_age, verdict }
    }

    /// A perception result arrived: check its latency and, if it is usable, restart the arrival
    /// clock — a stream of rejected volumes (blank, saturated, noisy) is no perception at all.
    pub fn on_perception(&mut self, acquired_at: f64, produced_at: f64, now: f64, usable: bool) -> Verdict {
        if usable {
            self.perception_reference = Some(now.max(produced_at));
        }
        let latency = produced_at - acquired_at;
        if !(latency <= self.perception_deadline) {
            Verdict::violation(
                latency,
                self.perception_deadline,
                crate::inline_text!("perception latency {:.2} s (deadline {:.2} s)", latency, self.perception_deadline),
            )
        } else {
            Verdict::Nominal
        }
    }
}
