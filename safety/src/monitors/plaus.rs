//! SR-PLAUS: the encoder stream must be physically possible — finite, within travel, stepping no
//! faster than a motor can move, not frozen while the motor is commanded to move, in sequence,
//! with increasing time stamps — and the robot must not report a fault. Implausible data would
//! silently corrupt every other monitor.
//!
//! Frozen encoders: a 0.05 µm encoder on a motor whose setpoint moved by `frozen_travel` (5 µm,
//! 100 counts) cannot read bit-identical for several packets unless the reading (or the motor)
//! is stuck. A stalled motor looks the same from the encoder stream; both are reported here,
//! well before the tracking error reaches SR-TRACK's tolerance.
//!
//! Where the robot reports its drives' open-loop travel (`RobotState::drive_travel`), a drive
//! that issued `drive_frozen_travel` (1 µm) while its encoder read bit-identical is caught too,
//! whatever the command: a PID that drives on a frozen reading runs the carriage away from a
//! setpoint that never moves, and a stalled carriage slips under a drive that steps on.

use crate::limits::Limits;
use crate::requirement::Verdict;
use devices::kinematics::{MotorVector, MOTOR_NAMES};
use devices::{MotorCommand, RobotParams, RobotState, RobotStatus};

#[derive(Debug, Clone, PartialEq)]
pub struct PlausMonitor {
    /// Largest encoder change per packet (m).
    pub plausible_step: f64,
    /// The robot's packet (control) period (s).
    pub packet_period: f64,
    pub max_lost_packets: u32,
    pub motor_min: MotorVector,
    pub motor_max: MotorVector,
    pub frozen_travel: f64,
    pub drive_frozen_travel: f64,
    previous: Option<RobotState>,
    /// Per motor: the setpoint when the encoder reading last changed, and packets since.
    unchanged_since: [Option<(f64, u32)>; 5],
    /// Per motor: the drive's travel when the encoder reading last changed, and packets since.
    drive_since: [Option<(f64, u32)>; 5],
}

/// Packets a reading must stay bit-identical, besides the commanded travel, to count as frozen.
const FROZEN_PACKETS: u32 = 3;

/// Whether this packet is new, and the plausibility verdict.
#[derive(Debug, Clone, PartialEq)]
pub struct PlausOutcome {
    pub new_packet: bool,
    /// The encoders are finite and usable for the kinematic monitors.
    pub usable: bool,
    pub verdict: Verdict,
}

impl PlausMonitor {
    pub fn new(limits: &Limits, robot: &RobotParams) -> Self {
        Self {
            plausible_step: limits.safety.plausible_step,
            packet_period: limits.period(),
            max_lost_packets: limits.safety.max_lost_packets,
            motor_min: robot.motor_min(),
            motor_max: robot.motor_max(),
            frozen_travel: limits.safety.frozen_travel,
            drive_frozen_travel: limits.safety.drive_frozen_travel,
            previous: None,
            unchanged_since: [None; 5],
            drive_since: [None; 5],
        }
    }

    pub fn reset(&mut self) {
        self.previous = None;
        self.unchanged_since = [None; 5];
        self.drive_since = [None; 5];
    }

