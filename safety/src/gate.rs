//! The safety gate between the controller and the robot adapter (SPEC §8).
//!
//! The gate runs on the control thread and must decide in the same cycle, so it shares only
//! lock-free atomics with the watchdog: the tripped flag, the watchdog's heartbeat (count and
//! time as `f64` bits), the granted mode, and the hold setpoint (published for the recorder and
//! the watchdog). The watchdog side is a cloneable [`GateHandle`]; the control side is the
//! single [`SafetyGate`].
//!
//! Fail-safe: the gate passes nothing until the watchdog has beaten at least once, and holds
//! as soon as the heartbeat is older than `heartbeat_timeout` — a dead watchdog stops motion.
//! A stale heartbeat latches the gate (as an SR-TIMING trip) until an operator acknowledges.

use crate::limits::Limits;
use crate::monitors::mode::{check_mode_change, ModeRuleViolation};
use crate::requirement::RequirementId;
use devices::kinematics::{MotorVector, MOTOR_NAMES};
use devices::{MotionMode, MotorCommand, RobotParams};
use std::sync::atomic::{fence, AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::Arc;

/// Why the gate held instead of passing a command.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum HoldReason {
    #[error("watchdog tripped ({})", requirement.map(RequirementId::as_str).unwrap_or("unknown requirement"))]
    Tripped { requirement: Option<RequirementId> },
    #[error("no watchdog heartbeat yet")]
    NoHeartbeat,
    #[error("watchdog heartbeat {age:.4} s old (timeout {timeout:.4} s)")]
    HeartbeatStale { age: f64, timeout: f64 },
    #[error("command has a non-finite setpoint or time")]
    NonFinite,
    #[error("command tagged {} while {} is granted", commanded.name(), granted.name())]
    ModeMismatch { commanded: MotionMode, granted: MotionMode },
    #[error("{0}")]
    ModeViolation(ModeRuleViolation),
    #[error("motor {} step {step:.3e} m exceeds the per-cycle clamp {limit:.3e} m", MOTOR_NAMES[*motor])]
    StepTooLarge { motor: usize, step: f64, limit: f64 },
    #[error("motor {} setpoint {value:.4e} m outside its travel", MOTOR_NAMES[*motor])]
    OutOfTravel { motor: usize, value: f64 },
}

impl HoldReason {
    /// The requirement a rejected command violates; `None` for holds that are not about the
    /// command (tripped, heartbeat).
    pub fn requirement(&self) -> Option<RequirementId> {
        match self {
            HoldReason::Tripped { .. } => None,
            HoldReason::NoHeartbeat | HoldReason::HeartbeatStale { .. } => None,
            HoldReason::NonFinite => Some(RequirementId::Plaus),
            HoldReason::ModeMismatch { .. } | HoldReason::ModeViolation(_) => Some(RequirementId::Mode),
            HoldReason::StepTooLarge { .. } | HoldReason::OutOfTravel { .. } => Some(RequirementId::Speed),
        }
    }
}

/// What the gate did with one command. Either way `command()` is what goes to the robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GateDecision {
    Pass(MotorCommand),
    /// A hold command: setpoint frozen at the last passed setpoint (or the measured position
    /// when nothing has passed yet), mode [`MotionMode::Hold`].
    Hold {
        command: MotorCommand,
        reason: HoldReason,
    },
}

impl GateDecision {
    pub fn command(&self) -> &MotorCommand {
        match self {
            GateDecision::Pass(c) => c,
            GateDecision::Hold { command, .. } => command,
        }
    }

    pub fn passed(&self) -> bool {
        matches!(self, GateDecision::Pass(_))
    }

    pub fn hold_reason(&self) -> Option<HoldReason> {
        match self {
            GateDecision::Pass(_) => None,
            GateDecision::Hold { reason, .. } => Some(*reason),
        }
    }
}

/// Unknown codes read as the safest mode.
fn mode_from_code(code: u8) -> MotionMode {
    MotionMode::from_code(code).unwrap_or(MotionMode::Hold)
}

fn requirement_code(requirement: Option<RequirementId>) -> u8 {
    requirement.map(|r| r as u8 + 1).unwrap_or(0)
}

fn requirement_from_code(code: u8) -> Option<RequirementId> {
    code.checked_sub(1).and_then(|i| RequirementId::ALL.get(i as usize).copied())
}

