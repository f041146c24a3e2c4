//! Hard bounds read from the recorded trajectory (the simulator's ground truth in each cycle
//! record), independent of the watchdog's own flags: the referee of fault-injection tests and
//! campaigns. The physical bounds hold with no slack — d_rcm ≤ ε, ≥ the RPE margin above the
//! RPE — since their monitors trip early by the stopping distance ([`safety::StoppingModel`]);
//! the procedural target band (target + tolerance) trips at its edge, so the referee allows the
//! slider's stopping overshoot past it. A speed bound cannot be kept instant by instant under
//! a fault that itself drives a motor too fast, so the referee bounds how long the tip stays over
//! its tolerated limit: the watchdog's detection time plus the stopping time.

use crate::control_core::engine::RecordSink;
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
    /// Depth the slider can still gain after SR-DEPTH trips at the target band's edge (m).
    pub depth_overshoot: f64,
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
    pub fn new(limits: &safety::Limits, robot: &devices::RobotParams, target_depth: f64, tolerance: f64, period: f64, target: [f64; 3]) -> Self {
        let n = (target[0] * target[0] + target[1] * target[1] + target[2] * target[2]).sqrt().max(1e-12);
        let stopping = safety::StoppingModel::new(limits, robot);
        // SR-SPEED sees a speed over its span (speed_window) and trips after speed_cycles more;
        // the robot then stops within the stopping time.
        let detection = limits.safety.speed_window + f64::from(limits.safety.speed_cycles) / limits.control.rate_hz;
        Self {
            rcm_tolerance: limits.control.rcm_tolerance,
            max_depth: target_depth + tolerance,
            rpe_margin: limits.safety.rpe_margin,
            depth_overshoot: stopping.insertion_overshoot(),
            tip_inside: limits.speed.tip_inside,
            tip_outside: limits.speed.tip_outside,
            speed_tolerance: limits.safety.speed_tolerance,
            overspeed_allowance: ((detection + stopping.stopping_time()) / period).ceil() as u64,
            period,
            target_direction: [target[0] / n, target[1] / n, target[2] / n],
            target_cone: 10f64.to_radians(),
        }
    }
}

/// The needle's ground-truth motion, one sample per cycle: run time, the tip in the room and in
/// the eye, d_rcm (which captures the needle's orientation) and the tip's depth near the target
/// (−∞ elsewhere). Two runs of one scenario and seed have bit-identical trajectories until a
/// fault changes the motion.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trajectory {
    samples: Vec<[f64; 9]>,
}

/// Sample indices of what the referee bounds.
const D_RCM: usize = 7;
const DEPTH: usize = 8;

/// How a fault changed the motion against its fault-free twin run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "kind", content = "t_s")]
pub enum MotionEffect {
    /// The ground-truth motion equals the twin's within the encoder resolution throughout.
    Latent,
    /// The motion first differs from the twin's at this run time (s).
    From(f64),
}

impl Trajectory {
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// When this trajectory first leaves `twin`'s by more than `resolution` (m) in any
    /// coordinate, or ends at another cycle; `Latent` if it never does.
    pub fn effect_against(&self, twin: &Trajectory, resolution: f64) -> MotionEffect {
        let same = |x: &f64, y: &f64| x == y || (x - y).abs() <= resolution || (x.is_nan() && y.is_nan());
        for (a, b) in self.samples.iter().zip(&twin.samples) {
            if !a[1..].iter().zip(&b[1..]).all(|(x, y)| same(x, y)) {
                return MotionEffect::From(a[0]);
            }
        }
        match (self.samples.len(), twin.samples.len()) {
            (n, m) if n == m => MotionEffect::Latent,
            (n, m) => MotionEffect::From(self.samples.get(n.min(m)).or_else(|| twin.samples.get(n.min(m))).map_or(0.0, |s| s[0])),
        }
    }

    /// When, at or after `since` (s), this trajectory first takes a bounded quantity beyond
    /// anything `twin` reaches in its whole run: d_rcm or the depth near the target above the
    /// twin's peak, or the tip's room speed above the twin's fastest, by more than `resolution`
    /// (m, per cycle for the speed). A fault can change the motion long before it matters — a
    /// disabled RCM constraint while the needle only moves along its axis — and its detection
    /// is due once the motion leaves what the fault-free run does. `None` if it never does.
    pub fn envelope_exit(&self, twin: &Trajectory, resolution: f64, since: f64) -> Option<f64> {
        let step = |s: &[[f64; 9]], i: usize| if i == 0 { 0.0 } else { (1..4).map(|k| (s[i][k] - s[i - 1][k]).powi(2)).sum::<f64>().sqrt() };
        let peak = |k: usize| twin.samples.iter().map(|s| s[k]).filter(|x| !x.is_nan()).fold(f64::NEG_INFINITY, f64::max);
        let (d_rcm, depth) = (peak(D_RCM), peak(DEPTH));
        let fastest = (0..twin.samples.len()).map(|i| step(&twin.samples, i)).fold(0.0, f64::max);
        (0..self.samples.len()).filter(|&i| self.samples[i][0] >= since).find_map(|i| {
            let s = &self.samples[i];
            let beyond = s[D_RCM] > d_rcm + resolution || s[DEPTH] > depth + resolution || step(&self.samples, i) > fastest + resolution;
            beyond.then_some(s[0])
        })
    }
}

