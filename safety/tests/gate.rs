//! The safety gate: holds in the same cycle on a trip, within 2 cycles of a stale heartbeat,
//! and never passes a setpoint change that breaks the mode rule or the per-cycle step clamp.

mod common;

use common::*;
use devices::kinematics::{MotorVector, A1, B2, SLIDER};
use devices::{MotionMode, MotorCommand};
use proptest::prelude::*;
use safety::{check_mode_change, safety_gate, GateDecision, HoldReason, RequirementId, SafetyContext};

fn command(seq: u64, time: f64, setpoint: MotorVector, mode: MotionMode) -> MotorCommand {
    MotorCommand { seq, time, setpoint, mode }
}

#[test]
fn gate_holds_until_the_watchdog_beats_then_passes_valid_commands() {
    let (mut gate, handle) = safety_gate(&limits(), &robot());
    let m = base_motors();
    handle.grant(MotionMode::Rcm, true);
    let d = gate.filter(command(1, 0.0, m, MotionMode::Rcm), 0.0, &m);
    assert_eq!(d.hold_reason(), Some(HoldReason::NoHeartbeat));
    assert_eq!(d.command().setpoint, m, "holds at the measured position before anything passed");
    assert_eq!(d.command().mode, MotionMode::Hold);
    handle.heartbeat(0.0);
    let mut next = m;
    next[A1] += 1e-6;
    let d = gate.filter(command(2, 0.001, next, MotionMode::Rcm), 0.001, &m);
    assert!(d.passed(), "{d:?}");
    assert_eq!(handle.hold_setpoint(), Some(next));
    assert_eq!(handle.rejections().0, 0);
}

#[test]
fn gate_holds_in_the_same_cycle_the_watchdog_trips() {
    let mut wd = watchdog();
    let (mut gate, handle) = safety_gate(&limits(), &robot());
    wd.attach_gate(handle.clone());
    handle.grant(MotionMode::Hold, true);
    let c = ctx(MotionMode::Hold, true);
    let mut ls = Lockstep::new();
    let m = base_motors();
    let mut last_sent: Option<MotorCommand> = None;
    for cycle in 0..20u64 {
        // Lockstep order: state → watchdog tick → controller → gate → robot.
        let mut encoders = quantise(&m);
        if cycle == 10 {
            encoders[SLIDER] = f64::NAN;
        }
        let state = ls.state(encoders);
        let status = wd.tick(ls.cycle, ls.time, &state, last_sent.as_ref(), &c);
        let decision = gate.filter(ls.command(m, MotionMode::Hold), ls.time, &m);
        if cycle < 10 {
            assert!(decision.passed(), "cycle {cycle}: {decision:?}");
        } else {
            assert!(status.tripped);
            assert_eq!(decision.hold_reason(), Some(HoldReason::Tripped { requirement: Some(RequirementId::Plaus) }), "cycle {cycle}");
        }
        last_sent = Some(*decision.command());
        ls.advance();
    }
    wd.acknowledge("op").expect("ack");
    assert!(!handle.is_tripped());
    let state = ls.state(quantise(&m));
    wd.tick(ls.cycle, ls.time, &state, last_sent.as_ref(), &c);
    assert!(gate.filter(ls.command(m, MotionMode::Hold), ls.time, &m).passed());
}

