//! Latching, acknowledgement, the trip list, quantisation robustness and the real-time thread.

mod common;

use common::*;
use devices::kinematics::{MotorVector, A1, SLIDER};
use devices::{MotionMode, RobotState, RobotStatus};
use proptest::prelude::*;
use safety::{run_watchdog_thread, AcknowledgeError, CycleInput, RequirementId, WatchdogEvent, WatchdogInput};

#[test]
fn trip_is_latched_until_an_operator_acknowledges() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = ctx(MotionMode::Hold, true);
    ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c);
    let mut bad = base_motors();
    bad[A1] = f64::NAN;
    let state = ls.state(bad);
    wd.tick(ls.cycle, ls.time, &state, None, &c);
    ls.advance();
    assert!(wd.is_tripped());
    // The violation is gone, but the trip stays.
    for _ in 0..100 {
        let s = ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c);
        assert!(s.tripped);
        assert_eq!(s.latched.map(|t| t.requirement), Some(RequirementId::Plaus));
    }
    assert_eq!(wd.acknowledge("  "), Err(AcknowledgeError::NoOperator));
    assert!(wd.is_tripped());
    let ack = wd.acknowledge("Dr. Example").expect("acknowledged");
    assert_eq!(ack.operator, "Dr. Example");
    assert_eq!(ack.trip.requirement, RequirementId::Plaus);
    assert!(!wd.is_tripped());
    assert_eq!(wd.acknowledge("Dr. Example"), Err(AcknowledgeError::NotTripped));
    let s = ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c);
    assert!(!s.tripped && s.latched.is_none());
    assert_eq!(wd.acknowledgements().len(), 1);
    assert_eq!(wd.trips().len(), 1, "the history keeps the acknowledged trip");
}

#[test]
fn first_trip_wins_and_later_trips_are_listed_once() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = ctx(MotionMode::Hold, true);
    ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c);
    // Cycle 1: a 40 µm jump (SR-PLAUS, plausible_step 30 µm). Then the setpoint stays 50 µm
    // away (SR-TRACK after 20).
    let mut jumped = base_motors();
    jumped[SLIDER] += 40e-6;
    for _ in 0..40 {
        let state = ls.state(quantise(&jumped));
        let command = ls.command(base_motors() + MotorVector::new(0.0, 0.0, 0.0, 0.0, 100e-6), MotionMode::Hold);
        wd.tick(ls.cycle, ls.time, &state, Some(&command), &c);
        ls.advance();
    }
    let first = wd.latched_trip().expect("tripped");
    assert_eq!(first.requirement, RequirementId::Plaus);
    assert_eq!(first.cycle, 1);
    let listed: Vec<_> = wd.trips().iter().map(|t| t.requirement).collect();
    assert!(listed.contains(&RequirementId::Track), "{listed:?}");
    assert_eq!(listed.iter().filter(|r| **r == RequirementId::Track).count(), 1, "{listed:?}");
    assert_eq!(wd.last_status().latched.map(|t| t.requirement), Some(RequirementId::Plaus));
}

#[test]
fn persistent_violation_trips_again_after_acknowledgement() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = ctx(MotionMode::Free, true); // free motion inside the eye: always a violation
    assert!(ls.tick(&mut wd, base_motors(), MotionMode::Free, &c).tripped);
    wd.acknowledge("op").expect("ack");
    assert!(ls.tick(&mut wd, base_motors(), MotionMode::Free, &c).tripped);
    assert_eq!(wd.trips().len(), 2);
}

#[test]
fn raise_records_a_config_trip() {
    let mut wd = watchdog();
    let err = safety::validate_scenario(&limits(), &safety::ScenarioSafety { target_depth: 300e-6, retina_thickness: 250e-6, insertion_step: 20e-6 })
        .expect_err("bad");
    wd.raise(err.to_trip(0, 0.0));
    assert_eq!(wd.latched_trip().map(|t| t.requirement), Some(RequirementId::Config));
}

/// A stationary robot whose encoders flicker by quantisation: reading = round((x + n)/q)·q with
/// n ∈ [−q/2, q/2], so every reading is within one count of the truth.
fn noisy_stationary_trips(true_motors: MotorVector, noise: &[[f64; 5]], mode: MotionMode, in_eye: bool) -> Vec<RequirementId> {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = ctx(mode, in_eye);
    let q = quantum();
    for n in noise {
        let mut reading = true_motors;
        for i in 0..5 {
            reading[i] = ((true_motors[i] + n[i] * q) / q).round() * q;
        }
        let state = RobotState { seq: ls.seq + 1, time: ls.time, encoders: reading, status: RobotStatus::Ok, drive_travel: None };
        ls.seq += 1;
        let command = ls.command(true_motors, mode);
        wd.tick(ls.cycle, ls.time, &state, Some(&command), &c);
        ls.advance();
    }
    wd.trips().iter().map(|t| t.requirement).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn quantisation_noise_on_a_stationary_robot_never_trips_speed(
        offsets in prop::array::uniform5(-1e-3f64..1e-3),
        noise in prop::collection::vec(prop::array::uniform5(-0.5f64..0.5), 200..400),
        hold in any::<bool>(),
    ) {
        let motors = base_motors() + MotorVector::from(offsets);
        let mode = if hold { MotionMode::Hold } else { MotionMode::Rcm };
        let trips = noisy_stationary_trips(motors, &noise, mode, true);
        prop_assert!(!trips.contains(&RequirementId::Speed), "{:?}", trips);
        prop_assert!(!trips.contains(&RequirementId::Accel), "{:?}", trips);
        prop_assert!(trips.is_empty(), "{:?}", trips);
    }
}

