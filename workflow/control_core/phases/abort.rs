//! The abort path (SPEC §7): it runs from whichever phase was interrupted, so it needs no proof;
//! what it moves by is the slider position the insertion started from, if it started.

use super::*;

/// The question the operator answers to release a latched trip.
pub fn acknowledge_question(engine: &Engine) -> String {
    format!("Safety trip latched ({}). Acknowledge and retract?", engine.trips.first().map(|t| t.message.as_str()).unwrap_or("?"))
}

/// Abort handling (SPEC §7): hold first; retract the slider when the needle is in tissue and the
/// fault permits motion; otherwise stay in hold (e-stop) until an operator acknowledges.
/// `acknowledge` is asked once in e-stop (interactive runs); the simulator does not acknowledge.
pub fn handle_abort(engine: &mut Engine, slider_at_entry: Option<f64>, acknowledge: &mut dyn FnMut(&Engine) -> bool) {
    let _phase = engine.enter_phase("abort");
    let tuning = engine.tuning().abort;
    engine.hold();
    let hold_until = engine.time + tuning.hold;
    while engine.time < hold_until {
        engine.step(&ControlInput::default());
    }
    engine.dispatch(Event::AbortHoldElapsed, "abort hold elapsed");
    for _ in 0..2 {
        if engine.state() == (State::AbortRetract {}) {
            engine.gate_handle.permit_abort_retract(true);
            // A refused retract leaves the robot held (and SR-MODE tripped): no retraction.
            let retract_granted = engine.set_mode(MotionMode::Retract).is_ok();
            let goal = slider_at_entry.unwrap_or(engine.controller.reference()[SLIDER]) - tuning.retract_beyond_entry;
            let goal = goal.max(engine.geometry.motor_min[SLIDER]);
            let slider = engine.slider_limits(engine.limits.speed.retract);
            let arrival = engine.tuning().planner.slider_arrival;
            let deadline = engine.time + engine.scenario.timeouts.retract_s;
            while retract_granted && engine.state() == (State::AbortRetract {}) && engine.time < deadline {
                let remaining = goal - engine.controller.reference()[SLIDER];
                if remaining > -arrival {
                    break;
                }
                engine.step(&ControlInput { m: [0.0; 5], slider_speed: slider.translation_speed_towards(remaining) });
            }
            engine.hold();
            engine.gate_handle.permit_abort_retract(false);
            for _ in 0..tuning.settle_cycles {
                engine.step(&ControlInput::default());
            }
            engine.dispatch(Event::AbortRetractDone, "abort retraction done");
        }
        let acknowledged = engine.state() == (State::Estop {})
            && if engine.operator.answers {
                let timeout = engine.scenario.timeouts.approval_s;
                let question = format!("{} [ack within {timeout:.0} s]", acknowledge_question(engine));
                engine.wait_for_operator(&[OperatorCommand::Acknowledge], timeout, question).is_some()
            } else {
                acknowledge(engine)
            };
        if acknowledged {
            engine.acknowledge("operator");
            continue;
        }
        break;
    }
    // Leave the robot held for a moment so the recording shows the safe state.
    engine.hold();
    for _ in 0..tuning.final_hold_cycles {
        engine.step(&ControlInput::default());
    }
}