#[test]
fn gate_holds_within_two_cycles_of_a_stale_heartbeat() {
    let limits = limits();
    let timeout = limits.safety.heartbeat_timeout;
    let mut wd = watchdog();
    let (mut gate, handle) = safety_gate(&limits, &robot());
    wd.attach_gate(handle.clone());
    handle.grant(MotionMode::Rcm, true);
    let c = SafetyContext { rcm_point: Some(rcm_point()), ..ctx(MotionMode::Rcm, true) };
    let mut ls = Lockstep::new();
    let stop_after = 100u64;
    let mut first_hold = None;
    let mut last_beat = 0.0;
    for cycle in 0..200u64 {
        let motors = pivot_motors(ls.time, 0.2e-3, 2.0);
        if cycle <= stop_after {
            let state = ls.state(quantise(&motors));
            wd.tick(ls.cycle, ls.time, &state, None, &c);
            last_beat = ls.time;
        }
        let decision = gate.filter(ls.command(motors, MotionMode::Rcm), ls.time, &quantise(&motors));
        if !decision.passed() && first_hold.is_none() {
            first_hold = Some((ls.time, decision.hold_reason()));
        }
        if first_hold.is_some() {
            assert!(!decision.passed(), "stays held while the watchdog is dead");
        }
        ls.advance();
    }
    let (held_at, reason) = first_hold.expect("held");
    assert!(matches!(reason, Some(HoldReason::HeartbeatStale { .. })), "{reason:?}");
    // The heartbeat goes stale once older than the timeout; the gate holds within 2 cycles of that.
    let stale_at = last_beat + timeout;
    assert!(held_at > stale_at - 1e-12 && held_at <= stale_at + 2.0 * DT + 1e-12, "held at {held_at}, stale at {stale_at}");
}

#[test]
fn gate_rejections_reach_the_watchdog() {
    let mut wd = watchdog();
    let (mut gate, handle) = safety_gate(&limits(), &robot());
    wd.attach_gate(handle.clone());
    handle.grant(MotionMode::Insertion, true);
    let c = insertion_ctx(200e-6);
    wd.on_perception(&depth_result(1, 0.0, -100e-6, Some(350e-6)));
    let mut ls = Lockstep::new();
    let m = base_motors();
    let state = ls.state(quantise(&m));
    wd.tick(ls.cycle, ls.time, &state, None, &c);
    let mut bad = m;
    bad[B2] = f64::NAN;
    let d = gate.filter(ls.command(bad, MotionMode::Insertion), ls.time, &m);
    assert_eq!(d.hold_reason(), Some(HoldReason::NonFinite));
    assert_eq!(d.command().setpoint, m);
    ls.advance();
    let state = ls.state(quantise(&m));
    let s = wd.tick(ls.cycle, ls.time, &state, Some(d.command()), &c);
    assert_eq!(s.latched.map(|t| t.requirement), Some(RequirementId::Plaus));
    assert!(handle.is_tripped());
}

#[test]
fn gate_rejects_wrong_mode_steps_out_of_travel_and_free_in_eye() {
    let (mut gate, handle) = safety_gate(&limits(), &robot());
    handle.heartbeat(0.0);
    let m = base_motors();
    handle.grant(MotionMode::Insertion, true);
    assert!(matches!(gate.filter(command(1, 0.0, m, MotionMode::Rcm), 0.0, &m), GateDecision::Hold { reason: HoldReason::ModeMismatch { .. }, .. }));
    let mut moved = m;
    moved[A1] += 1e-7;
    assert!(matches!(gate.filter(command(2, 0.0, moved, MotionMode::Insertion), 0.0, &m).hold_reason(), Some(HoldReason::ModeViolation(_))));
    let mut spike = m;
    spike[SLIDER] += 1e-3;
    assert!(matches!(gate.filter(command(3, 0.0, spike, MotionMode::Insertion), 0.0, &m).hold_reason(), Some(HoldReason::StepTooLarge { motor: SLIDER, .. })));
    handle.grant(MotionMode::Free, true);
    assert!(matches!(
        gate.filter(command(4, 0.0, m, MotionMode::Free), 0.0, &m).hold_reason(),
        Some(HoldReason::ModeViolation(safety::ModeRuleViolation::FreeInEye))
    ));
    assert_eq!(handle.rejections(), (4, Some(RequirementId::Mode)));
    // Out of travel, on a fresh gate held at the edge of the travel.
    let (mut g, h) = safety_gate(&limits(), &robot());
    h.heartbeat(0.0);
    h.grant(MotionMode::Free, false);
    let mut near = m;
    near[A1] = robot().motors.travel_max - 1e-7;
    let mut beyond = near;
    beyond[A1] = robot().motors.travel_max + 1e-7;
    assert!(matches!(g.filter(command(1, 0.0, beyond, MotionMode::Free), 0.0, &near).hold_reason(), Some(HoldReason::OutOfTravel { motor: A1, .. })));
    assert!(g.filter(command(2, 0.0, near, MotionMode::Free), 0.0, &near).passed());
}

