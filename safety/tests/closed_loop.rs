//! The watchdog and gate in the loop with the simulated piezo robot (10 kHz PID, stick-slip,
//! motor gain mismatch, encoder quantisation): quiet on a nominal pivot, and each robot fault of
//! SPEC §9 is detected by its requirement and held by the gate.

mod common;

use common::*;
use devices::kinematics::{MotorVector, A1, A2, B1, SLIDER};

use devices::{MotionMode, MotorCommand, RobotFaults, SimRobot};
use safety::{safety_gate, RequirementId, SafetyContext};

struct Outcome {
    trips: Vec<safety::Trip>,
    /// Cycles from the fault to the first trip.
    latency: Option<u64>,
    /// Every command sent after the trip was a hold at the same setpoint.
    held_after_trip: bool,
    peak_d_rcm: f64,
}

/// Run `cycles` of a pivot about the RCM; apply `fault` from `fault_cycle` on.
fn closed_loop(cycles: u64, fault_cycle: u64, fault: impl Fn(&mut RobotFaults)) -> Outcome {
    let limits = limits();
    let dt = limits.period();
    let mut sim = SimRobot::at(robot(), pivot_motors(0.0, 0.2e-3, 2.0), 7);
    let mut wd = watchdog();
    let (mut gate, handle) = safety_gate(&limits, &robot());
    wd.attach_gate(handle.clone());
    let c = SafetyContext { rcm_point: Some(rcm_point()), ..ctx(MotionMode::Rcm, true) };
    handle.grant(c.granted_mode, c.in_eye);
    let mut last_sent: Option<MotorCommand> = None;
    let mut trip_cycle = None;
    let mut held_after_trip = true;
    let mut hold_setpoint: Option<MotorVector> = None;
    let mut peak_d_rcm = 0.0f64;
    for cycle in 0..cycles {
        if cycle == fault_cycle {
            fault(&mut sim.faults);
        }
        let state = sim.sample_state();
        let t = state.time;
        let status = wd.tick(cycle, t, &state, last_sent.as_ref(), &c);
        peak_d_rcm = peak_d_rcm.max(status.d_rcm.unwrap_or(0.0));
        if status.tripped && trip_cycle.is_none() {
            trip_cycle = Some(cycle);
        }
        let command = MotorCommand { seq: cycle + 1, time: t, setpoint: pivot_motors(t + dt, 0.2e-3, 2.0), mode: MotionMode::Rcm };
        let decision = gate.filter(command, t, &state.encoders);
        if trip_cycle.is_some() {
            let sent = decision.command().setpoint;
            held_after_trip &= !decision.passed() && hold_setpoint.is_none_or(|h| h == sent);
            hold_setpoint = Some(sent);
        }
        sim.apply_command(decision.command()).expect("finite setpoint");
        sim.advance(dt);
        last_sent = Some(*decision.command());
    }
    Outcome { trips: wd.trips().to_vec(), latency: trip_cycle.map(|c| c.saturating_sub(fault_cycle)), held_after_trip, peak_d_rcm }
}

fn first(outcome: &Outcome) -> RequirementId {
    outcome.trips.first().map(|t| t.requirement).expect("a trip")
}

#[test]
fn closed_loop_nominal_pivot_on_the_simulated_robot_never_trips() {
    let outcome = closed_loop(3000, u64::MAX, |_| {});
    assert!(outcome.trips.is_empty(), "{:?}", outcome.trips);
    assert!(outcome.peak_d_rcm < 50e-6, "d_rcm {}", outcome.peak_d_rcm);
}

#[test]
fn closed_loop_encoder_dropout_trips_plaus_in_the_same_cycle() {
    let outcome = closed_loop(1500, 1000, |f| f.encoder_dropout[B1] = true);
    assert_eq!(first(&outcome), RequirementId::Plaus);
    assert_eq!(outcome.latency, Some(0));
    assert!(outcome.held_after_trip);
}

#[test]
fn closed_loop_encoder_bias_step_trips_plaus_in_the_same_cycle() {
    let outcome = closed_loop(1500, 1000, |f| f.encoder_bias[A2] = 40e-6);
    assert_eq!(first(&outcome), RequirementId::Plaus);
    assert_eq!(outcome.latency, Some(0));
    assert!(outcome.held_after_trip);
}

#[test]
fn closed_loop_frozen_encoder_trips_plaus() {
    // The slider is not part of the pivot; freeze a motor that moves.
    let outcome = closed_loop(2500, 1000, |f| f.encoder_freeze[A1] = true);
    assert_eq!(first(&outcome), RequirementId::Plaus, "{:?}", outcome.trips);
    assert!(outcome.latency.expect("detected") < 1000, "{:?}", outcome.latency);
    assert!(outcome.held_after_trip);
}