/// The atomics shared by gate and handles.
#[derive(Debug)]
struct GateShared {
    tripped: AtomicBool,
    trip_requirement: AtomicU8,
    heartbeat_count: AtomicU64,
    heartbeat_time_bits: AtomicU64,
    granted_mode: AtomicU8,
    in_eye: AtomicBool,
    /// Seqlock version of `hold_setpoint` (odd while the gate writes it).
    hold_version: AtomicU64,
    hold_setpoint: [AtomicU64; 5],
    rejections: AtomicU64,
    last_rejection_requirement: AtomicU8,
    /// Incremented by every acknowledgement that clears a trip.
    clears: AtomicU64,
    /// The abort logic may withdraw the slider while a trip is latched (see
    /// [`GateHandle::permit_abort_retract`]).
    abort_retract_permitted: AtomicBool,
}

/// The watchdog's (and supervisor's) side of the gate. Cheap to clone.
#[derive(Debug, Clone)]
pub struct GateHandle {
    shared: Arc<GateShared>,
}

impl GateHandle {
    /// Trip the gate: from the next `filter` call on, every command is held.
    pub fn trip(&self, requirement: RequirementId) {
        // Record the cause before raising the flag so a reader that sees the flag sees a cause.
        let _ = self.shared.trip_requirement.compare_exchange(0, requirement_code(Some(requirement)), Ordering::AcqRel, Ordering::Acquire);
        self.shared.tripped.store(true, Ordering::Release);
    }

    /// Clear the trip; only [`crate::Watchdog::acknowledge`] calls this.
    pub(crate) fn clear_trip(&self) {
        self.shared.clears.fetch_add(1, Ordering::AcqRel);
        self.shared.tripped.store(false, Ordering::Release);
        self.shared.trip_requirement.store(0, Ordering::Release);
    }

    pub fn is_tripped(&self) -> bool {
        self.shared.tripped.load(Ordering::Acquire)
    }

    pub fn tripped_by(&self) -> Option<RequirementId> {
        if self.is_tripped() {
            requirement_from_code(self.shared.trip_requirement.load(Ordering::Acquire))
        } else {
            None
        }
    }

    /// The watchdog is alive at `time` (same clock as the gate's `now`).
    pub fn heartbeat(&self, time: f64) {
        self.shared.heartbeat_time_bits.store(time.to_bits(), Ordering::Release);
        self.shared.heartbeat_count.fetch_add(1, Ordering::AcqRel);
    }

    pub fn heartbeat_count(&self) -> u64 {
        self.shared.heartbeat_count.load(Ordering::Acquire)
    }

    pub fn heartbeat_time(&self) -> Option<f64> {
        (self.heartbeat_count() > 0).then(|| f64::from_bits(self.shared.heartbeat_time_bits.load(Ordering::Acquire)))
    }

    /// The supervisor grants a motion mode (and says whether the needle is in the eye).
    /// While a trip is latched, let retract commands (slider outward only, SR-MODE and the step
    /// clamp still apply) through: SPEC §7's abort retracts the needle from tissue when the
    /// fault leaves the robot trustworthy. The supervisor decides; everything else stays held
    /// until an operator acknowledges.
    pub fn permit_abort_retract(&self, permitted: bool) {
        self.shared.abort_retract_permitted.store(permitted, Ordering::Release);
    }

    pub fn abort_retract_permitted(&self) -> bool {
        self.shared.abort_retract_permitted.load(Ordering::Acquire)
    }

    pub fn grant(&self, mode: MotionMode, in_eye: bool) {
        self.shared.in_eye.store(in_eye, Ordering::Release);
        self.shared.granted_mode.store(mode.code(), Ordering::Release);
    }

    pub fn granted(&self) -> (MotionMode, bool) {
        (mode_from_code(self.shared.granted_mode.load(Ordering::Acquire)), self.shared.in_eye.load(Ordering::Acquire))
    }

    /// The setpoint the gate holds at (the last passed one), once any has passed.
    pub fn hold_setpoint(&self) -> Option<MotorVector> {
        loop {
            let v1 = self.shared.hold_version.load(Ordering::Acquire);
            if v1 == 0 {
                return None;
            }
            if !v1.is_multiple_of(2) {
                std::hint::spin_loop();
                continue;
            }
            let mut m = MotorVector::zeros();
            for i in 0..5 {
                m[i] = f64::from_bits(self.shared.hold_setpoint[i].load(Ordering::Relaxed));
            }
            fence(Ordering::Acquire);
            if self.shared.hold_version.load(Ordering::Relaxed) == v1 {
                return Some(m);
            }
        }
    }

