// SR-DEPTH and SR-BLIND: how deep the needle goes, how high above the ILM it stays, and how far
// it may advance on an old estimate.
// Included at the crate root by `tests/monitors.rs`, which holds the imports; the shared helpers
// are in `tests/common/mod.rs`.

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
