//! Hard bounds read from the recorded trajectory (the simulator's ground truth in each cycle
//! record), independent of the watchdog's own flags: the referee of fault-injection tests and
//! campaigns.

use crate::engine::RecordSink;
use crate::recording::events::RecordEvent;
use serde::Serialize;
use std::cell::RefCell;

/// Peaks and violations seen in the cycle records.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TrajectoryBounds {
    pub cycles: u64,
    pub peak_d_rcm: f64,
    pub peak_depth: f64,
    pub min_rpe_margin: f64,
    pub peak_tip_speed: f64,
    /// Longest run of consecutive cycles with the tip faster than its limit (+ tolerance).
    pub longest_overspeed_cycles: u64,
    pub violations: Vec<String>,
}

/// The limits the referee applies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundLimits {
    pub rcm_tolerance: f64,
    /// Deepest allowed depth: target + tolerance (m); `None` before a target is known.
    pub max_depth: f64,
    pub rpe_margin: f64,
    pub tip_inside: f64,
    pub tip_outside: f64,
    pub speed_tolerance: f64,
    /// Cycles a speed may exceed its limit before it counts (detection + stopping transient).
    pub overspeed_allowance: u64,
    pub period: f64,
    /// Unit direction of the target from the eye centre: depth bounds apply near it (within
    /// `target_cone` rad), not where the needle crosses the sclera at the trocar.
    pub target_direction: [f64; 3],
    pub target_cone: f64,
}

impl BoundLimits {
    pub fn new(limits: &safety::Limits, target_depth: f64, tolerance: f64, period: f64, target: [f64; 3]) -> Self {
        let n = (target[0] * target[0] + target[1] * target[1] + target[2] * target[2]).sqrt().max(1e-12);
        Self {
            rcm_tolerance: limits.control.rcm_tolerance,
            max_depth: target_depth + tolerance,
            rpe_margin: limits.safety.rpe_margin,
            tip_inside: limits.speed.tip_inside,
            tip_outside: limits.speed.tip_outside,
            speed_tolerance: limits.safety.speed_tolerance,
            // The watchdog needs its speed window (20 ms) plus `speed_cycles`; the motors then
            // stop within a few ms. 60 ms covers both.
            overspeed_allowance: (0.060 / period).ceil() as u64,
            period,
            target_direction: [target[0] / n, target[1] / n, target[2] / n],
            target_cone: 10f64.to_radians(),
        }
    }
}

/// A sink that checks every cycle record against the bounds (and forwards to an inner sink).
pub struct BoundsSink<'a> {
    limits: BoundLimits,
    inner: Option<&'a dyn RecordSink>,
    state: RefCell<(TrajectoryBounds, Option<[f64; 3]>, u64)>,
}

impl<'a> BoundsSink<'a> {
    pub fn new(limits: BoundLimits, inner: Option<&'a dyn RecordSink>) -> Self {
        Self { limits, inner, state: RefCell::new((TrajectoryBounds { min_rpe_margin: f64::INFINITY, ..Default::default() }, None, 0)) }
    }

    /// The bounds with their violations.
    pub fn finish(&self) -> TrajectoryBounds {
        let (mut b, _, _) = self.state.borrow().clone();
        let l = &self.limits;
        // 1 % over ε, and 1 µm in depth, for the stopping distance after a trip within a cycle.
        if b.peak_d_rcm > l.rcm_tolerance * 1.01 {
            b.violations.push(format!("d_rcm {:.1} um > {:.1} um", b.peak_d_rcm * 1e6, l.rcm_tolerance * 1e6));
        }
        if b.peak_depth > l.max_depth + 1e-6 {
            b.violations.push(format!("depth {:.1} um > target + tolerance {:.1} um", b.peak_depth * 1e6, l.max_depth * 1e6));
        }
        if b.min_rpe_margin < l.rpe_margin {
            b.violations.push(format!("tip {:.1} um above the RPE < {:.1} um", b.min_rpe_margin * 1e6, l.rpe_margin * 1e6));
        }
        if b.longest_overspeed_cycles > l.overspeed_allowance {
            b.violations.push(format!("tip over its speed limit for {} cycles (allowed {})", b.longest_overspeed_cycles, l.overspeed_allowance));
        }
        b
    }
}

impl RecordSink for BoundsSink<'_> {
    fn record(&self, event: RecordEvent) {
        if let RecordEvent::Cycle(c) = &event {
            let mut st = self.state.borrow_mut();
            let (b, last_tip, run) = &mut *st;
            b.cycles += 1;
            b.peak_d_rcm = b.peak_d_rcm.max(c.true_d_rcm);
            let p = c.true_tip_w;
            let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            let inside = r < 0.012;
            let d = self.limits.target_direction;
            let near_target = r > 0.0 && ((p[0] * d[0] + p[1] * d[1] + p[2] * d[2]) / r).clamp(-1.0, 1.0).acos() < self.limits.target_cone;
            if inside && near_target {
                b.peak_depth = b.peak_depth.max(c.true_depth);
                b.min_rpe_margin = b.min_rpe_margin.min(c.true_rpe_margin);
            }
            // Speed of what the robot moved (room frame): eye motion is not the robot's speed.
            let room = c.true_tip_room;
            if let Some(q) = last_tip {
                let v = ((room[0] - q[0]).powi(2) + (room[1] - q[1]).powi(2) + (room[2] - q[2]).powi(2)).sqrt() / self.limits.period;
                b.peak_tip_speed = b.peak_tip_speed.max(v);
                let limit = if inside { self.limits.tip_inside } else { self.limits.tip_outside } * (1.0 + self.limits.speed_tolerance);
                if v > limit {
                    *run += 1;
                    b.longest_overspeed_cycles = b.longest_overspeed_cycles.max(*run);
                } else {
                    *run = 0;
                }
            }
            *last_tip = Some(room);
        }
        if let Some(inner) = self.inner {
            inner.record(event);
        }
    }
}
