//! `subretinal kin` (the robot's forward and inverse kinematics) and `subretinal pivot` (the
//! thesis's RCM pivot experiment, Fig. 2.7).

use super::args::{KinCommand, PivotArgs};
use super::support::parse_vector;
use crate::bail_input;
use anyhow::{Context, Result};
use nalgebra::Vector3;

/// `subretinal kin fk|ik`.
pub fn kin_cli(command: KinCommand, robot: &devices::RobotParams) -> Result<()> {
    match command {
        KinCommand::Fk { motors, json } => {
            let m = parse_vector::<5>(&motors).context("--motors expects a1,a2,b1,b2,s in metres")?;
            let q = devices::MotorVector::from(m);
            if !robot.within_travel(&q) {
                bail_input!(
                    "--motors {motors}: outside the motor travel (a1..b2 in [{}, {}] m, s in [{}, {}] m)",
                    robot.motors.travel_min,
                    robot.motors.travel_max,
                    robot.motors.slider_min,
                    robot.motors.slider_max
                );
            }
            let pose = devices::RobotGeometry::from_params(robot).forward(&q);
            if json {
                let out = serde_json::json!({ "tip": pose.tip.as_slice(), "base": pose.base.as_slice(), "axis": pose.axis.as_slice() });
                println!("{}", serde_json::to_string_pretty(&out)?);
            } else {
                let mm = |v: &Vector3<f64>| format!("({:.4}, {:.4}, {:.4}) mm", v.x * 1e3, v.y * 1e3, v.z * 1e3);
                println!("tip   {}", mm(&pose.tip));
                println!("base  {}", mm(&pose.base));
                println!("axis  ({:.6}, {:.6}, {:.6})", pose.axis.x, pose.axis.y, pose.axis.z);
            }
        }
        KinCommand::Ik { tip, axis, json } => {
            let t = Vector3::from(parse_vector::<3>(&tip).context("--tip expects x,y,z in metres")?);
            let a = Vector3::from(parse_vector::<3>(&axis).context("--axis expects ux,uy,uz")?);
            let q = devices::RobotGeometry::from_params(robot).inverse(&t, &a).context("no inverse-kinematics solution")?;
            if json {
                println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "motors": q.as_slice() }))?);
            } else {
                for (name, v) in devices::kinematics::MOTOR_NAMES.iter().zip(q.iter()) {
                    println!("{name:>2} = {:.6} mm", v * 1e3);
                }
            }
        }
    }
    Ok(())
}

/// `subretinal pivot`.
pub fn pivot_cli(args: &PivotArgs, robot: &devices::RobotParams, limits: &safety::Limits) -> Result<()> {
    let settings = crate::pivot::PivotSettings {
        lambda: args.lambda,
        angle_deg: args.angle,
        speed_deg_s: args.speed,
        rate_hz: args.rate.unwrap_or(limits.control.rate_hz),
        seed: args.seed,
    };
    let report = crate::pivot::run_pivot(&settings, robot, limits)?;
    if let Some(path) = &args.csv {
        crate::pivot::write_csv(&report, path).with_context(|| format!("writing {}", path.display()))?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "pivot {:.1} deg at {:.1} deg/s about the RCM at lambda {:.2}, control loop {:.1} Hz, {:.2} s simulated",
            report.angle_deg, report.speed_deg_s, report.lambda, report.rate_hz, report.duration_s
        );
        println!("d_rcm: max {:.2} um, mean {:.2} um, p95 {:.2} um", report.max_d_rcm_um, report.mean_d_rcm_um, report.p95_d_rcm_um);
        if let Some(path) = &args.csv {
            println!("time series: {}", path.display());
        }
    }
    Ok(())
}
