//! Each monitor trips on a constructed violation of its requirement and stays quiet on a nominal
//! trajectory.

mod common;

use common::*;
use devices::kinematics::{MotorVector, A1, A2, B1, SLIDER};
use devices::MotionMode;
use nalgebra::{Point3, Vector3};
use perception::{EstimatorKind, PerceptionResult};
use safety::{RequirementId, SafetyContext, Watchdog};

/// Run `cycles` cycles of `motors(t)` and return the first trip's requirement and cycle.
fn run(
    wd: &mut Watchdog,
    ls: &mut Lockstep,
    cycles: u64,
    mode: MotionMode,
    ctx: &SafetyContext,
    motors: impl Fn(f64) -> MotorVector,
) -> Option<(RequirementId, u64)> {
    for _ in 0..cycles {
        let t = ls.time;
        ls.tick(wd, motors(t), mode, ctx);
    }
    wd.latched_trip().map(|t| (t.requirement, t.cycle))
}

/// A change applied to the motor vector by one test case.
type Change = fn(&mut MotorVector);

fn pivot_ctx() -> SafetyContext {
    SafetyContext { rcm_point: Some(rcm_point()), ..ctx(MotionMode::Rcm, true) }
}

#[test]
fn nominal_pivot_about_the_rcm_never_trips() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = pivot_ctx();
    let mut peak_d_rcm = 0.0f64;
    let mut peak_speed = 0.0f64;
    for _ in 0..3000 {
        let s = ls.tick(&mut wd, pivot_motors(ls.time, 0.2e-3, 2.0), MotionMode::Rcm, &c);
        peak_d_rcm = peak_d_rcm.max(s.d_rcm.expect("registered"));
        peak_speed = peak_speed.max(s.tip_speed);
        assert!(s.warnings.is_empty(), "cycle {}: warnings {:?}", s.cycle, s.warnings.iter().collect::<Vec<_>>());
    }
    assert!(wd.trips().is_empty(), "{:?}", wd.trips());
    assert!(peak_d_rcm < 1e-6, "d_rcm {peak_d_rcm}");
    assert!(peak_speed > 0.2e-3 && peak_speed < 0.5e-3, "tip speed {peak_speed}");
}

/// Translate the whole needle along R.x at 0.4 mm/s (within the speed limit): no pivoting, so
/// the shaft leaves the RCM point at that speed.
fn translate_off_the_rcm(t: f64) -> MotorVector {
    let mut m = base_motors();
    m[A1] += 0.4e-3 * t;
    m[A2] += 0.4e-3 * t;
    m
}

#[test]
fn rcm_trips_as_soon_as_the_rcm_is_not_held() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = pivot_ctx();
    let holding = limits().safety.rcm_holding_tolerance;
    let trip = wd_trip(&mut wd, &mut ls, 4000, MotionMode::Rcm, &c, translate_off_the_rcm);
    assert_eq!(trip.requirement, RequirementId::Rcm, "{trip}");
    assert_eq!(trip.limit, holding);
    // One cycle at 0.4 mm/s past the level, quantised encoders.
    assert!(trip.measured > holding && trip.measured < holding + 1e-6, "{trip}");
    assert!(trip.message.contains("not held"), "{}", trip.message);
}

/// With the holding level out of the way the bound ε trips early by the stopping distance of the
/// needle near the RCM: the tolerated tip speed plus rotation times the tip's lever, over the
/// reaction and braking time the specs give — and warns at κ·ε first.
#[test]
fn rcm_bound_trips_the_stopping_distance_before_epsilon_and_warns_first() {
    let mut l = limits();
    l.safety.rcm_holding_tolerance = 0.995e-3;
    let mut wd = watchdog_with(l.clone());
    let mut ls = Lockstep::new();
    let c = pivot_ctx();
    let mut warned_at = None;
    for _ in 0..4000 {
        let t = ls.time;
        let s = ls.tick(&mut wd, translate_off_the_rcm(t), MotionMode::Rcm, &c);
        if warned_at.is_none() && s.warnings.contains(RequirementId::Rcm) {
            warned_at = s.d_rcm;
        }
        if s.tripped {
            break;
        }
    }
    let trip = wd.latched_trip().expect("SR-RCM trips").clone();
    let pose = geometry().forward(&translate_off_the_rcm(trip.time));
    let lever = (pose.tip - rcm_point()).norm();
    let r = robot();
    let allowance = 1.0 + l.safety.speed_tolerance;
    let speed = l.speed.tip_inside * allowance + l.rotation_speed() * allowance * lever;
    let stop = safety::budget::stale_interval(&l) + 2.0 / l.control.rate_hz + r.motors.max_speed / r.motors.max_accel;
    let level = l.control.rcm_tolerance - speed * stop;
    assert_eq!(trip.requirement, RequirementId::Rcm, "{trip}");
    assert!((trip.limit - level).abs() < 1e-6, "trip level {} um, expected {} um", trip.limit * 1e6, level * 1e6);
    assert!(trip.limit < 0.99e-3 && trip.measured < l.control.rcm_tolerance, "{trip}");
    let warned = warned_at.expect("warning before the trip");
    assert!((0.8e-3..0.81e-3).contains(&warned), "warning at κε: {warned}");
}

