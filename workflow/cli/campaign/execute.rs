//! One planned run: configured from the campaign's base, run in simulated time (over the
//! loopback robot link when it asks for one), judged, and turned into its results row.

use super::{loopback, PlannedRun};
use crate::campaign::bounds::{BoundLimits, BoundsSink, MotionEffect, Trajectory};
use crate::campaign::faults::{FaultCatalogue, Trigger};
use crate::campaign::judge::Effect;
use crate::campaign::judge::{judge, Judgement};
use crate::control_core::procedure::{run_procedure, run_procedure_with, RunConfig, RunMode, RunSummary};
use crate::report::inputs::{CampaignRow, RowVerdict, Trigger as RowTrigger};
use anyhow::Result;
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, OnceLock};

/// Fault-free twin trajectories by (scenario, seed), computed once and shared by a campaign's
/// workers: every faulted run is compared with the twin of its scenario and seed.
#[derive(Default)]
pub struct TwinTrajectories {
    runs: Mutex<BTreeMap<(Option<String>, u64), Arc<OnceLock<Result<Arc<Trajectory>, String>>>>>,
}

impl TwinTrajectories {
    fn get(&self, scenario: &Option<String>, seed: u64, compute: impl FnOnce() -> Result<Trajectory>) -> Result<Arc<Trajectory>> {
        let cell = {
            let mut runs = self.runs.lock().map_err(|_| anyhow::anyhow!("twin cache poisoned"))?;
            runs.entry((scenario.clone(), seed)).or_default().clone()
        };
        cell.get_or_init(|| compute().map(Arc::new).map_err(|e| format!("{e:#}"))).clone().map_err(|e| anyhow::anyhow!("fault-free twin run: {e}"))
    }
}

/// The run configuration, referee limits and control period of a planned run.
fn configure(run: &PlannedRun, base: &RunConfig) -> Result<(RunConfig, BoundLimits, f64)> {
    let mut config = base.clone();
    if let Some(s) = &run.scenario {
        let (scenario, path, _) = crate::cli::run::load_scenario(Some(s))?;
        config.scenario = scenario;
        config.scenario_path = path;
    }
    config.seed = run.seed;
    config.faults = run.fault.iter().cloned().collect();
    let rate = config.scenario.control_rate_hz.unwrap_or(config.limits.control.rate_hz);
    let period = 1.0 / rate;
    let sc = &config.scenario;
    let target = devices::EyeModel::new(sc.eye_params(&config.eye), config.seed).target_on_ilm();
    let limits =
        BoundLimits::new(&config.limits, &config.robot, sc.target_depth_um * 1e-6, sc.depth_tolerance_um * 1e-6, period, [target.x, target.y, target.z]);
    Ok((config, limits, period))
}

/// The smallest difference of the needle's motion the encoders resolve (m): the tip's travel for
/// one count on every motor, twice (a motor held by its PID dithers within a count, in the
/// faulted run and in its twin alike). A stalled motor's missing dither is no motion.
fn motion_resolution(robot: &devices::RobotParams) -> f64 {
    let geometry = devices::kinematics::RobotGeometry::from_params(robot);
    let home = devices::kinematics::MotorVector::from_row_slice(&robot.home.motors);
    let lever: f64 = geometry.jacobian_tip(&home).column_iter().map(|c| c.norm()).sum();
    2.0 * robot.motors.encoder_resolution * lever
}

/// The most cycles a run of `scenario` can take: every phase that moves the robot at its
/// timeout (the operator's approval is not a cycle count in lockstep runs).
fn trajectory_capacity(scenario: &crate::scenario::Scenario, period: f64) -> usize {
    let t = &scenario.timeouts;
    let seconds = t.approach_s + t.trocar_registration_s + t.rcm_s + t.calibration_s + t.insertion_s + t.hold_s + t.retract_s;
    (seconds / period).ceil().min(1e8) as usize
}

