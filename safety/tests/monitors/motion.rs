// SR-RCM, SR-SPEED, SR-ACCEL, SR-TRACK and SR-TIMING: how the robot moves, and how timely the
// states, commands and estimates the watchdog judges it by are.
// Included at the crate root by `tests/monitors.rs`, which holds the imports; the shared helpers
// are in `tests/common/mod.rs`.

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