#[test]
fn tip_speed_trips_inside_the_eye_but_not_outside() {
    let fast = |t: f64| {
        let mut m = base_motors();
        m[A1] += 1.0e-3 * t;
        m[A2] += 1.0e-3 * t;
        m
    };
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let trip = run(&mut wd, &mut ls, 200, MotionMode::Rcm, &ctx(MotionMode::Rcm, true), fast);
    let (requirement, cycle) = trip.expect("1 mm/s inside the eye trips");
    assert_eq!(requirement, RequirementId::Speed);
    assert!(cycle <= 20 + 5 + 2, "detected within the window + speed_cycles: {cycle}");

    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    assert_eq!(run(&mut wd, &mut ls, 500, MotionMode::Free, &ctx(MotionMode::Free, false), fast), None);
}

#[test]
fn needle_angular_speed_trips() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    // Rotate the needle about its own tip at 12°/s (> 10°/s · 1.1): the tip stays put.
    let g = geometry();
    let pose = g.forward(&base_motors());
    let rotate = move |t: f64| {
        let rotation = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 12f64.to_radians() * t);
        g.inverse(&pose.tip, &(rotation * pose.axis)).expect("in travel")
    };
    let trip = wd_trip(&mut wd, &mut ls, 300, MotionMode::Free, &ctx(MotionMode::Free, false), rotate);
    assert_eq!(trip.requirement, RequirementId::Speed);
    assert!(trip.message.contains("angular"), "{}", trip.message);
}

fn wd_trip(wd: &mut Watchdog, ls: &mut Lockstep, cycles: u64, mode: MotionMode, c: &SafetyContext, motors: impl Fn(f64) -> MotorVector) -> safety::Trip {
    run(wd, ls, cycles, mode, c, motors);
    wd.latched_trip().cloned().expect("tripped")
}

#[test]
fn slider_speed_in_insertion_trips() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = insertion_ctx(200e-6);
    let s0 = base_motors()[SLIDER];
    wd.on_perception(&depth_result(1, 0.0, -100e-6, Some(350e-6)));
    let trip = wd_trip(&mut wd, &mut ls, 100, MotionMode::Insertion, &c, |t| with_slider(base_motors(), s0 + 0.2e-3 * t));
    assert_eq!(trip.requirement, RequirementId::Speed, "{trip}");
    assert!(trip.message.contains("slider"), "{}", trip.message);
}

#[test]
fn slider_within_insertion_speed_does_not_trip() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = insertion_ctx(200e-6);
    let s0 = base_motors()[SLIDER];
    wd.on_perception(&depth_result(1, 0.0, -100e-6, Some(350e-6)));
    // 25 µm at 0.09 mm/s: under the 30 µm blind advance and the 0.1 mm/s limit.
    assert_eq!(run(&mut wd, &mut ls, 270, MotionMode::Insertion, &c, |t| with_slider(base_motors(), s0 + 0.09e-3 * t)), None);
}

#[test]
fn acceleration_trips_on_a_velocity_jump() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    // At rest, then 1.5 mm/s (under the 2 mm/s outside limit): a velocity step.
    let jump = |t: f64| {
        let mut m = base_motors();
        let moving = (t - 0.1).max(0.0);
        m[B1] += 1.5e-3 * moving;
        m[devices::kinematics::B2] += 1.5e-3 * moving;
        m
    };
    let trip = wd_trip(&mut wd, &mut ls, 300, MotionMode::Free, &ctx(MotionMode::Free, false), jump);
    assert_eq!(trip.requirement, RequirementId::Accel, "{trip}");
}