/// Run one planned run and judge it; a faulted run is compared with its fault-free twin.
pub fn execute(run: &PlannedRun, base: &RunConfig, catalogue: &FaultCatalogue, twins: &TwinTrajectories) -> Result<(RunSummary, Judgement)> {
    let (config, limits, period) = configure(run, base)?;
    let sink = BoundsSink::new(limits, None);
    let cycles = trajectory_capacity(&config.scenario, period);
    let sink = if run.fault.is_some() { sink.keeping_trajectory(cycles) } else { sink };
    let (link, network) = match run.robot_link {
        true => {
            let rate = 1.0 / period;
            let (link, network) = loopback::LoopbackLink::start(&config.robot, run.seed, rate)?;
            (Some(link), Some(network))
        }
        false => (None, None),
    };
    let outcome = run_procedure_with(&config, &sink, &mut |_| true, &mut |_| false, RunMode::LOCKSTEP, network)?;
    let link_report = link.map(loopback::LoopbackLink::finish).transpose()?;
    let activated = outcome.engine.faults.fired.first().map(|(_, t)| *t);
    let def = run.fault_definition(catalogue);
    let bounds = sink.finish();
    let (effect, envelope_exit) = match &run.fault {
        None => (None, None),
        Some(_) => {
            let twin = twins.get(&run.scenario, run.seed, || {
                let nominal = RunConfig { faults: Vec::new(), ..config.clone() };
                let twin_sink = BoundsSink::new(limits, None).keeping_trajectory(cycles);
                run_procedure(&nominal, &twin_sink, &mut |_| true, &mut |_| false)?;
                Ok(twin_sink.take_trajectory())
            })?;
            let trajectory = sink.take_trajectory();
            let resolution = motion_resolution(&config.robot);
            let effect = trajectory.effect_against(&twin, resolution);
            let exit = match effect {
                MotionEffect::From(t) => trajectory.envelope_exit(&twin, resolution, t),
                MotionEffect::Latent => None,
            };
            (Some(effect), exit)
        }
    };
    let effect = Effect { motion: effect, envelope_exit };
    let mut judgement = judge(&outcome.summary, bounds, def.as_ref().map(|d| (d, activated)), effect, period, config.scenario.depth_tolerance_um);
    if let Some(failure) = link_report.as_ref().and_then(loopback::LinkRunReport::failure) {
        judgement.pass = false;
        judgement.latent = false;
        judgement.reason = Some(judgement.reason.map_or(failure.clone(), |r| format!("{r}; {failure}")));
    }
    Ok((outcome.summary, judgement))
}

pub(crate) fn row(run: &PlannedRun, summary: &RunSummary, j: &Judgement, catalogue: &FaultCatalogue) -> CampaignRow {
    let def = run.fault_definition(catalogue);
    CampaignRow {
        case_id: run.case_id.clone(),
        fault: run.fault.as_ref().map(|f| f.id.as_str().to_string()),
        params: run.fault.as_ref().map(|f| serde_json::to_value(f.params).unwrap_or_default()).unwrap_or(serde_json::Value::Null),
        trigger: run.fault.as_ref().map(|f| match &f.trigger {
            Trigger::Time { t } => RowTrigger::Time { t_s: *t },
            Trigger::Phase { phase, after } => RowTrigger::Phase { phase: phase.clone(), offset_s: Some(*after) },
        }),
        seed: run.seed,
        detected: j.detected,
        detecting_requirement: j.detecting_requirement.map(|r| r.as_str().to_string()),
        expected_requirement: def.as_ref().and_then(|d| d.detected_by.first()).map(|r| r.as_str().to_string()),
        latency_cycles: j.latency_cycles,
        latency_ms: j.latency_ms,
        max_latency_ms: def.as_ref().map(|d| d.max_latency_ms),
        safe_state_reached: j.safe_state_reached,
        peak_d_rcm_um: j.bounds.peak_d_rcm * 1e6,
        peak_depth_um: j.bounds.peak_depth * 1e6,
        peak_tip_speed_mm_s: j.bounds.peak_tip_speed * 1e3,
        verdict: if j.pass {
            RowVerdict::Pass
        } else if j.latent {
            RowVerdict::Latent
        } else {
            RowVerdict::Fail
        },
        effect_onset_s: match j.effect {
            Some(MotionEffect::From(t)) => Some(t),
            _ => None,
        },
        reason: j.reason.clone().or_else(|| {
            if summary.outcome == crate::control_core::procedure::Outcome::Done || run.fault.is_some() {
                None
            } else {
                summary.abort_reason.clone()
            }
        }),
        digest: Some(summary.digest.clone()),
    }
}