    /// How many commands the gate rejected for their content, and the requirement of the last.
    pub fn rejections(&self) -> (u64, Option<RequirementId>) {
        let count = self.shared.rejections.load(Ordering::Acquire);
        (count, requirement_from_code(self.shared.last_rejection_requirement.load(Ordering::Acquire)))
    }
}

/// The control thread's side: filters every motion command.
#[derive(Debug)]
pub struct SafetyGate {
    shared: Arc<GateShared>,
    heartbeat_timeout: f64,
    /// Per motor: max_speed · Δt, the largest setpoint change one cycle may make.
    max_step: f64,
    /// The control period, and the most periods one late command's step may span (the loop
    /// deadline): after a stall of the loop the step may cover the time that really passed.
    period: f64,
    max_late_periods: f64,
    /// When the previous command (passed or held) was filtered.
    last_filtered: Option<f64>,
    mode_tolerance: f64,
    motor_min: MotorVector,
    motor_max: MotorVector,
    last_passed: Option<MotorVector>,
    /// Granted mode at the previous `filter` call: one command still tagged with the mode
    /// granted just before a change is held without counting as a rejection (grant race).
    previous_granted: Option<MotionMode>,
    /// The `clears` count this gate last saw.
    seen_clears: u64,
}

/// Create a gate and its handle. The granted mode starts as hold (nothing moves until the
/// supervisor grants a mode and the watchdog beats).
pub fn safety_gate(limits: &Limits, robot: &RobotParams) -> (SafetyGate, GateHandle) {
    let shared = Arc::new(GateShared {
        tripped: AtomicBool::new(false),
        trip_requirement: AtomicU8::new(0),
        heartbeat_count: AtomicU64::new(0),
        heartbeat_time_bits: AtomicU64::new(0f64.to_bits()),
        granted_mode: AtomicU8::new(MotionMode::Hold.code()),
        in_eye: AtomicBool::new(false),
        hold_version: AtomicU64::new(0),
        hold_setpoint: std::array::from_fn(|_| AtomicU64::new(0)),
        rejections: AtomicU64::new(0),
        last_rejection_requirement: AtomicU8::new(0),
        clears: AtomicU64::new(0),
        abort_retract_permitted: AtomicBool::new(false),
    });
    // A hair of slack so a controller stepping exactly at max speed is not rejected by round-off.
    let max_step = robot.motors.max_speed * limits.period() * (1.0 + 1e-9) + 1e-15;
    let gate = SafetyGate {
        shared: shared.clone(),
        heartbeat_timeout: limits.safety.heartbeat_timeout,
        max_step,
        period: limits.period(),
        max_late_periods: (limits.safety.loop_deadline / limits.period()).floor().max(1.0),
        last_filtered: None,
        mode_tolerance: limits.safety.mode_tolerance,
        motor_min: robot.motor_min(),
        motor_max: robot.motor_max(),
        last_passed: None,
        previous_granted: None,
        seen_clears: 0,
    };
    (gate, GateHandle { shared })
}

impl SafetyGate {
    pub fn handle(&self) -> GateHandle {
        GateHandle { shared: self.shared.clone() }
    }

    /// Largest per-cycle setpoint change per motor (m).
    pub fn max_step(&self) -> f64 {
        self.max_step
    }

    pub fn last_passed(&self) -> Option<MotorVector> {
        self.last_passed
    }