#[test]
fn motor_speed_limit_trips() {
    // Room above max_speed·Δt so that 1.2·max_speed is a speed excess, not an implausible jump.
    let mut limits = limits();
    limits.safety.plausible_step = 2.0 * robot().motors.max_speed * limits.period();
    let mut wd = watchdog_with(limits);
    let mut ls = Lockstep::new();
    let max = robot().motors.max_speed;
    // The slider runs away at 1.2·max_speed (outside the eye): the motor limit fires (SR-SPEED).
    let runaway = move |t: f64| {
        let mut m = base_motors();
        m[SLIDER] += 1.2 * max * t;
        m
    };
    let trip = wd_trip(&mut wd, &mut ls, 50, MotionMode::Free, &ctx(MotionMode::Free, false), runaway);
    assert_eq!(trip.requirement, RequirementId::Speed, "{trip}");
}

#[test]
fn depth_trips_when_predicted_depth_passes_target_plus_tolerance() {
    let mut limits = limits();
    limits.safety.blind_advance = 150e-6; // isolate SR-DEPTH from SR-BLIND
    let mut wd = watchdog_with(limits);
    let mut ls = Lockstep::new();
    let c = insertion_ctx(200e-6);
    let s0 = base_motors()[SLIDER];
    ls.tick(&mut wd, base_motors(), MotionMode::Insertion, &c);
    wd.on_perception(&depth_result(1, 0.0, 150e-6, Some(500e-6)));
    let mut predicted_at_trip = None;
    for _ in 0..2000 {
        let t = ls.time;
        let s = ls.tick(&mut wd, with_slider(base_motors(), s0 + 0.08e-3 * t), MotionMode::Insertion, &c);
        if s.tripped {
            predicted_at_trip = s.predicted_depth;
            break;
        }
        assert!(s.depth_margin.expect("margin") >= 0.0);
    }
    let trip = wd.latched_trip().expect("SR-DEPTH");
    assert_eq!(trip.requirement, RequirementId::Depth, "{trip}");
    assert!((trip.limit - 210e-6).abs() < 1e-12, "{trip}");
    assert!(predicted_at_trip.expect("predicted") > 210e-6);
}

#[test]
fn depth_trips_before_the_rpe_margin_is_used_up() {
    let mut limits = limits();
    limits.safety.blind_advance = 150e-6;
    let overshoot = safety::StoppingModel::new(&limits, &robot()).insertion_overshoot();
    let mut wd = watchdog_with(limits);
    let mut ls = Lockstep::new();
    let c = insertion_ctx(200e-6);
    let s0 = base_motors()[SLIDER];
    ls.tick(&mut wd, base_motors(), MotionMode::Insertion, &c);
    // Thin retina: 40 µm above the RPE already at 100 µm depth.
    wd.on_perception(&depth_result(1, 0.0, 100e-6, Some(40e-6)));
    let trip = wd_trip(&mut wd, &mut ls, 2000, MotionMode::Insertion, &c, |t| with_slider(base_motors(), s0 + 0.08e-3 * t));
    assert_eq!(trip.requirement, RequirementId::Depth, "{trip}");
    assert!(trip.message.contains("RPE"), "{}", trip.message);
    let keep = 25e-6 + overshoot;
    assert!(trip.measured < keep && trip.measured > keep - 1e-6, "{trip}");
}

#[test]
fn height_above_ilm_trips_in_rcm_motion() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = ctx(MotionMode::Rcm, true);
    ls.tick(&mut wd, base_motors(), MotionMode::Rcm, &c);
    // 150 µm above the ILM; then descend along the needle 0.1 mm/s.
    wd.on_perception(&depth_result(1, 0.0, -150e-6, None));
    let s0 = base_motors()[SLIDER];
    let trip = wd_trip(&mut wd, &mut ls, 2000, MotionMode::Rcm, &c, |t| with_slider(base_motors(), s0 + 0.1e-3 * t));
    assert_eq!(trip.requirement, RequirementId::Depth, "{trip}");
    assert!((trip.cycle as f64 * DT - 0.5).abs() < 0.03, "50 µm descent takes 0.5 s: {trip}");
}

#[test]
fn height_above_ilm_uses_hand_eye_when_available() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let he = hand_eye();
    let c = SafetyContext { hand_eye: Some(he), ..ctx(MotionMode::Rcm, true) };
    ls.tick(&mut wd, base_motors(), MotionMode::Rcm, &c);
    let tip_o = he.t_ro.inverse_transform_point(&Point3::from(geometry().forward(&base_motors()).tip));
    let mut result = depth_result(1, 0.0, -300e-6, None);
    result.ilm_z_at_tip = Some(tip_o.z + 300e-6);
    wd.on_perception(&result);
    let s = ls.tick(&mut wd, base_motors(), MotionMode::Rcm, &c);
    assert!((s.height_above_ilm.expect("height") - 300e-6).abs() < 1e-6, "{:?}", s.height_above_ilm);
}

