//! The timing deadlines as a motion budget (SPEC §8): while the watchdog judges a stale robot
//! state, or the gate still passes commands on a stale heartbeat, the robot moves without
//! supervision. A deadline is long enough when the fastest motion the watchdog tolerates in a
//! phase, kept up for that deadline and two command intervals (the gate holds in the cycle it
//! sees the stale beat, and the robot still reaches the setpoint it was given before), stays
//! inside the phase's displacement budget (`[motion_budget]` in `specs/limits.toml`):
//!
//! `v_tolerated(mode) · (stale_interval + 2 / rate_hz) ≤ budget(mode)`
//!
//! where `stale_interval` is the longest of `state_deadline`, `heartbeat_timeout` and
//! `loop_deadline`, and `v_tolerated` the phase's speed limit times `1 + speed_tolerance` (faster
//! trips SR-SPEED). The same stale interval is the reaction time of the stopping margins
//! ([`crate::StoppingModel`]).

use crate::limits::Limits;
use devices::MotionMode;

/// One phase's budget check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseBudget {
    pub mode: MotionMode,
    /// Fastest tolerated speed of the needle point the budget is about (m/s).
    pub tolerated_speed: f64,
    /// Displacement budget (m).
    pub budget: f64,
    /// Longest stale interval the budget allows: `budget / v − 2 / rate_hz` (s).
    pub allowed_stale: f64,
    /// Motion at the tolerated speed over the configured stale interval and two commands (m).
    pub uncontrolled_motion: f64,
}

impl PhaseBudget {
    pub fn holds(&self) -> bool {
        self.uncontrolled_motion <= self.budget * (1.0 + 1e-9)
    }
}

/// The longest interval over which the watchdog may act on stale information: the robot state
/// it judges (`state_deadline`), the gate's heartbeat (`heartbeat_timeout`) or the control loop's
/// silence (`loop_deadline`).
pub fn stale_interval(limits: &Limits) -> f64 {
    let s = &limits.safety;
    s.state_deadline.max(s.heartbeat_timeout).max(s.loop_deadline)
}

/// The fastest motion the watchdog tolerates in `mode` of the point the mode's budget is about:
/// the tip outside the eye (free), the tip inside it (RCM), the slider (insertion, hold — the
/// watchdog bounds a held slider's drift in the eye by the insertion limit — and retract).
pub fn tolerated_speed(limits: &Limits, mode: MotionMode) -> f64 {
    let v = &limits.speed;
    let limit = match mode {
        MotionMode::Free => v.tip_outside,
        MotionMode::Rcm => v.tip_inside,
        MotionMode::Insertion | MotionMode::Hold => v.slider_insertion,
        MotionMode::Retract => v.retract,
    };
    limit * (1.0 + limits.safety.speed_tolerance)
}

/// Every phase's budget against the configured deadlines.
pub fn phase_budgets(limits: &Limits) -> [PhaseBudget; 5] {
    let stale = stale_interval(limits);
    let commands = 2.0 * limits.period();
    MotionMode::ALL.map(|mode| {
        let speed = tolerated_speed(limits, mode);
        let budget = limits.motion_budget.get(mode);
        PhaseBudget { mode, tolerated_speed: speed, budget, allowed_stale: budget / speed - commands, uncontrolled_motion: speed * (stale + commands) }
    })
}

/// The first phase whose budget the deadlines break, if any.
pub fn first_broken(limits: &Limits) -> Option<PhaseBudget> {
    phase_budgets(limits).into_iter().find(|b| !b.holds())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_deadlines_keep_every_phase_inside_its_budget() {
        let limits = Limits::builtin();
        for b in phase_budgets(&limits) {
            assert!(b.holds(), "{:?}: {:.2} um over {:.1} ms > {:.2} um", b.mode, b.uncontrolled_motion * 1e6, stale_interval(&limits) * 1e3, b.budget * 1e6);
            assert!(stale_interval(&limits) <= b.allowed_stale + 1e-12);
        }
        // The binding phase uses most of its budget: the deadlines are not arbitrary.
        let tightest = phase_budgets(&limits).into_iter().map(|b| b.uncontrolled_motion / b.budget).fold(0.0, f64::max);
        assert!(tightest > 0.9, "{tightest}");
    }

    #[test]
    fn a_deadline_past_the_budget_is_found() {
        let mut limits = Limits::builtin();
        limits.safety.heartbeat_timeout = 0.050;
        let broken = first_broken(&limits).expect("50 ms of heartbeat breaks the insertion budget");
        assert!(broken.uncontrolled_motion > broken.budget);
    }
}
