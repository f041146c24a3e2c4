//! The command-line tool's layer: every clap type and every `anyhow` error of the root package.
//! The libraries below it return typed errors; this layer adds the file, flag and context a
//! user needs and turns outcomes into exit codes.

pub mod args;
pub mod bench;
pub mod calibration;
pub mod campaign;
pub mod detector;
pub mod exit_status;
pub mod link_bench;
pub mod perception;
pub mod realtime_run;
pub mod recording_glue;
pub mod reperceive;
pub mod report;
pub mod robot;
pub mod robot_server;
pub mod run;
pub mod support;

use anyhow::Result;
use args::{CampaignMerge, Cli, Command, LogFormat};
use exit_status::ExitStatus;
use support::{load_limits, load_robot};

/// The tracing subscriber on stderr, in the format and at the level the flags ask for.
fn init_logging(cli: &Cli) {
    let default = if matches!(cli.command, Command::Campaign(_)) { "error" } else { "warn" };
    let filter =
        tracing_subscriber::EnvFilter::try_new(cli.log_level.as_deref().unwrap_or(default)).unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    if cli.log_format == LogFormat::Json {
        builder.json().init();
    } else {
        builder.init();
    }
}

/// Run the command `cli` names; its outcome as the process's exit status.
pub fn dispatch(cli: Cli) -> Result<ExitStatus> {
    init_logging(&cli);
    let robot = load_robot(cli.robot.as_deref())?;
    let limits = load_limits(cli.limits.as_deref())?;
    match cli.command {
        Command::Kin(command) => robot::kin_cli(command, &robot)?,
        Command::Pivot(args) => robot::pivot_cli(&args, &robot, &limits)?,
        Command::Run(args) => return crate::cli::run::run_cli(&args, &robot, &limits),
        Command::RobotServer(args) => crate::cli::robot_server::robot_server_cli(&args, &robot)?,
        Command::Campaign(c) => match c.merge {
            Some(CampaignMerge::Merge { dirs, out }) => crate::cli::campaign::merge_cli(&dirs, &out)?,
            Some(CampaignMerge::Status { dir }) => crate::cli::campaign::slurm::status_cli(&dir)?,
            None if c.args.slurm.slurm => crate::cli::campaign::slurm::submit_cli(&c.args, cli.robot.as_deref(), cli.limits.as_deref(), &robot, &limits)?,
            None => return crate::cli::campaign::run_campaign_cli(&c.args, &robot, &limits),
        },
        Command::SimVolume(a) => crate::cli::perception::sim_volume_cli(&a)?,
        Command::Perceive(a) => crate::cli::perception::perceive_cli(&a)?,
        Command::CalibrateOct(a) => crate::cli::calibration::calibrate_oct_cli(&a)?,
        Command::Calibrate(a) => crate::cli::calibration::calibrate_cli(&a, &limits)?,
        Command::Replay { file, verify, svg } => return crate::cli::run::replay_cli(&file, verify, svg.as_deref(), &robot, &limits),
        Command::Reperceive { file, out, needle } => crate::cli::reperceive::reperceive_cli(&file, out.as_deref(), needle.map(args::BuiltinNeedle::name))?,
        Command::Report(args) => crate::cli::report::run_report_cli(&args)?,
        Command::TrainDetector(args) => crate::cli::detector::train_detector_cli(&args)?,
        Command::Bench(command) => bench::bench_cli(command, &robot, &limits)?,
    }
    Ok(ExitStatus::Done)
}