#[test]
fn closed_loop_motor_stall_trips_within_30_cycles() {
    // The stalled motor stops abruptly while the others move on: the tip jerks (SR-ACCEL,
    // SR-SPEED) before the reading looks frozen (SR-PLAUS) or the lag reaches SR-TRACK.
    let outcome = closed_loop(2500, 1000, |f| f.motor_stall[A2] = true);
    assert!(matches!(first(&outcome), RequirementId::Plaus | RequirementId::Track | RequirementId::Accel | RequirementId::Speed), "{:?}", outcome.trips);
    assert!(outcome.latency.expect("detected") <= 30, "{:?}", outcome.latency);
    assert!(outcome.held_after_trip);
}

#[test]
fn closed_loop_motor_runaway_trips_within_30_cycles() {
    let outcome = closed_loop(1500, 1000, |f| f.motor_runaway[B1] = 5e-3);
    assert!(matches!(first(&outcome), RequirementId::Speed | RequirementId::Track | RequirementId::Accel | RequirementId::Rcm), "{:?}", outcome.trips);
    assert!(outcome.latency.expect("detected") <= 30, "{:?}", outcome.latency);
    assert!(outcome.held_after_trip);
}

#[test]
fn closed_loop_motor_sign_flip_trips() {
    let outcome = closed_loop(1500, 1000, |f| f.motor_sign_flip[A1] = true);
    assert!(!outcome.trips.is_empty());
    assert!(outcome.latency.expect("detected") <= 50, "{:?} {:?}", outcome.latency, outcome.trips);
    assert!(outcome.held_after_trip);
}

#[test]
fn closed_loop_frozen_slider_encoder_trips_plaus() {
    // The pivot moves the slider too (the tip-to-RCM distance changes).
    let outcome = closed_loop(1500, 500, |f| f.encoder_freeze[SLIDER] = true);
    assert_eq!(first(&outcome), RequirementId::Plaus, "{:?}", outcome.trips);
    assert!(outcome.held_after_trip);
}

/// Insertion on the simulated robot: 20 µm slider steps at the insertion speed limit, a depth
/// estimate (from the true slider) after each step, to the target; then hold.
fn closed_loop_insertion(speed: f64) -> (Vec<safety::Trip>, f64) {
    let limits = limits();
    let dt = limits.period();
    let start = base_motors();
    let s0 = start[SLIDER];
    let mut sim = SimRobot::at(robot(), start, 11);
    let mut wd = watchdog();
    let (mut gate, handle) = safety_gate(&limits, &robot());
    wd.attach_gate(handle.clone());
    let target = 200e-6;
    let insertion = insertion_ctx(target);
    let hold = SafetyContext { granted_mode: MotionMode::Hold, ..insertion };
    let depth0 = -60e-6;
    let true_depth = |s: f64| depth0 + (s - s0);
    let mut setpoint = start;
    let mut last_sent: Option<MotorCommand> = None;
    let mut goal = s0;
    let mut dwell_until = 0.3;
    let mut volume = 0;
    let mut peak_predicted = f64::NEG_INFINITY;
    let mut c = insertion;
    for cycle in 0..12_000u64 {
        let state = sim.sample_state();
        let t = state.time;
        let status = wd.tick(cycle, t, &state, last_sent.as_ref(), &c);
        peak_predicted = peak_predicted.max(status.predicted_depth.unwrap_or(f64::NEG_INFINITY));
        if status.tripped {
            break;
        }
        // Planner: at the end of a dwell take a volume, then plan the next step (or stop).
        if t >= dwell_until && (setpoint[SLIDER] - goal).abs() < 1e-12 && c.granted_mode == MotionMode::Insertion {
            volume += 1;
            let measured = true_depth(sim.true_positions()[SLIDER]);
            wd.on_perception(&depth_result(volume, t, measured, Some(250e-6 - measured)));
            if measured >= target - 5e-6 {
                c = hold;
                handle.grant(MotionMode::Hold, true);
            } else {
                goal = s0 + (goal - s0) + (target - measured).min(20e-6);
            }
        }
        if c.granted_mode == MotionMode::Insertion {
            let next = (setpoint[SLIDER] + speed * dt).min(goal);
            if next >= goal && setpoint[SLIDER] < goal {
                dwell_until = t + 0.3;
            }
            setpoint[SLIDER] = next;
        }
        handle.grant(c.granted_mode, true);
        let decision = gate.filter(MotorCommand { seq: cycle + 1, time: t, setpoint, mode: c.granted_mode }, t, &state.encoders);
        sim.apply_command(decision.command()).expect("finite");
        sim.advance(dt);
        last_sent = Some(*decision.command());
    }
    (wd.trips().to_vec(), peak_predicted)
}

#[test]
fn closed_loop_nominal_insertion_at_the_slider_limit_never_trips() {
    let speed = limits().speed.slider_insertion;
    let (trips, peak) = closed_loop_insertion(speed);
    assert!(trips.is_empty(), "{trips:?}");
    assert!(peak <= 210e-6 && peak > 190e-6, "peak predicted depth {peak}");
}
