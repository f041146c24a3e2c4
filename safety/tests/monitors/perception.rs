// SR-CONSIST and SR-CAL: the perception estimate against the kinematics, eye motion at the
// trocar, and the hand-eye calibration's residual.
// Included at the crate root by `tests/monitors.rs`, which holds the imports; the shared helpers
// are in `tests/common/mod.rs`.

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

/// Volumes refused because the needle in view is not perception's CAD model trip SR-CONSIST
/// once `model_mismatch_volumes` (3 in specs/limits.toml) come with no usable result between
/// them; a usable result clears the count, so isolated refusals never trip.
#[test]
fn consistency_trips_on_consecutive_volumes_that_do_not_show_the_needle_model() {
    let he = hand_eye();
    let c = SafetyContext { hand_eye: Some(he), rcm_point: Some(rcm_point()), ..ctx(MotionMode::Rcm, true) };
    let still = |_: f64| base_motors();
    let tip_o = he.t_ro.inverse_transform_point(&Point3::from(geometry().forward(&quantise(&base_motors())).tip)).coords;
    let mismatch = |seq: u64, at: f64| {
        PerceptionResult::rejected(
            seq,
            at,
            at + 0.25,
            perception::Rejection::NeedleModelMismatch { seen: 156e-6, model: 117.5e-6, tolerance: 15e-6 },
            EstimatorKind::Image,
        )
    };
    assert_eq!(l_model_mismatch_volumes(), 3);
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    run(&mut wd, &mut ls, 1000, MotionMode::Rcm, &c, still);
    // Two refusals, a usable result, two more: never three in a row.
    for (seq, usable) in [(1, false), (2, false), (3, true), (4, false), (5, false)] {
        let at = ls.time - 0.05;
        wd.on_perception(&if usable { tip_result(seq, at, tip_o) } else { mismatch(seq, at) });
        let s = ls.tick(&mut wd, still(ls.time), MotionMode::Rcm, &c);
        assert!(!s.tripped, "volume {seq}: {:?}", wd.latched_trip());
    }
    wd.on_perception(&mismatch(6, ls.time - 0.05));
    let s = ls.tick(&mut wd, still(ls.time), MotionMode::Rcm, &c);
    let trip = wd.latched_trip().cloned();
    assert_eq!(s.latched.map(|t| t.requirement), Some(RequirementId::Consist), "{trip:?}");
    assert!(trip.is_some_and(|t| t.message.contains("not perception's model")));
}

fn l_model_mismatch_volumes() -> u32 {
    safety::Limits::builtin().safety.model_mismatch_volumes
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