#[test]
fn blind_advance_beyond_the_last_estimate_trips() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = insertion_ctx(200e-6);
    let s0 = base_motors()[SLIDER];
    ls.tick(&mut wd, base_motors(), MotionMode::Insertion, &c);
    wd.on_perception(&depth_result(1, 0.0, -50e-6, Some(300e-6)));
    // 0.05 mm/s: 30 µm after 0.6 s.
    let trip = wd_trip(&mut wd, &mut ls, 2000, MotionMode::Insertion, &c, |t| with_slider(base_motors(), s0 + 0.05e-3 * t));
    assert_eq!(trip.requirement, RequirementId::Blind, "{trip}");
    assert!((trip.cycle as f64 * DT - 0.6).abs() < 0.01, "{trip}");
}

#[test]
fn stale_estimate_blocks_advance_and_fresh_steps_do_not() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = insertion_ctx(200e-6);
    let s0 = base_motors()[SLIDER];
    // Steps of 20 µm, a fresh estimate after each (depth grows 20 µm per step): never trips.
    let mut s = s0;
    let mut depth = -100e-6;
    for step in 0..5u64 {
        wd.on_perception(&depth_result(step, ls.time, depth, Some(350e-6 - depth)));
        for _ in 0..400 {
            s = (s + 0.05e-3 * DT).min(s0 + 20e-6 * (step + 1) as f64);
            ls.tick(&mut wd, with_slider(base_motors(), s), MotionMode::Insertion, &c);
        }
        depth += 20e-6;
    }
    assert!(wd.trips().is_empty(), "{:?}", wd.trips());
    // Now wait past estimate_max_age, then advance 2 µm: blocked.
    let hold_cycles = ((limits().safety.estimate_max_age + 0.1) / DT) as u64;
    for _ in 0..hold_cycles {
        ls.tick(&mut wd, with_slider(base_motors(), s), MotionMode::Insertion, &c);
    }
    assert!(wd.trips().is_empty(), "{:?}", wd.trips());
    for _ in 0..100 {
        s += 0.02e-3 * DT;
        ls.tick(&mut wd, with_slider(base_motors(), s), MotionMode::Insertion, &c);
    }
    let trip = wd.latched_trip().expect("stale estimate blocks advance");
    assert_eq!(trip.requirement, RequirementId::Blind, "{trip}");
    assert!(trip.message.contains("old"), "{}", trip.message);
}

#[test]
fn tracking_error_trips_after_tracking_cycles_only() {
    let limits = limits();
    let needed = limits.safety.tracking_cycles as u64;
    for (offset, should_trip) in [(60e-6, true), (40e-6, false)] {
        let mut wd = watchdog();
        let mut ls = Lockstep::new();
        let c = ctx(MotionMode::Rcm, true);
        for i in 0..needed + 5 {
            let state = ls.state(quantise(&base_motors()));
            let mut setpoint = base_motors();
            setpoint[B1] += offset;
            let command = ls.command(setpoint, MotionMode::Rcm);
            let s = wd.tick(ls.cycle, ls.time, &state, Some(&command), &c);
            ls.advance();
            if i + 1 < needed {
                assert!(!s.tripped);
            }
        }
        assert_eq!(wd.latched_trip().map(|t| t.requirement), should_trip.then_some(RequirementId::Track));
        if should_trip {
            assert_eq!(wd.latched_trip().map(|t| t.cycle), Some(needed - 1));
        }
    }
}

#[test]
fn stalled_control_loop_and_late_perception_trip_timing() {
    // Control loop: the last command stops being renewed.
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = ctx(MotionMode::Hold, true);
    let command = ls.command(base_motors(), MotionMode::Hold);
    let mut tripped = None;
    for _ in 0..20 {
        let state = ls.state(quantise(&base_motors()));
        let s = wd.tick(ls.cycle, ls.time, &state, Some(&command), &c);
        if s.tripped {
            tripped = Some(wd.latched_trip().cloned().expect("trip"));
            break;
        }
        ls.advance();
    }
    let trip = tripped.expect("stalled control loop trips");
    assert_eq!(trip.requirement, RequirementId::Timing);
    assert!(trip.message.contains("control loop"), "{}", trip.message);

    // Perception latency over the deadline.
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c);
    let mut late = depth_result(1, 0.0, -100e-6, None);
    late.produced_at = 6.0;
    wd.on_perception(&late);
    let s = ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c);
    assert_eq!(s.latched.map(|t| t.requirement), Some(RequirementId::Timing));

    // No perception result at all while one is required.
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let required = SafetyContext { perception_required: true, ..c };
    let cycles = ((limits().safety.perception_deadline + 0.01) / DT) as u64;
    let trip = wd_trip(&mut wd, &mut ls, cycles, MotionMode::Hold, &required, |_| base_motors());
    assert_eq!(trip.requirement, RequirementId::Timing);
    assert!(trip.message.contains("perception"), "{}", trip.message);
}