#[test]
fn worst_case_alternating_counts_do_not_trip_speed() {
    // Every motor flips between two adjacent counts every cycle, in phase: the worst pattern.
    let noise: Vec<[f64; 5]> = (0..600).map(|i| if i % 2 == 0 { [0.49; 5] } else { [-0.49; 5] }).collect();
    let motors = base_motors() + MotorVector::repeat(0.5 * quantum());
    assert!(noisy_stationary_trips(motors, &noise, MotionMode::Hold, true).is_empty());
    // Flip every window: the finite difference sees the full two counts.
    let noise: Vec<[f64; 5]> = (0..600).map(|i| if (i / 20) % 2 == 0 { [0.49, -0.49, 0.49, -0.49, 0.49] } else { [-0.49, 0.49, -0.49, 0.49, -0.49] }).collect();
    assert!(noisy_stationary_trips(motors, &noise, MotionMode::Hold, true).is_empty());
}

#[test]
fn watchdog_runs_on_its_own_thread() {
    let (gate, handle) = safety::safety_gate(&limits(), &robot());
    drop(gate);
    let mut wd = watchdog();
    wd.attach_gate(handle.clone());
    let thread = run_watchdog_thread(wd, 64, 1024).expect("spawned");
    let c = ctx(MotionMode::Hold, true);
    let mut ls = Lockstep::new();
    for i in 0..50u64 {
        let mut encoders = quantise(&base_motors());
        if i == 30 {
            encoders[A1] = f64::NAN;
        }
        let state = ls.state(encoders);
        thread.send(WatchdogInput::Cycle(CycleInput { cycle: ls.cycle, time: ls.time, state, command: None, context: c })).expect("sent");
        ls.advance();
    }
    thread.send(WatchdogInput::Acknowledge { operator: "op".into() }).expect("sent");
    let wd = thread.stop().expect("joined");
    assert_eq!(wd.trips().len(), 1);
    assert_eq!(wd.trips()[0].cycle, 30);
    assert!(!wd.is_tripped(), "acknowledged on the thread");
    assert!(handle.heartbeat_count() >= 50);
    assert!(!handle.is_tripped());
}

#[test]
fn watchdog_thread_reports_trips_and_statuses() {
    let wd = watchdog();
    let thread = run_watchdog_thread(wd, 8, 256).expect("spawned");
    let c = ctx(MotionMode::Free, true);
    let mut ls = Lockstep::new();
    let state = ls.state(quantise(&base_motors()));
    thread.send(WatchdogInput::Cycle(CycleInput { cycle: 0, time: 0.0, state, command: None, context: c })).expect("sent");
    let mut saw_trip = false;
    let mut saw_status = false;
    while !(saw_trip && saw_status) {
        match thread.events().recv_timeout(std::time::Duration::from_secs(5)).expect("event") {
            WatchdogEvent::Trip(t) => saw_trip = t.requirement == RequirementId::Mode,
            WatchdogEvent::Status(s) => saw_status = s.tripped,
            WatchdogEvent::Acknowledged(_) => {}
        }
    }
    thread.stop().expect("joined");
}

#[test]
fn trips_round_trip_through_json_even_with_nan_measurements() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let mut bad = base_motors();
    bad[A1] = f64::NAN;
    let state = ls.state(bad);
    wd.tick(0, 0.0, &state, None, &ctx(MotionMode::Hold, true));
    let trip = wd.latched_trip().expect("trip").clone();
    assert!(trip.measured.is_nan());
    let json = serde_json::to_string(&trip).expect("serialises");
    assert!(json.contains("\"requirement\":\"SR-PLAUS\""), "{json}");
    let back: safety::Trip = serde_json::from_str(&json).expect("deserialises");
    assert!(back.measured.is_nan());
    assert_eq!(back.message, trip.message);
    let status = serde_json::to_string(wd.last_status()).expect("status serialises");
    assert!(status.contains("SR-PLAUS") || status.contains("latched"), "{status}");
}

/// On the wall clock the watchdog thread notices a control loop that stops feeding it, even one
/// that never runs again: SR-TIMING after the loop deadline, the gate latched. On simulated time
/// a cycle may take any wall time and nothing trips.
#[test]
fn a_silent_control_loop_trips_on_the_watchdog_thread_on_the_wall_clock() {
    for silence in [safety::Silence::WallClock, safety::Silence::Unwatched] {
        let (gate, handle) = safety::safety_gate(&limits(), &robot());
        drop(gate);
        let mut wd = watchdog();
        wd.attach_gate(handle.clone());
        let deadline = limits().safety.loop_deadline;
        let thread = safety::run_watchdog_thread_with(wd, 8, 256, || {}, silence).expect("spawned");
        let c = ctx(MotionMode::Hold, true);
        let mut ls = Lockstep::new();
        let state = ls.state(quantise(&base_motors()));
        thread.send(WatchdogInput::Cycle(CycleInput { cycle: 0, time: 0.0, state, command: None, context: c })).expect("sent");
        std::thread::sleep(std::time::Duration::from_secs_f64(4.0 * deadline));
        let wd = thread.stop().expect("joined");
        match silence {
            safety::Silence::WallClock => {
                let trip = wd.latched_trip().expect("a silent loop trips");
                assert_eq!(trip.requirement, RequirementId::Timing);
                assert!(trip.message.contains("no control cycle") && trip.measured >= deadline, "{trip:?}");
                assert!(handle.is_tripped(), "the gate holds");
            }
            safety::Silence::Unwatched => assert!(wd.trips().is_empty() && !handle.is_tripped(), "{:?}", wd.trips()),
        }
    }
}
