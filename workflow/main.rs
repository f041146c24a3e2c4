//! The `subretinal` command-line tool.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use nalgebra::Vector3;
use std::path::PathBuf;
use subretinal::bail_input;
use subretinal::cli_support::{load_limits, load_robot, parse_vector};
use subretinal::exit_status::ExitStatus;

#[derive(Parser)]
#[command(name = "subretinal", version, about = "Robot-assisted subretinal injection: simulator, control, safety and evidence")]
struct Cli {
    /// Robot parameters (default: the built-in specs/robot.toml).
    #[arg(long, global = true)]
    robot: Option<PathBuf>,
    /// Control and safety limits (default: the built-in specs/limits.toml).
    #[arg(long, global = true)]
    limits: Option<PathBuf>,
    /// Log format on stderr.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Human)]
    log_format: LogFormat,
    /// Log level (error, warn, info, debug, trace) or a tracing filter; default warn (error for
    /// campaigns, whose runs trip on purpose).
    #[arg(long, global = true)]
    log_level: Option<String>,
    #[command(subcommand)]
    command: Command,
}

/// How the log lines on stderr are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LogFormat {
    Human,
    Json,
}

#[derive(Subcommand)]
enum Command {
    /// Robot kinematics: forward and inverse.
    #[command(subcommand)]
    Kin(KinCommand),
    /// The thesis's RCM pivot experiment (Fig. 2.7) on the simulated robot.
    Pivot(PivotArgs),
    /// A full autonomous run on the built-in simulator.
    Run(subretinal::run::RunArgs),
    /// The simulated robot in its own process behind the wire protocol (docs/protocol.md).
    RobotServer(subretinal::robot_server::RobotServerArgs),
    /// A fault-injection campaign; `--slurm` submits it to a Slurm cluster as a job array,
    /// `campaign merge DIR...` joins shards, `campaign status DIR` shows a submitted one.
    Campaign(CampaignCommand),
    /// Render a simulated OCT volume (NIfTI + sidecar JSON with ground truth).
    SimVolume(subretinal::perception_cli::SimVolumeArgs),
    /// Localize the needle and its tip depth in a volume file.
    Perceive(subretinal::perception_cli::PerceiveArgs),
    /// OCT galvanometer-distortion calibration from a flat glass-slide scan (Eq. 4.1).
    CalibrateOct(subretinal::calibration_cli::CalibrateOctArgs),
    /// Marker-free hand-eye calibration on the simulator (thesis Ch. 4).
    Calibrate(subretinal::calibration_cli::CalibrateArgs),
    /// Summarise a recording: timeline, trips, final depth; `--verify` re-runs its scenario and
    /// seed and compares digests.
    Replay {
        file: PathBuf,
        #[arg(long)]
        verify: bool,
        /// Also draw the run's summary plot (depth and d_rcm against time, phases shaded) into
        /// this SVG file, as `run` writes summary.svg.
        #[arg(long, value_name = "FILE")]
        svg: Option<PathBuf>,
    },
    /// Run the perception pipeline again on a recording's OCT volumes (`run --record-volumes`)
    /// and compare with the estimates it recorded: identical on the same commit; otherwise a
    /// per-volume table of the changes (tip, depth, rejections) and, with --out, a plot. Given a
    /// folder of NIfTI scans (with their sidecars, and optional NAME.scan.json scan metadata),
    /// runs the pipeline on them in file-name order through the OCT replay and prints a table.
    Reperceive {
        /// A recording (run.mcap), or a folder of *.nii / *.nii.gz scans.
        file: PathBuf,
        /// Write reperceive.md (every volume) and reperceive.svg (depth against time) here.
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Perceive with this needle model instead of the run's (30g, 41g, microcannula).
        #[arg(long)]
        needle: Option<String>,
    },
    /// The safety-case evidence report for this commit (HTML, Markdown, JSON, GSN YAML).
    Report(subretinal::cli::report::ReportArgs),
    /// Benchmarks (see BENCHMARKS.md).
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
struct CampaignCommand {
    #[command(subcommand)]
    merge: Option<CampaignMerge>,
    #[command(flatten)]
    args: subretinal::campaign::CampaignArgs,
}

#[derive(Subcommand)]
enum CampaignMerge {
    /// Merge shard results (DIR/results.json each) into --out.
    Merge {
        dirs: Vec<PathBuf>,
        #[arg(long, default_value = "out/campaign")]
        out: PathBuf,
    },
    /// Progress of a campaign submitted with `--slurm --out DIR`, and its table once merged.
    Status { dir: PathBuf },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Run time of one RCM step (Algorithm 1) along a pivot: median, p99, max.
    Rcm {
        #[arg(long, default_value_t = 200_000)]
        steps: u64,
        #[arg(long)]
        json: bool,
    },
    /// Run time of one watchdog tick (all monitors) on a pivot's encoder stream: median, p99, max.
    Watchdog {
        #[arg(long, default_value_t = 200_000)]
        ticks: u64,
        #[arg(long)]
        json: bool,
    },
    /// One whole engine cycle held still, in-line and through the orchestra's channels:
    /// median/p99/max time and allocations on the control thread.
    Engine {
        #[arg(long, default_value_t = 100_000)]
        cycles: u64,
        #[arg(long)]
        json: bool,
    },
    /// Perception accuracy on the OCT simulator's volumes: Table 3.1, Table 5.1 / Eq. 5.7, the
    /// noise curve (Fig. 4.11) and unusable volumes, as Markdown, JSON and SVG.
    Perception(subretinal::perception_cli::BenchPerceptionArgs),
    /// The robot link on loopback: round trip p50/p99/p99.9, late or lost exchanges at the
    /// control rate, bytes per cycle (a robot server thread and the client adapter).
    Link {
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// Exchanges per second (default: the control rate of the limits file).
        #[arg(long)]
        rate: Option<f64>,
        #[arg(long)]
        json: bool,
    },
    /// The control thread at the control rate against the wall clock: wake-up latency
    /// p50/p99/p99.9/max, missed deadlines, allocations in the loop.
    Realtime {
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// Render and localize OCT volumes beside the loop (perception at its real-time-layout
        /// priority and CPUs), as in `run --realtime`.
        #[arg(long)]
        with_load: bool,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum KinCommand {
    /// Motors (m) → tip, base and unit axis in frame R (m).
    Fk {
        /// a1,a2,b1,b2,s in metres.
        #[arg(long, allow_hyphen_values = true)]
        motors: String,
        #[arg(long)]
        json: bool,
    },
    /// Tip position and needle axis in frame R → motors (m).
    Ik {
        /// x,y,z in metres.
        #[arg(long, allow_hyphen_values = true)]
        tip: String,
        /// ux,uy,uz (normalised internally), base → tip.
        #[arg(long, allow_hyphen_values = true)]
        axis: String,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
struct PivotArgs {
    /// RCM position along the needle (1 = at the tip).
    #[arg(long, default_value_t = 1.0)]
    lambda: f64,
    /// Total pivot angle (deg), swept ±angle/2.
    #[arg(long, default_value_t = 30.0)]
    angle: f64,
    /// Angular speed (deg/s).
    #[arg(long, default_value_t = 10.0)]
    speed: f64,
    /// Control-loop rate (Hz); default from the limits file. The thesis's 15 ms loop is 66.67 Hz.
    #[arg(long)]
    rate: Option<f64>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long)]
    json: bool,
    /// Write the 1 ms time series (t_s, angle_deg, d_rcm_um, lambda) here.
    #[arg(long)]
    csv: Option<PathBuf>,
}

#[global_allocator]
static ALLOCATOR: subretinal::alloc_count::CountingAllocator = subretinal::alloc_count::CountingAllocator;

fn main() {
    let cli = Cli::parse();
    let status = match dispatch(cli) {
        Ok(status) => status,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitStatus::of_error(&e)
        }
    };
    std::process::exit(status.code());
}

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

fn dispatch(cli: Cli) -> Result<ExitStatus> {
    init_logging(&cli);
    let robot = load_robot(cli.robot.as_deref())?;
    let limits = load_limits(cli.limits.as_deref())?;
    match cli.command {
        Command::Kin(command) => kin_cli(command, &robot)?,
        Command::Pivot(args) => pivot_cli(&args, &robot, &limits)?,
        Command::Run(args) => return subretinal::run::run_cli(&args, &robot, &limits),
        Command::RobotServer(args) => subretinal::robot_server::robot_server_cli(&args, &robot)?,
        Command::Campaign(c) => match c.merge {
            Some(CampaignMerge::Merge { dirs, out }) => subretinal::campaign::merge_cli(&dirs, &out)?,
            Some(CampaignMerge::Status { dir }) => subretinal::campaign::slurm::status_cli(&dir)?,
            None if c.args.slurm.slurm => subretinal::campaign::slurm::submit_cli(&c.args, cli.robot.as_deref(), cli.limits.as_deref(), &robot, &limits)?,
            None => return subretinal::campaign::run_campaign_cli(&c.args, &robot, &limits),
        },
        Command::SimVolume(a) => subretinal::perception_cli::sim_volume_cli(&a)?,
        Command::Perceive(a) => subretinal::perception_cli::perceive_cli(&a)?,
        Command::CalibrateOct(a) => subretinal::calibration_cli::calibrate_oct_cli(&a)?,
        Command::Calibrate(a) => subretinal::calibration_cli::calibrate_cli(&a, &limits)?,
        Command::Replay { file, verify, svg } => return subretinal::run::replay_cli(&file, verify, svg.as_deref(), &robot, &limits),
        Command::Reperceive { file, out, needle } => subretinal::reperceive::reperceive_cli(&file, out.as_deref(), needle.as_deref())?,
        Command::Report(args) => subretinal::cli::report::run_report_cli(&args)?,
        Command::Bench(command) => bench_cli(command, &robot, &limits)?,
    }
    Ok(ExitStatus::Done)
}

/// `subretinal kin fk|ik`.
fn kin_cli(command: KinCommand, robot: &devices::RobotParams) -> Result<()> {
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
            let pose = devices::RobotGeometry::from_params(&robot).forward(&q);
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
            let q = devices::RobotGeometry::from_params(&robot).inverse(&t, &a).context("no inverse-kinematics solution")?;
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
fn pivot_cli(args: &PivotArgs, robot: &devices::RobotParams, limits: &safety::Limits) -> Result<()> {
    let settings = subretinal::pivot::PivotSettings {
        lambda: args.lambda,
        angle_deg: args.angle,
        speed_deg_s: args.speed,
        rate_hz: args.rate.unwrap_or(limits.control.rate_hz),
        seed: args.seed,
    };
    let report = subretinal::pivot::run_pivot(&settings, &robot, &limits)?;
    if let Some(path) = &args.csv {
        subretinal::pivot::write_csv(&report, path).with_context(|| format!("writing {}", path.display()))?;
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

/// `subretinal bench …`.
fn bench_cli(command: BenchCommand, robot: &devices::RobotParams, limits: &safety::Limits) -> Result<()> {
    match command {
        BenchCommand::Rcm { steps, json } => {
            let t = subretinal::bench::bench_rcm_step(&robot, &limits, steps.max(1));
            if json {
                println!("{}", serde_json::to_string_pretty(&t)?);
            } else {
                println!(
                    "RCM step over {} steps: median {:.2} us, p99 {:.2} us, max {:.2} us, {:.2} Newton iterations on average",
                    t.steps, t.median_us, t.p99_us, t.max_us, t.mean_iterations
                );
            }
        }
        BenchCommand::Watchdog { ticks, json } => {
            let t = subretinal::bench::bench_watchdog_tick(&robot, &limits, ticks.max(1));
            if json {
                println!("{}", serde_json::to_string_pretty(&t)?);
            } else {
                println!("watchdog tick over {} ticks: median {:.2} us, p99 {:.2} us, max {:.2} us", t.steps, t.median_us, t.p99_us, t.max_us);
            }
        }
        BenchCommand::Engine { cycles, json } => {
            let rows = subretinal::bench::bench_engine_cycles(cycles.max(1)).context("bench engine")?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                for r in rows {
                    println!(
                        "engine cycle, {:<12} over {} cycles: median {:.2} us, p99 {:.2} us, max {:.1} us, {} allocations",
                        r.mode, r.cycles, r.median_us, r.p99_us, r.max_us, r.allocations
                    );
                }
            }
        }
        BenchCommand::Link { seconds, rate, json } => {
            if !(seconds > 0.0 && seconds <= 3600.0) {
                bail_input!("--seconds {seconds}: must be in (0, 3600]");
            }
            let rate = rate.unwrap_or(limits.control.rate_hz);
            if !(10.0..=10_000.0).contains(&rate) {
                bail_input!("--rate {rate}: must be in [10, 10000] Hz");
            }
            let r = subretinal::link_bench::bench_link(&robot, seconds, rate)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "robot link on loopback, {} exchanges at {:.0} Hz over {:.0} s (SCHED_FIFO {}):",
                    r.exchanges,
                    r.rate_hz,
                    r.seconds,
                    if r.sched_fifo { "on" } else { "not permitted" }
                );
                println!("  round trip p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us", r.p50_us, r.p99_us, r.p999_us, r.max_us);
                println!("  late or lost {} (reports arriving after their deadline {}), loop overruns {}", r.late_or_lost, r.late_reports, r.missed_periods);
                println!(
                    "  bytes per cycle: {:.1} out, {:.1} back; server executed {} commands, {} holds",
                    r.request_bytes_per_cycle, r.report_bytes_per_cycle, r.server_commands_executed, r.server_holds
                );
            }
        }
        BenchCommand::Perception(a) => subretinal::perception_cli::bench_perception_cli(&a)?,
        BenchCommand::Realtime { seconds, with_load, json } => {
            if !(seconds > 0.0 && seconds <= 3600.0) {
                bail_input!("--seconds {seconds}: must be in (0, 3600]");
            }
            let r = subretinal::bench::bench_realtime(&robot, &limits, seconds, with_load);
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                let s = &r.stats;
                println!(
                    "control thread at {:.0} Hz for {:.0} s ({} cycles, SCHED_FIFO {}):",
                    1e6 / s.period_us,
                    r.seconds,
                    s.cycles,
                    if s.sched_fifo { "on" } else { "not permitted" }
                );
                println!("  wake-up latency p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us", s.p50_us, s.p99_us, s.p999_us, s.max_us);
                println!(
                    "  missed deadlines {}, allocations in the loop {}, records {} received / {} dropped",
                    s.missed_deadlines, s.allocations_in_loop, r.records_received, r.records_dropped
                );
                println!("  max d_rcm {:.2} um", r.max_d_rcm_um);
                if let Some(volumes) = r.load_volumes {
                    println!("  beside it: {volumes} OCT volumes rendered and localized (SCHED_BATCH on CPUs {:?})", r.layout.background_cpus);
                }
                println!("  {}", r.layout.describe());
            }
        }
    }
    Ok(())
}