fn tip_result(seq: u64, acquired_at: f64, tip_o: Vector3<f64>) -> PerceptionResult {
    PerceptionResult {
        volume_seq: seq,
        acquired_at,
        produced_at: acquired_at + 0.5,
        tip: Some(tip_o),
        axis: None,
        roll: None,
        depth: None,
        rpe_margin: None,
        ilm_z_at_tip: None,
        confidence: 0.9,
        rejected: None,
        source: EstimatorKind::Image,
        retina_motion: None,
    }
}

#[test]
fn consistency_matches_the_acquisition_time_and_trips_on_a_50_um_disagreement() {
    let he = hand_eye();
    let c = SafetyContext { hand_eye: Some(he), rcm_point: Some(rcm_point()), ..ctx(MotionMode::Rcm, true) };
    let trajectory = |t: f64| pivot_motors(t, 0.2e-3, 2.0);
    let to_o = |p: Vector3<f64>| he.t_ro.inverse_transform_point(&Point3::from(p)).coords;
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    run(&mut wd, &mut ls, 2000, MotionMode::Rcm, &c, trajectory);
    // A volume acquired at t = 1.2 s: the tip then, seen through T_RO, agrees.
    let tip_then = geometry().forward(&quantise(&trajectory(1.2))).tip;
    let tip_now = geometry().forward(&quantise(&trajectory(ls.time))).tip;
    assert!((tip_now - tip_then).norm() > 100e-6, "the tip moved since the acquisition");
    wd.on_perception(&tip_result(1, 1.2, to_o(tip_then + Vector3::new(0.0, 20e-6, 0.0))));
    let s = ls.tick(&mut wd, trajectory(ls.time), MotionMode::Rcm, &c);
    assert!(!s.tripped, "{:?}", wd.latched_trip());
    assert!((s.consistency_error.expect("evaluated") - 20e-6).abs() < 2e-6);
    // 60 µm off: eye motion or a broken calibration.
    wd.on_perception(&tip_result(2, 1.5, to_o(geometry().forward(&quantise(&trajectory(1.5))).tip + Vector3::new(60e-6, 0.0, 0.0))));
    let s = ls.tick(&mut wd, trajectory(ls.time), MotionMode::Rcm, &c);
    assert_eq!(s.latched.map(|t| t.requirement), Some(RequirementId::Consist));
}

/// A result whose depth contradicts its own tip and ILM (depth ≠ tip z − ILM z) trips SR-CONSIST
/// even with the tip where the kinematics put it: the image-pipeline campaign's 80 µm depth
/// bias went 26 µm past target + tolerance before SR-DEPTH caught it, 32 s late.
#[test]
fn consistency_trips_on_a_depth_that_disagrees_with_its_own_tip_and_ilm() {
    let he = hand_eye();
    let c = SafetyContext { hand_eye: Some(he), rcm_point: Some(rcm_point()), ..ctx(MotionMode::Rcm, true) };
    let still = |_: f64| base_motors();
    let to_o = |p: Vector3<f64>| he.t_ro.inverse_transform_point(&Point3::from(p)).coords;
    let tip_o = to_o(geometry().forward(&quantise(&base_motors())).tip);
    // 150 µm above the ILM (RCM motion keeps ≥ 100 µm), O's z running along depth.
    let ilm_z = tip_o.z + 150e-6;
    let with_depth = |seq: u64, at: f64, depth: f64| PerceptionResult { depth: Some(depth), ilm_z_at_tip: Some(ilm_z), ..tip_result(seq, at, tip_o) };
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    run(&mut wd, &mut ls, 1000, MotionMode::Rcm, &c, still);
    // Agreeing within the tolerance (5 µm in specs/limits.toml): nominal.
    wd.on_perception(&with_depth(1, 0.9, -150e-6 + 3e-6));
    let s = ls.tick(&mut wd, still(ls.time), MotionMode::Rcm, &c);
    assert!(!s.tripped, "{:?}", wd.latched_trip());
    // 80 µm shallower than its own tip and ILM say.
    wd.on_perception(&with_depth(2, 0.95, -150e-6 - 80e-6));
    let s = ls.tick(&mut wd, still(ls.time), MotionMode::Rcm, &c);
    let trip = wd.latched_trip().cloned();
    assert_eq!(s.latched.map(|t| t.requirement), Some(RequirementId::Consist), "{trip:?}");
    assert!(trip.is_some_and(|t| t.message.contains("disagrees with its own tip and ILM")));
}

