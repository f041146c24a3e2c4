//! `subretinal run`: an autonomous procedure on the built-in simulator in deterministic
//! lockstep time (SPEC §7): approach the trocar in free motion, register the RCM point, and
//! pivot and advance under RCM control until the tip is above the target.

use crate::control::{ControlInput, ControlTelemetry, Controller, ControllerConfig};
use crate::planner::{plan_advance, plan_pivot_towards, plan_pose, Arrival, PlannerLimits, PoseGoal};
use anyhow::{Context, Result};
use devices::{EyeModel, EyeParams, MotionMode, RobotGeometry, RobotParams, SimRobot};
use nalgebra::{Isometry3, Point3, Vector3};
use safety::Limits;
use serde::Serialize;
use sha2::{Digest, Sha256};
use std::path::PathBuf;

#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Seed of the simulated eye, motors and noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output directory for summary.json.
    #[arg(long, default_value = "out/run")]
    pub out: PathBuf,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PhaseRecord {
    pub name: String,
    pub start_s: f64,
    pub end_s: f64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RunSummary {
    pub outcome: String,
    pub seed: u64,
    pub phases: Vec<PhaseRecord>,
    pub max_d_rcm_um: f64,
    pub max_tip_speed_mm_s: f64,
    pub final_height_above_ilm_um: f64,
    pub simulated_s: f64,
    pub cycles: u64,
    pub digest: String,
}

/// The lockstep world: the simulated robot and eye, and the controller driving them.
struct Lockstep {
    robot: SimRobot,
    controller: Controller,
    geometry: RobotGeometry,
    mount: Isometry3<f64>,
    time: f64,
    cycles: u64,
    digest: Sha256,
    max_d_rcm: f64,
    max_tip_speed: f64,
    last_tip: Option<Vector3<f64>>,
}

impl Lockstep {
    fn cycle(&mut self, input: &ControlInput) -> ControlTelemetry {
        let period = self.controller.config.period;
        let state = self.robot.sample_state();
        let (command, telemetry) = self.controller.cycle(self.time, &state, input);
        for v in command.setpoint.iter() {
            self.digest.update(v.to_le_bytes());
        }
        // A rejected command leaves the previous setpoint in force, as on hardware.
        let _ = self.robot.apply_command(&command);
        self.robot.advance(period);
        self.time += period;
        self.cycles += 1;
        self.max_d_rcm = self.max_d_rcm.max(telemetry.d_rcm);
        let tip = self.geometry.forward(&state.encoders).tip;
        if let Some(last) = self.last_tip {
            self.max_tip_speed = self.max_tip_speed.max((tip - last).norm() / period);
        }
        self.last_tip = Some(tip);
        telemetry
    }

    fn reference_pose(&self) -> devices::NeedlePose {
        self.geometry.forward(&self.controller.reference())
    }

    fn to_robot(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.mount.inverse_transform_point(&Point3::from(*p)).coords
    }

    fn to_world(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.mount.transform_point(&Point3::from(*p)).coords
    }

    fn vector_to_robot(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.mount.inverse_transform_vector(v)
    }
}

/// Run the procedure; `max_seconds` bounds each phase.
pub fn simulate(robot_params: &RobotParams, limits: &Limits, eye_params: &EyeParams, seed: u64) -> Result<RunSummary> {
    let geometry = RobotGeometry::from_params(robot_params);
    let eye = EyeModel::new(eye_params.clone(), seed);
    let config = ControllerConfig::from_limits(limits);
    let home = robot_params.home_motors();
    let mut world = Lockstep {
        robot: SimRobot::new(robot_params.clone(), seed),
        controller: Controller::new(geometry, config, home),
        geometry,
        mount: robot_params.mount_pose(),
        time: 0.0,
        cycles: 0,
        digest: Sha256::new(),
        max_d_rcm: 0.0,
        max_tip_speed: 0.0,
        last_tip: None,
    };
    let free = PlannerLimits {
        translation_speed: limits.speed.tip_outside,
        translation_accel: limits.accel.translation,
        rotation_speed: limits.rotation_speed(),
        rotation_accel: limits.rotation_accel(),
    };
    let inside = PlannerLimits { translation_speed: limits.speed.tip_inside, ..free };
    let arrival = Arrival { position: 0.5e-6, angle: 1e-5 };
    let mut phases = Vec::new();
    let phase_timeout = 120.0;

    // Approach: free motion to the trocar entrance, axis along the trocar's inward normal.
    let start = world.time;
    world.controller.set_mode(MotionMode::Free);
    let goal = PoseGoal { tip: world.to_robot(&eye.trocar()), axis: world.vector_to_robot(&eye.trocar_axis()) };
    let pre_entry = PoseGoal { tip: goal.tip - goal.axis * 2e-3, axis: goal.axis };
    for g in [pre_entry, goal] {
        loop {
            let (m, done) = plan_pose(&world.reference_pose(), &g, &free, &arrival);
            if done {
                break;
            }
            world.cycle(&ControlInput { m, slider_speed: 0.0 });
            anyhow::ensure!(world.time - start < phase_timeout, "approach timed out");
        }
    }
    settle(&mut world, 0.2);
    phases.push(PhaseRecord { name: "approach".into(), start_s: start, end_s: world.time });

    // Trocar registration: x_rcm at the tip, λ = 1.
    let start = world.time;
    let rcm = world.controller.register_rcm_at_tip();
    world.controller.set_mode(MotionMode::Rcm);
    phases.push(PhaseRecord { name: "trocar_registration".into(), start_s: start, end_s: world.time });

    // RCM: advance through the trocar, pivot to aim at the target, advance until above it.
    let start = world.time;
    let entry_depth = 3e-3;
    advance_by(&mut world, entry_depth, &inside, start, phase_timeout)?;
    let target_w = eye.target_on_ilm();
    let aim = world.to_robot(&target_w);
    loop {
        let (m, remaining) = plan_pivot_towards(&world.reference_pose(), &rcm, &aim, &inside);
        if remaining < 1e-5 {
            break;
        }
        world.cycle(&ControlInput { m, slider_speed: 0.0 });
        anyhow::ensure!(world.time - start < phase_timeout, "pivot timed out");
    }
    settle(&mut world, 0.1);
    // Stand off 150 µm above the ILM along the needle.
    let pose = world.reference_pose();
    let inward_normal = world.vector_to_robot(&target_w.normalize());
    let cos_incidence = pose.axis.dot(&inward_normal).abs().max(0.2);
    let standoff = 150e-6 / cos_incidence;
    let remaining = (aim - pose.tip).dot(&pose.axis) - standoff;
    advance_by(&mut world, remaining, &inside, start, phase_timeout)?;
    settle(&mut world, 0.2);
    phases.push(PhaseRecord { name: "rcm".into(), start_s: start, end_s: world.time });

    let encoders = world.robot.encoder_reading();
    let tip_w = world.to_world(&world.geometry.forward(&encoders).tip);
    let height = -eye.depth_below_ilm(&tip_w);
    Ok(RunSummary {
        outcome: "done".into(),
        seed,
        phases,
        max_d_rcm_um: world.max_d_rcm * 1e6,
        max_tip_speed_mm_s: world.max_tip_speed * 1e3,
        final_height_above_ilm_um: height * 1e6,
        simulated_s: world.time,
        cycles: world.cycles,
        digest: format!("{:x}", world.digest.finalize()),
    })
}

fn advance_by(world: &mut Lockstep, distance: f64, limits: &PlannerLimits, start: f64, timeout: f64) -> Result<()> {
    let origin = world.reference_pose().tip;
    loop {
        let pose = world.reference_pose();
        let travelled = (pose.tip - origin).dot(&pose.axis);
        let remaining = distance - travelled;
        if remaining.abs() < 0.5e-6 {
            return Ok(());
        }
        world.cycle(&ControlInput { m: plan_advance(remaining, limits), slider_speed: 0.0 });
        anyhow::ensure!(world.time - start < timeout, "advance timed out");
    }
}

fn settle(world: &mut Lockstep, seconds: f64) {
    let n = (seconds / world.controller.config.period).round() as u64;
    for _ in 0..n {
        world.cycle(&ControlInput::default());
    }
}

/// The `run` subcommand.
pub fn run_cli(args: &RunArgs, robot: &RobotParams, limits: &Limits) -> Result<()> {
    let eye = EyeParams::builtin();
    let wall = std::time::Instant::now();
    let summary = simulate(robot, limits, &eye, args.seed)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let path = args.out.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)?).with_context(|| format!("writing {}", path.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!("run: {} (seed {}), {:.2} s simulated in {:.2} s wall", summary.outcome, summary.seed, summary.simulated_s, wall.elapsed().as_secs_f64());
        for p in &summary.phases {
            println!("  {:<22} {:>8.3} s .. {:>8.3} s", p.name, p.start_s, p.end_s);
        }
        println!("  max d_rcm            {:>8.2} um", summary.max_d_rcm_um);
        println!("  max tip speed        {:>8.3} mm/s", summary.max_tip_speed_mm_s);
        println!("  tip above the ILM    {:>8.1} um", summary.final_height_above_ilm_um);
        println!("  summary              {}", path.display());
    }
    Ok(())
}
