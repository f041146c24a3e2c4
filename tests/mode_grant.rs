//! The supervisor is authoritative in every build: a motion mode its state does not permit is
//! refused with an error, the robot is held instead and SR-MODE trips; trips name the phase the
//! supervisor is in.

use devices::MotionMode;
use subretinal::control_core::engine::{ModeRefused, NullSink};
use subretinal::control_core::procedure::{prepare, RunConfig, RunMode};
use subretinal::control_core::supervisor::{Event, Phase};

fn config() -> RunConfig {
    let (scenario, _) = subretinal::scenario::Scenario::builtin("nominal").expect("built in");
    RunConfig {
        scenario_path: "specs/scenarios/nominal.toml".into(),
        scenario,
        robot: devices::RobotParams::builtin(),
        limits: safety::Limits::builtin(),
        eye: devices::EyeParams::builtin(),
        seed: 1,
        faults: Vec::new(),
    }
}

#[test]
fn a_mode_the_supervisor_does_not_permit_is_refused_held_and_tripped() {
    let sink = NullSink;
    let (mut engine, _, _) = prepare(&config(), &sink, RunMode::LOCKSTEP).expect("prepares");
    engine.start();
    let state = engine.state().name();
    assert_eq!(engine.safety_context().phase, state, "the safety context names the supervisor's state");
    assert!(engine.set_mode(MotionMode::Free).is_ok(), "free motion is permitted in {state}");
    assert_eq!(engine.safety_context().granted_mode, MotionMode::Free);
    let refused = engine.set_mode(MotionMode::Insertion).expect_err("insertion is not permitted before the approval");
    assert_eq!(refused, ModeRefused { mode: MotionMode::Insertion, state });
    assert_eq!(engine.safety_context().granted_mode, MotionMode::Hold, "refused: the robot is held");
    let trip = engine.trips.first().expect("SR-MODE tripped");
    assert_eq!(trip.requirement.as_str(), "SR-MODE");
    assert!(trip.message.contains("Insertion") && trip.message.contains(state), "{}", trip.message);
}

#[test]
fn the_safety_context_follows_every_transition() {
    let sink = NullSink;
    let (mut engine, _, _) = prepare(&config(), &sink, RunMode::LOCKSTEP).expect("prepares");
    engine.start();
    let mut seen = vec![engine.safety_context().phase];
    assert_eq!(engine.safety_context().phase, engine.state().name());
    engine.dispatch(Event::PhaseDone(Phase::Approach), "test");
    engine.dispatch(Event::RcmRegistered, "test");
    for event in [Event::PhaseDone(Phase::TrocarRegistration), Event::AbortRequested] {
        let before = engine.state();
        engine.dispatch(event, "test");
        assert_ne!(engine.state(), before, "{event:?} changed nothing");
        assert_eq!(engine.safety_context().phase, engine.state().name(), "after {event:?}");
        seen.push(engine.safety_context().phase);
    }
    println!("phases: {seen:?}");
}