#[test]
fn calibration_residual_over_limit_blocks_insertion() {
    let mut c = insertion_ctx(200e-6);
    c.granted_mode = MotionMode::Rcm;
    let mut he = hand_eye();
    he.residual_mean = 15e-6;
    c.hand_eye = Some(he);
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let s = ls.tick(&mut wd, base_motors(), MotionMode::Rcm, &c);
    assert_eq!(s.latched.map(|t| t.requirement), Some(RequirementId::Cal));
    // Not armed: the calibration is not yet required.
    c.insertion_armed = false;
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    assert!(!ls.tick(&mut wd, base_motors(), MotionMode::Rcm, &c).tripped);
    // Armed without any calibration.
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = SafetyContext { hand_eye: None, ..insertion_ctx(200e-6) };
    assert_eq!(ls.tick(&mut wd, base_motors(), MotionMode::Insertion, &c).latched.map(|t| t.requirement), Some(RequirementId::Cal));
    // The supervisor's pre-check.
    assert!(safety::check_calibration(&limits(), 5e-6, 12e-6).is_ok());
    assert!(safety::check_calibration(&limits(), 5e-6, 30e-6).is_err());
    assert!(safety::check_calibration(&limits(), f64::NAN, 1e-6).is_err());
}

#[test]
fn mode_rules_trip_on_wrong_tag_frozen_motor_retract_advance_hold_motion_and_free_in_eye() {
    let cases: [(MotionMode, bool, MotionMode, Change); 6] = [
        (MotionMode::Insertion, true, MotionMode::Rcm, |_| {}),
        (MotionMode::Insertion, true, MotionMode::Insertion, |m| m[A1] += 1e-6),
        (MotionMode::Retract, true, MotionMode::Retract, |m| m[SLIDER] += 1e-6),
        (MotionMode::Hold, true, MotionMode::Hold, |m| m[SLIDER] -= 1e-6),
        (MotionMode::Free, true, MotionMode::Free, |_| {}),
        (MotionMode::Rcm, true, MotionMode::Free, |m| m[A1] += 1e-6),
    ];
    for (granted, in_eye, tagged, change) in cases {
        let mut wd = watchdog();
        let mut ls = Lockstep::new();
        let mut c = ctx(granted, in_eye);
        c.target_depth = Some(200e-6);
        c.hand_eye = Some(hand_eye());
        ls.tick(&mut wd, base_motors(), granted, &c);
        let mut next = base_motors();
        change(&mut next);
        let state = ls.state(quantise(&base_motors()));
        let command = ls.command(next, tagged);
        let s = wd.tick(ls.cycle, ls.time, &state, Some(&command), &c);
        assert_eq!(s.latched.map(|t| t.requirement), Some(RequirementId::Mode), "granted {granted:?} tagged {tagged:?}");
    }
}

#[test]
fn mode_rules_accept_their_permitted_motions() {
    let cases: [(MotionMode, MotionMode, Change); 4] = [
        (MotionMode::Insertion, MotionMode::Insertion, |m| m[SLIDER] += 1e-6),
        (MotionMode::Retract, MotionMode::Retract, |m| m[SLIDER] -= 1e-6),
        // The gate's hold command is acceptable in any granted mode.
        (MotionMode::Insertion, MotionMode::Hold, |_| {}),
        (MotionMode::Rcm, MotionMode::Rcm, |m| m[B1] += 1e-6),
    ];
    for (granted, tagged, change) in cases {
        let mut wd = watchdog();
        let mut ls = Lockstep::new();
        let c = SafetyContext { granted_mode: granted, ..insertion_ctx(200e-6) };
        wd.on_perception(&depth_result(1, 0.0, -300e-6, None));
        ls.tick(&mut wd, base_motors(), granted, &c);
        let mut next = base_motors();
        change(&mut next);
        let state = ls.state(quantise(&next));
        let command = ls.command(next, tagged);
        let s = wd.tick(ls.cycle, ls.time, &state, Some(&command), &c);
        assert!(!s.tripped, "granted {granted:?} tagged {tagged:?}: {:?}", wd.latched_trip());
    }
}

