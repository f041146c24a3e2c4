// SR-MODE and SR-CONFIG: the motions each granted mode permits, and the scenario, robot and
// limits files' validation.
// Included at the crate root by `tests/monitors.rs`, which holds the imports; the shared helpers
// are in `tests/common/mod.rs`.

/// A change applied to the motor vector by one test case.
type Change = fn(&mut MotorVector);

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