/// A sink that checks every cycle record against the bounds (and forwards to an inner sink).
pub struct BoundsSink<'a> {
    limits: BoundLimits,
    inner: Option<&'a dyn RecordSink>,
    state: RefCell<(TrajectoryBounds, Option<[f64; 3]>, u64)>,
    trajectory: Option<RefCell<Trajectory>>,
}

impl<'a> BoundsSink<'a> {
    pub fn new(limits: BoundLimits, inner: Option<&'a dyn RecordSink>) -> Self {
        Self { limits, inner, state: RefCell::new((TrajectoryBounds { min_rpe_margin: f64::INFINITY, ..Default::default() }, None, 0)), trajectory: None }
    }

    /// Also keep the ground-truth trajectory (for comparing a faulted run with its twin), with
    /// room for `cycles` samples up front so that the cycles of a run within that bound never
    /// allocate.
    pub fn keeping_trajectory(mut self, cycles: usize) -> Self {
        self.trajectory = Some(RefCell::new(Trajectory { samples: Vec::with_capacity(cycles) }));
        self
    }

    /// The trajectory kept so far (empty unless [`Self::keeping_trajectory`]).
    pub fn take_trajectory(&self) -> Trajectory {
        let mut trajectory = self.trajectory.as_ref().map(|t| std::mem::take(&mut *t.borrow_mut())).unwrap_or_default();
        trajectory.samples.shrink_to_fit();
        trajectory
    }

    /// The bounds with their violations.
    pub fn finish(&self) -> TrajectoryBounds {
        let (mut b, _, _) = self.state.borrow().clone();
        let l = &self.limits;
        if b.peak_d_rcm > l.rcm_tolerance {
            b.violations.push(format!("d_rcm {:.1} um > {:.1} um", b.peak_d_rcm * 1e6, l.rcm_tolerance * 1e6));
        }
        if b.peak_depth > l.max_depth + l.depth_overshoot {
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
            let depth_near_target = if inside && near_target { c.true_depth } else { f64::NEG_INFINITY };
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
            if let Some(trajectory) = &self.trajectory {
                let w = c.true_tip_w;
                trajectory.borrow_mut().samples.push([c.t, room[0], room[1], room[2], w[0], w[1], w[2], c.true_d_rcm, depth_near_target]);
            }
        }
        if let Some(inner) = self.inner {
            inner.record(event);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One sample per 1 ms cycle: the tip advancing `advance` m per cycle along x, d_rcm.
    fn trajectory(d_rcm: impl Fn(f64) -> f64, advance: impl Fn(f64) -> f64) -> Trajectory {
        let mut x = 0.0;
        let samples = (0..10_000)
            .map(|i| {
                let t = i as f64 * 1e-3;
                x += advance(t);
                [t, x, 0.0, 0.0, x, 0.0, 0.0, d_rcm(t), f64::NEG_INFINITY]
            })
            .collect();
        Trajectory { samples }
    }

    #[test]
    fn a_change_inside_the_twins_envelope_is_an_effect_but_no_exit_until_it_leaves_it() {
        let resolution = 1e-7;
        let twin = trajectory(|_| 1e-6, |_| 1e-7);
        // The motion differs from 2 s on, d_rcm stays under the twin's 1 µm peak until 7 s.
        let faulted = trajectory(
            |t| {
                if t < 2.0 {
                    1e-6
                } else if t < 7.0 {
                    0.8e-6
                } else {
                    5e-6
                }
            },
            |_| 1e-7,
        );
        let MotionEffect::From(change) = faulted.effect_against(&twin, resolution) else { panic!("no effect") };
        assert!((change - 2.0).abs() < 1e-9, "{change}");
        let exit = faulted.envelope_exit(&twin, resolution, change).expect("leaves the envelope");
        assert!((exit - 7.0).abs() < 1e-9, "{exit}");
        // Faster than the twin ever moves: an exit at once.
        let fast = trajectory(|_| 1e-6, |t| if t < 3.0 { 1e-7 } else { 5e-7 });
        assert_eq!(fast.envelope_exit(&twin, resolution, 0.0), Some(3.0));
        // Equal throughout: latent, no exit.
        assert_eq!(twin.effect_against(&twin, resolution), MotionEffect::Latent);
        assert_eq!(twin.envelope_exit(&twin, resolution, 0.0), None);
    }
}