#[test]
fn scenario_and_robot_consistency_are_validated() {
    use safety::{validate_against_robot, validate_scenario, ConfigViolation, ScenarioSafety};
    let limits = limits();
    let nominal = ScenarioSafety { target_depth: 200e-6, retina_thickness: 250e-6, insertion_step: 20e-6 };
    assert_eq!(validate_scenario(&limits, &nominal), Ok(()));
    let below_rpe = ScenarioSafety { target_depth: 240e-6, ..nominal };
    let err = validate_scenario(&limits, &below_rpe).expect_err("target below the RPE margin");
    assert!(matches!(err, ConfigViolation::TargetBelowRpeMargin { .. }));
    assert!(err.to_string().contains("RPE"), "{err}");
    let trip = err.to_trip(0, 0.0);
    assert_eq!(trip.requirement, RequirementId::Config);
    assert!(trip.measured > trip.limit);
    assert!(matches!(validate_scenario(&limits, &ScenarioSafety { target_depth: -1e-6, ..nominal }), Err(ConfigViolation::TargetNotBelowIlm { .. })));
    assert!(matches!(validate_scenario(&limits, &ScenarioSafety { insertion_step: 40e-6, ..nominal }), Err(ConfigViolation::InsertionStep { .. })));
    assert!(matches!(validate_scenario(&limits, &ScenarioSafety { retina_thickness: f64::NAN, ..nominal }), Err(ConfigViolation::BadRetinaThickness { .. })));

    assert_eq!(validate_against_robot(&limits, &robot()), Ok(()));
    let mut bad = limits.clone();
    bad.safety.heartbeat_timeout = 0.0005;
    let err = validate_against_robot(&bad, &robot()).expect_err("heartbeat shorter than a period");
    assert!(err.to_string().contains("heartbeat_timeout"), "{err}");
    assert!(Watchdog::new(bad, &robot()).is_err());
    let mut bad = limits.clone();
    bad.safety.plausible_step = 1e-6;
    assert!(validate_against_robot(&bad, &robot()).is_err());
    // Range errors come from the limits file validation.
    let mut bad = limits.clone();
    bad.safety.speed_window = -1.0;
    assert!(matches!(Watchdog::new(bad, &robot()), Err(safety::WatchdogError::Limits(_))));
}

#[test]
fn limits_toml_keeps_old_files_loading_and_rejects_bad_new_keys() {
    let text = safety::limits::DEFAULT_LIMITS_TOML;
    let without_new: String = text.lines().filter(|l| !l.starts_with("speed_window") && !l.starts_with("accel_window")).map(|l| format!("{l}\n")).collect();
    let l = safety::Limits::from_toml_str(std::path::Path::new("old.toml"), &without_new).expect("defaults fill new keys");
    assert_eq!(l.safety.speed_window, 0.020);
    let bad = text.replace("speed_window = 0.020", "speed_window = 5.0");
    let err = safety::Limits::from_toml_str(std::path::Path::new("bad.toml"), &bad).expect_err("out of range");
    assert_eq!(err.key(), Some("safety.speed_window"));
}

#[test]
fn watchdog_geometry_forward_matches_devices() {
    let wd = watchdog();
    let m = base_motors();
    assert_eq!(wd.geometry().forward(&m), geometry().forward(&m));
    let _ = Vector3::<f64>::zeros();
}

#[test]
fn height_above_ilm_follows_the_oct_depth_axis_without_an_ilm_estimate() {
    // With T_RO but no ILM z in the estimate, the height changes by the tip motion along O's
    // depth axis (not by its full length, which would falsely trip after a withdrawal).
    let he = hand_eye();
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = SafetyContext { hand_eye: Some(he), ..ctx(MotionMode::Rcm, true) };
    let start = base_motors();
    ls.tick(&mut wd, start, MotionMode::Rcm, &c);
    wd.on_perception(&depth_result(1, 0.0, -300e-6, None));
    let h0 = ls.tick(&mut wd, start, MotionMode::Rcm, &c).height_above_ilm.expect("height");
    assert!((h0 - 300e-6).abs() < 1e-9, "{h0}");
    // Withdraw the slider 0.5 mm at 0.1 mm/s.
    let axis_o = he.t_ro.inverse_transform_vector(&geometry().forward(&start).axis);
    let s0 = start[SLIDER];
    let mut last = None;
    for i in 1..=5000 {
        let m = with_slider(start, s0 - 0.1e-6 * i as f64);
        last = ls.tick(&mut wd, m, MotionMode::Rcm, &c).height_above_ilm;
    }
    // Tip moved by −axis·0.5 mm; its O depth changed by −axis_o.z·0.5 mm.
    let expected = 300e-6 + 0.5e-3 * axis_o.z;
    assert!((last.expect("height") - expected).abs() < 1e-6, "{last:?} vs {expected}");
    assert_eq!(wd.is_tripped(), expected < 100e-6, "{:?}", wd.latched_trip());
}