    /// `command` is the last command sent to the robot (for the frozen-encoder check).
    pub fn check(&mut self, state: &RobotState, command: Option<&MotorCommand>) -> PlausOutcome {
        let finite = state.encoders.iter().all(|x| x.is_finite()) && state.time.is_finite();
        if !finite {
            let bad = (0..5).find(|&i| !state.encoders[i].is_finite()).map(|i| MOTOR_NAMES[i]).unwrap_or("time stamp");
            return PlausOutcome {
                new_packet: true,
                usable: false,
                verdict: Verdict::violation(f64::NAN, 0.0, crate::inline_text!("robot packet {} has a non-finite {}", state.seq, bad)),
            };
        }
        let mut out = PlausOutcome { new_packet: true, usable: true, verdict: Verdict::Nominal };
        if state.status == RobotStatus::Fault {
            out.verdict = Verdict::violation(1.0, 0.0, crate::inline_text!("robot reports a motor fault in packet {}", state.seq));
        } else if state.status == RobotStatus::Stopped {
            out.verdict = Verdict::Warning;
        }
        // Travel: one plausible step of slack for overshoot at the end stops.
        for i in 0..5 {
            let value = state.encoders[i];
            if (value < self.motor_min[i] - self.plausible_step || value > self.motor_max[i] + self.plausible_step) && !out.verdict.is_violation() {
                out.verdict = Verdict::violation(
                    value,
                    if value < self.motor_min[i] { self.motor_min[i] } else { self.motor_max[i] },
                    crate::inline_text!("motor {} reads {:.4} mm, outside its travel", MOTOR_NAMES[i], value * 1e3),
                );
            }
        }
        if let Some(previous) = self.previous {
            if state.seq == previous.seq {
                out.new_packet = false;
                if state.encoders != previous.encoders && !out.verdict.is_violation() {
                    out.verdict = Verdict::violation(0.0, 0.0, crate::inline_text!("robot packet {} repeated with different encoders", state.seq));
                }
                return out;
            }
            if state.seq < previous.seq {
                if !out.verdict.is_violation() {
                    out.verdict = Verdict::violation(
                        state.seq as f64,
                        previous.seq as f64,
                        crate::inline_text!("robot packet sequence went back from {} to {}", previous.seq, state.seq),
                    );
                }
            } else {
                let gap = state.seq - previous.seq;
                let lost = gap - 1;
                if lost > self.max_lost_packets as u64 && !out.verdict.is_violation() {
                    out.verdict = Verdict::violation(
                        lost as f64,
                        self.max_lost_packets as f64,
                        crate::inline_text!("{lost} robot packets lost before packet {}", state.seq),
                    );
                } else if lost > 0 && !out.verdict.is_violation() {
                    out.verdict = out.verdict.worst(Verdict::Warning);
                }
                if !(state.time > previous.time) && !out.verdict.is_violation() {
                    out.verdict =
                        Verdict::violation(state.time, previous.time, crate::inline_text!("robot time stamp did not increase at packet {}", state.seq));
                }
                // One plausible step per packet interval that went by: by sequence number, or by
                // time stamp when a stalled reader got one packet for several periods.
                let periods_by_time = ((state.time - previous.time) / self.packet_period).round();
                let intervals = (gap.min(u32::MAX as u64) as f64).max(if periods_by_time.is_finite() { periods_by_time.min(u32::MAX as f64) } else { 0.0 });
                let allowed = self.plausible_step * intervals;
                for i in 0..5 {
                    let step = (state.encoders[i] - previous.encoders[i]).abs();
                    if step > allowed && !out.verdict.is_violation() {
                        out.verdict = Verdict::violation(
                            step,
                            allowed,
                            crate::inline_text!("motor {} jumped {:.2} µm in one packet (physically ≤ {:.2} µm)", MOTOR_NAMES[i], step * 1e6, allowed * 1e6),
                        );
                    }
                }
                self.check_frozen(state, &previous, command, &mut out);
                self.check_drive(state, &previous, &mut out);
            }
        }
        self.previous = Some(*state);
        out
    }

    fn check_frozen(&mut self, state: &RobotState, previous: &RobotState, command: Option<&MotorCommand>, out: &mut PlausOutcome) {
        let Some(command) = command.filter(|c| c.setpoint.iter().all(|x| x.is_finite())) else {
            self.unchanged_since = [None; 5];
            return;
        };
        for i in 0..5 {
            let (travel, packets) = change_while_unchanged(&mut self.unchanged_since[i], state.encoders[i] != previous.encoders[i], command.setpoint[i]);
            if travel > self.frozen_travel && packets >= FROZEN_PACKETS && !out.verdict.is_violation() {
                out.verdict = Verdict::violation(
                    travel,
                    self.frozen_travel,
                    crate::inline_text!(
                        "motor {} encoder frozen at {:.4} mm for {packets} packets while commanded {:.1} µm away (frozen encoder or stalled motor)",
                        MOTOR_NAMES[i],
                        state.encoders[i] * 1e3,
                        travel * 1e6
                    ),
                );
            }
        }
    }

    /// A drive that issued more than `drive_frozen_travel` since its encoder last changed, over
    /// at least `FROZEN_PACKETS` packets: the encoder is frozen or the carriage stalled.
    fn check_drive(&mut self, state: &RobotState, previous: &RobotState, out: &mut PlausOutcome) {
        let Some(drive) = state.drive_travel.filter(|d| d.iter().all(|x| x.is_finite())) else {
            self.drive_since = [None; 5];
            return;
        };
        for i in 0..5 {
            let (issued, packets) = change_while_unchanged(&mut self.drive_since[i], state.encoders[i] != previous.encoders[i], drive[i]);
            if issued > self.drive_frozen_travel && packets >= FROZEN_PACKETS && !out.verdict.is_violation() {
                out.verdict = Verdict::violation(
                    issued,
                    self.drive_frozen_travel,
                    crate::inline_text!(
                        "motor {} drive issued {:.2} µm while its encoder read {:.4} mm for {packets} packets (frozen encoder or stalled carriage)",
                        MOTOR_NAMES[i],
                        issued * 1e6,
                        state.encoders[i] * 1e3
                    ),
                );
            }
        }
    }
}

/// How far `value` has moved since an encoder last changed, and over how many packets: `since`
/// holds the value at that change and the packets counted since (restarted when `changed`).
fn change_while_unchanged(since: &mut Option<(f64, u32)>, changed: bool, value: f64) -> (f64, u32) {
    if changed {
        *since = Some((value, 0));
        return (0.0, 0);
    }
    let (reference, packets) = since.unwrap_or((value, 0));
    let packets = packets.saturating_add(1);
    *since = Some((reference, packets));
    ((value - reference).abs(), packets)
}
