//! Exhaustive model check of the supervisor (SPEC §7): every state reachable by event sequences
//! up to a bounded length is explored, with a ghost flag for "a trip happened and has not been
//! acknowledged". Checked: insertion is entered only with the RCM registered, the calibration
//! valid and the watchdog armed; from every state a safe state is reachable; after a safety trip
//! no forward-motion state is entered until an operator acknowledgement.

use statig::blocking::IntoStateMachineExt;
use std::collections::{HashMap, HashSet, VecDeque};
use subretinal::control_core::supervisor::{Event, Phase, State, Supervisor};

fn events() -> Vec<Event> {
    let mut e = vec![
        Event::Start,
        Event::Timeout,
        Event::SafetyTrip { motion_allowed: true },
        Event::SafetyTrip { motion_allowed: false },
        Event::AbortRequested,
        Event::RcmRegistered,
        Event::CalibrationAccepted,
        Event::CalibrationRejected,
        Event::WatchdogArmed,
        Event::OperatorApprove,
        Event::OperatorReject,
        Event::OperatorAcknowledge,
        Event::NeedleInTissue(true),
        Event::NeedleInTissue(false),
        Event::AbortHoldElapsed,
        Event::AbortRetractDone,
    ];
    for p in [Phase::Approach, Phase::TrocarRegistration, Phase::Rcm, Phase::Calibration, Phase::Insertion, Phase::Hold, Phase::Retract] {
        e.push(Event::PhaseDone(p));
    }
    e
}

/// A node: the machine's state, its storage, and the ghost "trip pending acknowledgement".
type Node = (State, Supervisor, bool);

fn replay(path: &[Event]) -> Node {
    let mut sm = Supervisor::default().state_machine();
    let mut ghost = false;
    for e in path {
        sm.handle(e);
        match e {
            Event::SafetyTrip { .. } => ghost = true,
            Event::OperatorAcknowledge => ghost = false,
            _ => {}
        }
    }
    (*sm.state(), (*sm).clone(), ghost)
}

#[test]
fn supervisor_model_check() {
    let events = events();
    let max_depth = 14;
    let mut seen: HashMap<Node, Vec<Event>> = HashMap::new();
    let mut queue = VecDeque::new();
    let root = replay(&[]);
    seen.insert(root.clone(), Vec::new());
    queue.push_back(root);
    let mut edges: HashMap<Node, HashSet<Node>> = HashMap::new();
    let mut transitions = 0u64;
    while let Some(node) = queue.pop_front() {
        let path = seen[&node].clone();
        if path.len() >= max_depth {
            continue;
        }
        for e in &events {
            let mut next_path = path.clone();
            next_path.push(*e);
            let next = replay(&next_path);
            transitions += 1;
            let (state, storage, ghost) = &next;
            // Property 1: insertion only with registration, calibration and armed watchdog.
            if *state == (State::Insertion {}) && node.0 != (State::Insertion {}) {
                assert!(
                    storage.rcm_registered && storage.calibration_valid && storage.watchdog_armed,
                    "insertion entered without its proofs via {next_path:?}"
                );
            }
            // Property 3: no forward motion while a trip awaits acknowledgement.
            if *ghost {
                assert!(!state.is_forward_motion(), "forward-motion state {state:?} after an unacknowledged trip via {next_path:?}");
            }
            edges.entry(node.clone()).or_default().insert(next.clone());
            if !seen.contains_key(&next) {
                seen.insert(next.clone(), next_path);
                queue.push_back(next);
            }
        }
    }
    // Property 2: from every explored node a safe state is reachable.
    for node in seen.keys() {
        let mut stack = vec![node.clone()];
        let mut visited = HashSet::new();
        let mut safe = false;
        while let Some(n) = stack.pop() {
            if n.0.is_safe() {
                safe = true;
                break;
            }
            if visited.insert(n.clone()) {
                if let Some(next) = edges.get(&n) {
                    stack.extend(next.iter().cloned());
                }
            }
        }
        // Nodes at the depth bound were not expanded; their state kinds were expanded elsewhere.
        let expanded = edges.contains_key(node);
        assert!(safe || !expanded, "no safe state reachable from {node:?}");
    }
    let insertion_reached = seen.keys().any(|n| n.0 == (State::Insertion {}));
    let done_reached = seen.keys().any(|n| n.0 == (State::Done {}));
    println!("supervisor model check: {} distinct states explored, {transitions} transitions, event sequences up to length {max_depth}; insertion reachable: {insertion_reached}, done reachable: {done_reached}", seen.len());
    assert!(insertion_reached && done_reached, "the search must reach the interesting states");
}