/// One generated command: a delta, a mode tag, and corruptions.
#[derive(Debug, Clone)]
struct Generated {
    delta: [f64; 5],
    mode: MotionMode,
    nan_motor: Option<usize>,
    spike: bool,
    grant: Option<(MotionMode, bool)>,
    stale_heartbeat: bool,
}

fn mode_strategy() -> impl Strategy<Value = MotionMode> {
    prop::sample::select(MotionMode::ALL.to_vec())
}

fn generated() -> impl Strategy<Value = Generated> {
    (
        prop::array::uniform5(-1.5e-5f64..1.5e-5),
        mode_strategy(),
        prop::option::weighted(0.05, 0usize..5),
        prop::bool::weighted(0.05),
        prop::option::weighted(0.05, (mode_strategy(), any::<bool>())),
        prop::bool::weighted(0.03),
        prop::array::uniform5(prop::bool::weighted(0.5)),
    )
        .prop_map(|(mut delta, mode, nan_motor, spike, grant, stale_heartbeat, zero)| {
            // Many commands leave some motors unchanged, so mode-conforming commands occur often.
            for i in 0..5 {
                if zero[i] {
                    delta[i] = 0.0;
                }
            }
            Generated { delta, mode, nan_motor, spike, grant, stale_heartbeat }
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn gate_never_passes_a_change_that_breaks_the_mode_rule_or_the_step_clamp(
        commands in prop::collection::vec(generated(), 1..120),
        start_mode in mode_strategy(),
        start_in_eye in any::<bool>(),
    ) {
        let limits = limits();
        let (mut gate, handle) = safety_gate(&limits, &robot());
        let max_step = robot().motors.max_speed * limits.period();
        let tolerance = limits.safety.mode_tolerance;
        let (mut granted, mut in_eye) = (start_mode, start_in_eye);
        handle.grant(granted, in_eye);
        let measured = base_motors();
        let mut previous_passed = measured;
        let mut setpoint = measured;
        let mut passes = 0;
        for (i, g) in commands.iter().enumerate() {
            let now = i as f64 * DT;
            if let Some((mode, eye)) = g.grant {
                granted = mode;
                in_eye = eye;
                handle.grant(granted, in_eye);
            }
            if !g.stale_heartbeat {
                handle.heartbeat(now);
            }
            let mut next = setpoint + MotorVector::from(g.delta);
            if g.spike {
                next[i % 5] += 5e-3;
            }
            if let Some(motor) = g.nan_motor {
                next[motor] = f64::NAN;
            }
            let decision = gate.filter(MotorCommand { seq: i as u64, time: now, setpoint: next, mode: g.mode }, now, &measured);
            match decision {
                GateDecision::Pass(c) => {
                    passes += 1;
                    prop_assert!(c.mode == granted || c.mode == MotionMode::Hold);
                    prop_assert!(c.setpoint.iter().all(|x| x.is_finite()));
                    for m in 0..5 {
                        prop_assert!((c.setpoint[m] - previous_passed[m]).abs() <= max_step * (1.0 + 1e-6), "step clamp");
                    }
                    prop_assert!(check_mode_change(c.mode, in_eye, &previous_passed, &c.setpoint, tolerance).is_ok(), "mode rule {:?}", c.mode);
                    prop_assert!(!(c.mode == MotionMode::Free && in_eye));
                    previous_passed = c.setpoint;
                    setpoint = c.setpoint;
                }
                GateDecision::Hold { command, .. } => {
                    prop_assert_eq!(command.setpoint, previous_passed, "hold at the last passed setpoint");
                    prop_assert_eq!(command.mode, MotionMode::Hold);
                }
            }
        }
        let _ = passes;
    }
}

#[test]
fn stalled_watchdog_latches_the_gate_until_acknowledged() {
    let mut wd = watchdog();
    let (mut gate, handle) = safety_gate(&limits(), &robot());
    wd.attach_gate(handle.clone());
    handle.grant(MotionMode::Hold, true);
    let c = ctx(MotionMode::Hold, true);
    let mut ls = Lockstep::new();
    let m = base_motors();
    let mut held = 0;
    // The watchdog misses three cycles more than its heartbeat timeout (a stall), then resumes.
    let timeout_cycles = (limits().safety.heartbeat_timeout / limits().period()).round() as u64;
    let stall = 10..10 + timeout_cycles + 3;
    for cycle in 0..stall.end + 15 {
        if !stall.contains(&cycle) {
            let state = ls.state(quantise(&m));
            wd.tick(ls.cycle, ls.time, &state, None, &c);
        }
        let d = gate.filter(ls.command(m, MotionMode::Hold), ls.time, &m);
        if cycle > stall.start + timeout_cycles {
            assert!(!d.passed(), "cycle {cycle}: latched after the stall");
            held += 1;
        }
        ls.advance();
    }
    assert!(held > 0);
    let trip = wd.latched_trip().expect("the watchdog records its own stall");
    assert_eq!(trip.requirement, RequirementId::Timing, "{trip}");
    wd.acknowledge("op").expect("ack");
    let state = ls.state(quantise(&m));
    wd.tick(ls.cycle, ls.time, &state, None, &c);
    assert!(gate.filter(ls.command(m, MotionMode::Hold), ls.time, &m).passed());
}

#[test]
fn one_command_tagged_with_the_previous_grant_is_held_without_a_rejection() {
    let (mut gate, handle) = safety_gate(&limits(), &robot());
    handle.heartbeat(0.0);
    handle.grant(MotionMode::Rcm, true);
    let m = base_motors();
    assert!(gate.filter(command(1, 0.0, m, MotionMode::Rcm), 0.0, &m).passed());
    handle.grant(MotionMode::Insertion, true);
    let d = gate.filter(command(2, 0.0, m, MotionMode::Rcm), 0.0, &m);
    assert!(matches!(d.hold_reason(), Some(HoldReason::ModeMismatch { .. })));
    assert_eq!(handle.rejections().0, 0, "grant race is not a rejection");
    let d = gate.filter(command(3, 0.0, m, MotionMode::Rcm), 0.0, &m);
    assert!(!d.passed());
    assert_eq!(handle.rejections().0, 1, "a controller stuck in the old mode is");
}

#[test]
fn after_an_acknowledged_trip_the_gate_restarts_from_the_measured_position() {
    let mut wd = watchdog();
    let (mut gate, handle) = safety_gate(&limits(), &robot());
    wd.attach_gate(handle.clone());
    handle.grant(MotionMode::Rcm, true);
    let c = ctx(MotionMode::Rcm, true);
    let mut ls = Lockstep::new();
    let m = base_motors();
    let state = ls.state(quantise(&m));
    wd.tick(ls.cycle, ls.time, &state, None, &c);
    assert!(gate.filter(ls.command(m, MotionMode::Rcm), ls.time, &m).passed());
    ls.advance();
    // Something trips while the robot drifts 1 mm away from the held setpoint.
    handle.trip(RequirementId::Track);
    let mut drifted = m;
    drifted[A1] += 1e-3;
    assert!(!gate.filter(ls.command(drifted, MotionMode::Rcm), ls.time, &drifted).passed());
    wd.raise(safety::Trip { requirement: RequirementId::Track, cycle: 1, time: ls.time, measured: 1e-3, limit: 50e-6, message: "test".into() });
    wd.acknowledge("op").expect("ack");
    // A command at the measured position passes: the reference is where the robot is.
    let d = gate.filter(ls.command(drifted, MotionMode::Rcm), ls.time, &drifted);
    assert!(d.passed(), "{d:?}");
}

/// The motion budget of `specs/limits.toml` on the simulated robot: commands at each phase's
/// tolerated speed (its limit plus `speed_tolerance`), then the watchdog stops beating; the
/// gate holds on the stale heartbeat and the slider's true travel past the last setpoint the
/// live watchdog saw, over the next 1.2 s, stays within the phase's budget.
#[test]
fn a_stalled_watchdog_leaves_every_phase_inside_its_motion_budget() {
    let limits = limits();
    let period = limits.period();
    for mode in [MotionMode::Free, MotionMode::Rcm, MotionMode::Insertion, MotionMode::Retract] {
        let speed = safety::budget::tolerated_speed(&limits, mode);
        let budget = limits.motion_budget.get(mode);
        let direction = if mode == MotionMode::Retract { -1.0 } else { 1.0 };
        let start = base_motors();
        let mut sim = devices::SimRobot::at(robot(), start, 1);
        let (mut gate, handle) = safety_gate(&limits, &robot());
        handle.grant(mode, mode != MotionMode::Free);
        let mut setpoint = start;
        let mut seen_by_watchdog = start[SLIDER];
        let mut held = None;
        let mut travel: f64 = 0.0;
        let stall_cycle = 300u64;
        for cycle in 0..1500u64 {
            let time = cycle as f64 * period;
            let state = sim.sample_state();
            if cycle < stall_cycle {
                handle.heartbeat(time);
                seen_by_watchdog = sim.setpoint()[SLIDER];
            }
            setpoint[SLIDER] += direction * speed * period;
            let decision = gate.filter(command(cycle, time, setpoint, mode), time, &state.encoders);
            if !decision.passed() && held.is_none() {
                held = Some((time, decision.hold_reason()));
            }
            setpoint = decision.command().setpoint;
            sim.apply_command(decision.command()).expect("finite command");
            sim.advance(period);
            if cycle >= stall_cycle {
                travel = travel.max((sim.true_positions()[SLIDER] - seen_by_watchdog).abs());
            }
        }
        let (held_at, reason) = held.expect("the gate holds");
        assert!(matches!(reason, Some(HoldReason::HeartbeatStale { .. })), "{mode:?}: {reason:?}");
        println!(
            "{mode:?}: {:.2} um unsupervised (budget {:.2} um), held {:.1} ms after the last beat",
            travel * 1e6,
            budget * 1e6,
            (held_at - (stall_cycle - 1) as f64 * period) * 1e3
        );
        assert!(travel <= budget, "{mode:?}: {:.2} um unsupervised > budget {:.2} um", travel * 1e6, budget * 1e6);
        // Not vacuous: most of the budget is used at the tolerated speed.
        assert!(travel > 0.5 * speed * limits.safety.heartbeat_timeout, "{mode:?}: {:.2} um", travel * 1e6);
    }
}

/// A command after a stall of the loop may step over the time that really passed, one
/// `max_step` per period, never more than the loop deadline's worth; on time, one period's.
#[test]
fn a_late_command_may_step_for_the_periods_that_passed_up_to_the_loop_deadline() {
    let limits = limits();
    let (mut gate, handle) = safety_gate(&limits, &robot());
    let period = limits.period();
    let max_step = gate.max_step();
    let deadline_periods = (limits.safety.loop_deadline / period).floor();
    handle.grant(MotionMode::Free, false);
    let mut setpoint = base_motors();
    let mut now = 0.0;
    handle.heartbeat(now);
    assert!(gate.filter(command(1, now, setpoint, MotionMode::Free), now, &setpoint).passed());
    let mut step = |gate: &mut safety::SafetyGate, periods: f64, distance: f64, seq: u64| {
        now += periods * period;
        handle.heartbeat(now);
        let mut next = setpoint;
        next[A1] += distance;
        let decision = gate.filter(command(seq, now, next, MotionMode::Free), now, &setpoint);
        if decision.passed() {
            setpoint = next;
        }
        decision
    };
    assert!(step(&mut gate, 1.0, 0.99 * max_step, 2).passed());
    assert!(matches!(step(&mut gate, 1.0, 1.5 * max_step, 3).hold_reason(), Some(HoldReason::StepTooLarge { .. })));
    assert!(step(&mut gate, 5.0, 4.9 * max_step, 4).passed(), "five periods late: five steps");
    assert!(matches!(step(&mut gate, 5.0, 5.1 * max_step, 5).hold_reason(), Some(HoldReason::StepTooLarge { .. })));
    assert!(
        matches!(step(&mut gate, 10.0 * deadline_periods, (deadline_periods + 0.5) * max_step, 6).hold_reason(), Some(HoldReason::StepTooLarge { .. })),
        "no more than the loop deadline's worth however late"
    );
}