/// The retina's motion in frame O that a rotation of the globe by `rotation` (axis · angle, frame
/// R) about `centre` gives at the retinal point `point` (frame R), as a registration reports it.
fn retina_motion_of(rotation: Vector3<f64>, centre: Vector3<f64>, point: Vector3<f64>, uncertainty: f64) -> perception::RetinaMotion {
    let he = hand_eye();
    let turn = nalgebra::Rotation3::new(rotation);
    let shift_r = turn * (point - centre) + centre - point;
    let rotation_o = he.t_ro.rotation.inverse() * rotation;
    perception::RetinaMotion {
        reference_seq: 1,
        translation: he.t_ro.rotation.inverse() * shift_r,
        twist: rotation_o.z,
        centre: he.t_ro.inverse_transform_point(&point.into()).coords,
        uncertainty,
    }
}

/// An eye rotation moves the trocar with the globe while the robot holds the RCM point: from the
/// retina's motion in the OCT, SR-CONSIST estimates the trocar's displacement (within a few per
/// cent of the true one, for tilts and for a twist about the viewing axis) and trips over the
/// tolerance; a small rotation, or an unreliable registration, does not trip.
#[test]
fn eye_rotation_moves_the_trocar_and_trips_consistency() {
    let l = limits();
    let he = hand_eye();
    let u = he.t_ro.rotation * Vector3::z(); // the OCT looks along the retina's normal
    let retina_radius = l.safety.retina_radius;
    let x_rcm = rcm_point();
    // The globe's centre: the trocar lies 12 mm from it, 60° off the viewing axis.
    let side = u.cross(&Vector3::x()).normalize();
    let centre = x_rcm - (u * 60f64.to_radians().cos() + side * 60f64.to_radians().sin()) * -12e-3;
    let point = centre + u * retina_radius;
    let c = SafetyContext { hand_eye: Some(he), rcm_point: Some(x_rcm), retina_normal: Some(-u), ..ctx(MotionMode::Insertion, true) };
    let zero = retina_motion_of(Vector3::zeros(), centre, point, 2e-6);
    for (axis, degrees, trips) in [(side, 1.0f64, true), (u.cross(&side), 0.8, true), (u, 2.0, true), (side, 0.1, false)] {
        let mut monitor = safety::monitors::ConsistMonitor::new(&l);
        let (first, verdict) = monitor.check_eye_rotation(&zero, &c);
        assert!(first.expect("evaluated") < 1e-9 && !verdict.is_violation());
        let rotation = axis * degrees.to_radians();
        let truth = (nalgebra::Rotation3::new(rotation) * (x_rcm - centre) + centre - x_rcm).norm();
        let (estimate, verdict) = monitor.check_eye_rotation(&retina_motion_of(rotation, centre, point, 2e-6), &c);
        let estimate = estimate.expect("evaluated");
        assert!((estimate - truth).abs() <= 0.05 * truth, "{degrees}°: trocar {:.1} um estimated, {:.1} um true", estimate * 1e6, truth * 1e6);
        assert_eq!(verdict.is_violation(), trips, "{degrees}° ({:.0} um at the trocar)", truth * 1e6);
    }
    // A registration whose error at the trocar could reach half the tolerance is not acted on
    // for a displacement within `trocar_motion_sigmas` of its resolutions of the tolerance (0.6°:
    // about 125 µm, resolution about 65 µm), and is for one far beyond it (2°: about 420 µm).
    for (degrees, acted_on) in [(0.6f64, false), (2.0, true)] {
        let mut monitor = safety::monitors::ConsistMonitor::new(&l);
        monitor.check_eye_rotation(&retina_motion_of(Vector3::zeros(), centre, point, 60e-6), &c);
        let tilt = u.cross(&side) * degrees.to_radians();
        let (estimate, verdict) = monitor.check_eye_rotation(&retina_motion_of(tilt, centre, point, 60e-6), &c);
        assert_eq!(estimate.is_some(), acted_on, "{degrees}°: {estimate:?}");
        assert_eq!(verdict.is_violation(), acted_on, "{degrees}°");
    }
}
