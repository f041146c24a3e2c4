//! The hand-eye calibration phase (thesis Ch. 4): the needle tip localized in OCT volumes along a
//! micro-trajectory, the robot's tip at each, the transform between them, and the checks that the
//! eye did not move meanwhile.

use super::*;

/// Hand-eye calibration (SPEC §6, trajectory #1): 10 micro-steps of 20 µm across the needle
/// (X), back along it (Z, away from the retina) and across it (Y), under RCM, a volume after
/// each; `T_RO` by SVD (SVDT, Eq. 4.3) from the OCT tip estimates and the kinematic tips.
pub fn calibrate(engine: &mut Engine, above: AboveTarget) -> PhaseResult<HandEyeCalibration> {
    let _phase = engine.enter_phase("calibration");
    let start = engine.time;
    let timeout = engine.scenario.timeouts.calibration_s;
    let state = State::Calibration {};
    grant(engine, MotionMode::Rcm)?;
    let streaming = engine.perception.stream_volumes_every;
    engine.perception.stream_volumes_every = 0.0;
    let wall = std::time::Instant::now();
    let settings = engine.scenario.calibration;
    let captures = traverse(engine, state, start, timeout, settings.trajectory)?;
    let Captures { oct_points, robot_points, first_ilm, returned_ilm, captures, volumes } = captures;
    engine.perception.stream_volumes_every = streaming;
    let solution = match perception::handeye::solve(settings.method, &oct_points, &robot_points) {
        Ok(solution) => solution,
        Err(e) => {
            let reason = format!("hand-eye calibration ({}) from {} tip localizations failed: {e}", settings.method.name(), oct_points.len());
            engine.dispatch(Event::CalibrationRejected, &reason);
            return Err(interrupted(engine, &reason));
        }
    };
    let (t_ro, mean, max) = (solution.transform, solution.stats.mean, solution.stats.max);
    engine.calibration_record = Some(CalibrationRecord {
        method: settings.method,
        trajectory: settings.trajectory,
        captures,
        volumes,
        localized: oct_points.len(),
        simulated_s: engine.time - start,
        wall_s: wall.elapsed().as_secs_f64(),
        retina_drift_um: 0.0,
    });
    let eye_motion = safety::check_calibration_eye_motion(&engine.limits, first_ilm, returned_ilm);
    let retina_drift = match &eye_motion {
        Ok(drift) => *drift,
        Err(violation) => violation.measured,
    };
    if let Some(record) = engine.calibration_record.as_mut() {
        record.retina_drift_um = retina_drift * 1e6;
    }
    if let Err(violation) = eye_motion {
        return Err(refuse_calibration(engine, (mean, max), violation.measured, violation.limit, violation.message));
    }
    if let Err(violation) = safety::check_calibration(&engine.limits, mean, max) {
        let limits = &engine.limits.safety;
        let reason = format!(
            "hand-eye residual mean {:.1} um, max {:.1} um over the SR-CAL limits ({:.1} / {:.1} um): {}",
            mean * 1e6,
            max * 1e6,
            limits.calibration_max_mean * 1e6,
            limits.calibration_max_max * 1e6,
            violation.message
        );
        let limit = limits.calibration_max_mean;
        return Err(refuse_calibration(engine, (mean, max), mean, limit, reason));
    }
    engine.calibration_report = Some((mean, max, true));
    // `calibration.outliers` corrupts the calibration's localizations only: what it has not
    // injected by now never reaches the insertion's estimates.
    engine.perception.calibration_outliers_left = None;
    let calibration = HandEyeCalibration { registration: above.registration, t_ro, residual_mean: mean, residual_max: max };
    engine.adopt_hand_eye(&calibration);
    engine.dispatch(Event::CalibrationAccepted, "hand-eye calibration accepted");
    engine.dispatch(Event::PhaseDone(Phase::Calibration), "calibrated");
    Ok(calibration)
}

/// What the calibration's traversal captured: the OCT and robot tips of every localized
/// capture, the ILM height under the tip at the first capture and back at the same tip position,
/// and the volumes the captures took (repeats included).
struct Captures {
    oct_points: Vec<Vector3<f64>>,
    robot_points: Vec<Vector3<f64>>,
    first_ilm: Option<f64>,
    returned_ilm: Option<f64>,
    captures: usize,
    volumes: usize,
}

