//! The control cycle allocates nothing (SPEC §4) over a whole run of the image pipeline with an
//! injected fault: every `Engine::step` of the procedure, its abort and its retraction, counted by
//! the per-thread counting allocator installed here. What the phases compute between cycles (the
//! hand-eye solve, the approval question) is not counted.

mod common;

use subretinal::alloc_count::{thread_allocations, CountingAllocator};
use subretinal::control_core::procedure::{run_procedure, Outcome};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

/// The `perception.depth_bias` fault half a second into the insertion: the biased estimates
/// disagree with the kinematics, a safety monitor trips and the run aborts and retracts — the
/// fault's activation, the trip, its transition and every estimate all inside cycles.
#[test]
fn faulted_image_run_allocates_nothing_in_its_control_cycles() {
    let config = common::builtin_config("nominal_image", 3, &["perception.depth_bias@phase=insertion+0.5"]);
    let sink = subretinal::control_core::engine::NullSink;
    let before = thread_allocations();
    let outcome = run_procedure(&config, &sink, &mut |_| true, &mut |_| false).expect("run");
    // The counter counts: setting up the run and the phases between cycles allocate.
    assert!(thread_allocations() - before > 1000, "the counting allocator counted nothing");
    let (summary, engine) = (&outcome.summary, &outcome.engine);
    let insertion = summary.phases.iter().find(|p| p.name == "insertion").unwrap_or_else(|| panic!("no insertion: {:?}", summary.phases));
    assert!(
        engine.faults.fired.len() == 1 && engine.faults.fired[0].1 >= insertion.start_s + 0.5 && engine.faults.fired[0].1 <= insertion.end_s,
        "the fault did not fire in the insertion: {:?} (insertion {insertion:?})",
        engine.faults.fired
    );
    assert!(!summary.trips.is_empty() && summary.outcome == Outcome::Aborted, "the fault tripped nothing: {summary:?}");
    assert!(engine.perception.estimates_released > 20, "only {} estimates released", engine.perception.estimates_released);
    assert_eq!(summary.cycles, engine.cycle);
    assert_eq!(
        engine.cycle_allocations, 0,
        "{} allocations in {} control cycles; the first in cycle {:?}",
        engine.cycle_allocations, summary.cycles, engine.first_allocating_cycle
    );
    assert_eq!(summary.control_cycle_allocations, 0);
}

/// The engine clones each released estimate for the recording and keeps the last usable one: a
/// rejection's text is shared, so the clone of any rejected result allocates nothing.
#[test]
fn cloning_a_rejected_estimate_allocates_nothing() {
    use perception::{EstimatorKind, PerceptionResult, Rejection};
    let reasons = [
        Rejection::NoAcquisition("OCT: no scene for scan 7".into()),
        Rejection::EstimatorUnavailable("image estimator: unknown needle".into()),
        Rejection::NoCalibrationFeature { needle: "30g".into() },
        Rejection::TooNoisy,
    ];
    for reason in reasons {
        let result = PerceptionResult::rejected(7, 1.0, 1.03, reason, EstimatorKind::Image);
        let before = thread_allocations();
        let copy = result.clone();
        let allocations = thread_allocations() - before;
        assert_eq!(allocations, 0, "cloning {:?} allocated {allocations} times", result.rejected);
        assert_eq!(copy, result);
    }
}