    /// Pass `command` only if the watchdog has not tripped, its heartbeat is fresh, the command
    /// is finite, tagged with the granted mode (or a hold that changes nothing), obeys the mode's
    /// rule (SR-MODE) and the per-cycle step clamp, and stays in travel. Otherwise return a hold
    /// command in this same cycle. `measured` is the hold point before anything has passed.
    ///
    /// After an acknowledged trip the reference restarts from `measured`: the robot may have
    /// moved off the held setpoint (that is often why it tripped), and the first step must be
    /// small relative to where it is, not where it was told to be.
    pub fn filter(&mut self, command: MotorCommand, now: f64, measured: &MotorVector) -> GateDecision {
        let clears = self.shared.clears.load(Ordering::Acquire);
        if clears != self.seen_clears {
            self.seen_clears = clears;
            self.last_passed = None;
        }
        let reference = self.last_passed.unwrap_or(*measured);
        let granted = mode_from_code(self.shared.granted_mode.load(Ordering::Acquire));
        let previous_granted = self.previous_granted.replace(granted);
        let max_step = self.step_limit(now);
        self.last_filtered = Some(now).filter(|t| t.is_finite());
        match self.check(&command, now, &reference, granted, max_step) {
            Ok(()) => {
                self.last_passed = Some(command.setpoint);
                self.publish_hold_setpoint(&command.setpoint);
                GateDecision::Pass(command)
            }
            Err(reason) => {
                let grant_race =
                    matches!(reason, HoldReason::ModeMismatch { commanded, .. } if Some(commanded) == previous_granted && previous_granted != Some(granted));
                if let HoldReason::HeartbeatStale { .. } = reason {
                    // A watchdog that stopped beating is a fault: latch, so motion resumes only
                    // after an operator acknowledges (the watchdog records it as SR-TIMING).
                    let _ =
                        self.shared.trip_requirement.compare_exchange(0, requirement_code(Some(RequirementId::Timing)), Ordering::AcqRel, Ordering::Acquire);
                    self.shared.tripped.store(true, Ordering::Release);
                }
                if let Some(requirement) = reason.requirement().filter(|_| !grant_race) {
                    self.shared.last_rejection_requirement.store(requirement_code(Some(requirement)), Ordering::Release);
                    self.shared.rejections.fetch_add(1, Ordering::AcqRel);
                }
                GateDecision::Hold {
                    command: MotorCommand {
                        seq: command.seq,
                        time: if now.is_finite() { now } else { command.time },
                        setpoint: reference,
                        mode: MotionMode::Hold,
                    },
                    reason,
                }
            }
        }
    }

    /// The step clamp for a command at `now`: `max_step` per control period since the previous
    /// command, at least one period and at most the loop deadline's worth.
    fn step_limit(&self, now: f64) -> f64 {
        let periods = self.last_filtered.map_or(1.0, |last| ((now - last) / self.period).round());
        if periods > 1.0 {
            self.max_step * periods.min(self.max_late_periods)
        } else {
            self.max_step
        }
    }

    fn check(&self, command: &MotorCommand, now: f64, reference: &MotorVector, granted: MotionMode, max_step: f64) -> Result<(), HoldReason> {
        let abort_retract =
            command.mode == MotionMode::Retract && granted == MotionMode::Retract && self.shared.abort_retract_permitted.load(Ordering::Acquire);
        if self.shared.tripped.load(Ordering::Acquire) && !abort_retract {
            return Err(HoldReason::Tripped { requirement: requirement_from_code(self.shared.trip_requirement.load(Ordering::Acquire)) });
        }
        if self.shared.heartbeat_count.load(Ordering::Acquire) == 0 {
            return Err(HoldReason::NoHeartbeat);
        }
        let beat = f64::from_bits(self.shared.heartbeat_time_bits.load(Ordering::Acquire));
        let age = now - beat;
        if !(age <= self.heartbeat_timeout) {
            return Err(HoldReason::HeartbeatStale { age, timeout: self.heartbeat_timeout });
        }
        if !(command.setpoint.iter().all(|x| x.is_finite()) && command.time.is_finite()) {
            return Err(HoldReason::NonFinite);
        }
        if !reference.iter().all(|x| x.is_finite()) {
            return Err(HoldReason::NonFinite);
        }
        let in_eye = self.shared.in_eye.load(Ordering::Acquire);
        if command.mode != granted && command.mode != MotionMode::Hold {
            return Err(HoldReason::ModeMismatch { commanded: command.mode, granted });
        }
        check_mode_change(command.mode, in_eye, reference, &command.setpoint, self.mode_tolerance).map_err(HoldReason::ModeViolation)?;
        for motor in 0..5 {
            let step = (command.setpoint[motor] - reference[motor]).abs();
            if !(step <= max_step) {
                return Err(HoldReason::StepTooLarge { motor, step, limit: max_step });
            }
            let value = command.setpoint[motor];
            if !(value >= self.motor_min[motor] && value <= self.motor_max[motor]) {
                return Err(HoldReason::OutOfTravel { motor, value });
            }
        }
        Ok(())
    }

    fn publish_hold_setpoint(&self, setpoint: &MotorVector) {
        // Single writer seqlock: odd version while writing.
        let version = self.shared.hold_version.load(Ordering::Relaxed);
        let writing = if version.is_multiple_of(2) { version + 1 } else { version };
        self.shared.hold_version.store(writing, Ordering::Relaxed);
        fence(Ordering::Release);
        for i in 0..5 {
            self.shared.hold_setpoint[i].store(setpoint[i].to_bits(), Ordering::Relaxed);
        }
        self.shared.hold_version.store(writing + 1, Ordering::Release);
    }
}