/// Micro-trajectory `trajectory` under RCM with a capture after each step, back to the start for
/// one more capture there (the eye-motion check), and out to the trajectory's end again.
fn traverse(engine: &mut Engine, state: State, start: f64, timeout: f64, trajectory: u8) -> PhaseResult<Captures> {
    let tuning = engine.tuning().calibration;
    let limits = PlannerLimits { translation_speed: tuning.translation_speed, ..engine.inside_limits() };
    let mut oct_points = Vec::new();
    let mut robot_points = Vec::new();
    // The ILM height under the tip at each capture: the retina must not move while the robot
    // is calibrated against the OCT (a moving eye means a moving patient).
    let mut ilm_heights: Vec<f64> = Vec::new();
    // A capture: up to `capture_attempts` volumes at one pose, until perception delivers a tip.
    // Returns the volumes it took.
    let capture = |engine: &mut Engine, oct: &mut Vec<Vector3<f64>>, robot: &mut Vec<Vector3<f64>>, ilm: &mut Vec<f64>| -> PhaseResult<usize> {
        engine.settle(state, tuning.capture_settle)?;
        let tip_r = engine.commanded_pose().tip;
        for attempt in 1..=tuning.capture_attempts as usize {
            engine.request_volume();
            if let Some(estimate) = engine.wait_for_estimate(state, start, timeout)? {
                if let (Some(tip_o), None) = (estimate.tip, &estimate.rejected) {
                    oct.push(tip_o);
                    robot.push(tip_r);
                    ilm.extend(estimate.ilm_z_at_tip);
                    return Ok(attempt);
                }
            }
        }
        Ok(tuning.capture_attempts as usize)
    };
    let mut volumes = capture(engine, &mut oct_points, &mut robot_points, &mut ilm_heights)?;
    // The micro-trajectory's steps in the needle frame: X forward, Z back along the needle
    // (away from the retina), Y across it.
    let path = micro_trajectory(trajectory, [1.0, 1.0, -1.0]).map_err(|e| interrupted(engine, &e.to_string()))?;
    for step in path.windows(2) {
        let delta = step[1] - step[0];
        let Some(component) = (0..3).max_by(|&i, &j| delta[i].abs().total_cmp(&delta[j].abs())) else { continue };
        engine.step_tip_along(state, start, timeout, component, delta[component], &limits)?;
        volumes += capture(engine, &mut oct_points, &mut robot_points, &mut ilm_heights)?;
    }
    // Back to the start, axis by axis, and one more volume there: at the same tip position the
    // ILM height must be what it was at the first capture unless the eye moved (the retina's
    // own shape cancels out).
    let excursion = path.last().copied().unwrap_or_default() - path[0];
    let first_ilm = ilm_heights.first().copied();
    // Perception stays required while the needle moves (SR-TIMING): a volume after each step,
    // not part of the calibration.
    let keep_seeing = |engine: &mut Engine| -> PhaseResult<()> {
        engine.request_volume();
        engine.wait_for_estimate(state, start, timeout).map(|_| ())
    };
    for component in [1usize, 2, 0] {
        if excursion[component].abs() < tuning.min_excursion {
            continue;
        }
        engine.step_tip_along(state, start, timeout, component, -excursion[component], &limits)?;
        keep_seeing(engine)?;
    }
    let before_return = ilm_heights.len();
    volumes += capture(engine, &mut oct_points, &mut robot_points, &mut ilm_heights)?;
    let returned_ilm = (ilm_heights.len() > before_return).then(|| ilm_heights[ilm_heights.len() - 1]);
    // And out to the trajectory's end again: the insertion starts from there, farther back along
    // the needle, so the image pipeline sees the needle above the retina in more volumes before
    // the puncture (from the stand-off itself half the seeds lost the tip after the puncture).
    for component in [0usize, 2, 1] {
        if excursion[component].abs() >= tuning.min_excursion {
            engine.step_tip_along(state, start, timeout, component, excursion[component], &limits)?;
            keep_seeing(engine)?;
        }
    }
    Ok(Captures { oct_points, robot_points, first_ilm, returned_ilm, captures: path.len() + 1, volumes })
}

/// SR-CAL refuses the calibration of residual (mean, max): the trip, the supervisor's
/// rejection, and the phase interrupted with `reason`.
fn refuse_calibration(engine: &mut Engine, (mean, max): (f64, f64), measured: f64, limit: f64, reason: String) -> Interrupted {
    engine.calibration_report = Some((mean, max, false));
    engine.raise_trip(safety::RequirementId::Cal, measured, limit, &reason);
    engine.dispatch(Event::CalibrationRejected, &reason);
    Interrupted { state: engine.state().name(), reason }
}
