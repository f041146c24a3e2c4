//! `Watchdog::tick` must not allocate in the steady state (no trips): a counting global
//! allocator watches a nominal pivot with perception results arriving.

mod common;

use common::*;
use devices::MotionMode;
use safety::SafetyContext;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = COUNT.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = COUNT.try_with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

fn allocations() -> u64 {
    COUNT.with(|c| c.get())
}

#[test]
fn tick_does_not_allocate_in_the_steady_state() {
    let mut wd = watchdog();
    let (gate, handle) = safety::safety_gate(&limits(), &robot());
    wd.attach_gate(handle);
    let c = SafetyContext { rcm_point: Some(rcm_point()), hand_eye: Some(hand_eye()), ..ctx(MotionMode::Rcm, true) };
    let mut ls = Lockstep::new();
    // Warm up: fill the rings.
    for _ in 0..500 {
        ls.tick(&mut wd, pivot_motors(ls.time, 0.2e-3, 2.0), MotionMode::Rcm, &c);
    }
    let mut ticks_allocations = 0;
    for i in 0..3000u64 {
        if i % 500 == 0 {
            // Perception arrives outside tick (queueing it may allocate); its processing in tick must not.
            wd.on_perception(&depth_result(i, ls.time - 0.1, -800e-6, None));
        }
        let motors = pivot_motors(ls.time, 0.2e-3, 2.0);
        let state = ls.state(quantise(&motors));
        let command = ls.command(motors, MotionMode::Rcm);
        let before = allocations();
        let status = wd.tick(ls.cycle, ls.time, &state, Some(&command), &c);
        ticks_allocations += allocations() - before;
        assert!(!status.tripped, "{:?}", wd.latched_trip());
        ls.advance();
    }
    drop(gate);
    assert_eq!(ticks_allocations, 0);
}

/// A trip and the violations that go on after it (free motion granted inside the eye, every
/// tick): the messages are written inline, so tripping and staying tripped allocate nothing.
#[test]
fn tick_does_not_allocate_when_it_trips_and_the_violation_persists() {
    let mut wd = watchdog();
    let (gate, handle) = safety::safety_gate(&limits(), &robot());
    wd.attach_gate(handle);
    let c = SafetyContext { rcm_point: Some(rcm_point()), ..ctx(MotionMode::Free, true) };
    let mut ls = Lockstep::new();
    let motors = pivot_motors(0.0, 0.0, 2.0);
    let encoders = quantise(&motors);
    let (mut tripped, mut ticks_allocations) = (0, 0);
    for _ in 0..2000u64 {
        let state = ls.state(encoders);
        let command = ls.command(motors, MotionMode::Free);
        let before = allocations();
        let status = wd.tick(ls.cycle, ls.time, &state, Some(&command), &c);
        ticks_allocations += allocations() - before;
        tripped += usize::from(status.tripped);
        ls.advance();
    }
    drop(gate);
    assert!(tripped > 1900, "tripped in {tripped} ticks");
    assert!(wd.trips().iter().any(|t| t.requirement == safety::RequirementId::Mode && t.message.contains("free motion")), "{:?}", wd.trips());
    assert_eq!(ticks_allocations, 0);
}
