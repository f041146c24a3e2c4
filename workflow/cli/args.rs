//! The command line's types: the subcommands, their flags and enumerated values (clap).

use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

/// The process's command line, parsed (clap prints help or a usage error and exits).
pub fn parse() -> Cli {
    Cli::parse()
}

#[derive(Parser)]
#[command(name = "subretinal", version, about = "Robot-assisted subretinal injection: simulator, control, safety and evidence")]
pub struct Cli {
    /// Robot parameters (default: the built-in specs/robot.toml).
    #[arg(long, global = true)]
    pub robot: Option<PathBuf>,
    /// Control and safety limits (default: the built-in specs/limits.toml).
    #[arg(long, global = true)]
    pub limits: Option<PathBuf>,
    /// Log format on stderr.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Human)]
    pub log_format: LogFormat,
    /// Log level (error, warn, info, debug, trace) or a tracing filter; default warn (error for
    /// campaigns, whose runs trip on purpose).
    #[arg(long, global = true)]
    pub log_level: Option<String>,
    #[command(subcommand)]
    pub command: Command,
}

/// A needle model built into the binary (`specs/needles/NAME.toml`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BuiltinNeedle {
    /// The straight 30G needle.
    #[value(name = "30g")]
    Gauge30,
    /// The flexible 41G needle.
    #[value(name = "41g")]
    Gauge41,
    /// The microcannula of thesis Ch. 5.
    Microcannula,
}

impl BuiltinNeedle {
    /// Its name in `specs/needles/`.
    pub fn name(self) -> &'static str {
        match self {
            BuiltinNeedle::Gauge30 => "30g",
            BuiltinNeedle::Gauge41 => "41g",
            BuiltinNeedle::Microcannula => "microcannula",
        }
    }
}

/// How the log lines on stderr are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    Human,
    Json,
}

#[derive(Subcommand)]
pub enum Command {
    /// Robot kinematics: forward and inverse.
    #[command(subcommand)]
    Kin(KinCommand),
    /// The thesis's RCM pivot experiment (Fig. 2.7) on the simulated robot.
    Pivot(PivotArgs),
    /// A full autonomous run on the built-in simulator.
    Run(crate::cli::run::RunArgs),
    /// The simulated robot in its own process behind the wire protocol (docs/protocol.md).
    RobotServer(crate::cli::robot_server::RobotServerArgs),
    /// A fault-injection campaign; `--slurm` submits it to a Slurm cluster as a job array,
    /// `campaign merge DIR...` joins shards, `campaign status DIR` shows a submitted one.
    Campaign(CampaignCommand),
    /// Render a simulated OCT volume (NIfTI + sidecar JSON with ground truth).
    SimVolume(crate::cli::perception::SimVolumeArgs),
    /// Localize the needle and its tip depth in a volume file.
    Perceive(crate::cli::perception::PerceiveArgs),
    /// OCT galvanometer-distortion calibration from a flat glass-slide scan (Eq. 4.1).
    CalibrateOct(crate::cli::calibration::CalibrateOctArgs),
    /// Marker-free hand-eye calibration on the simulator (thesis Ch. 4).
    Calibrate(crate::cli::calibration::CalibrateArgs),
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
        /// Perceive with this built-in needle model instead of the run's.
        #[arg(long, value_enum)]
        needle: Option<BuiltinNeedle>,
    },
    /// The safety-case evidence report for this commit (HTML, Markdown, JSON, GSN YAML).
    Report(crate::cli::report::ReportArgs),
    /// Train the learned ROI detector of `perceive --deformed` (thesis §6.3.2) on simulated
    /// crops and score it on the test split.
    TrainDetector(crate::cli::detector::TrainDetectorArgs),
    /// Benchmarks (see BENCHMARKS.md).
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct CampaignCommand {
    #[command(subcommand)]
    pub merge: Option<CampaignMerge>,
    #[command(flatten)]
    pub args: crate::cli::campaign::CampaignArgs,
}

#[derive(Subcommand)]
pub enum CampaignMerge {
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
pub enum BenchCommand {
    /// The deformed-needle ROI detectors (learned and classical) on the test split: per-class
    /// AP, recall, mean IoU, needle-present rate, ms per ROI and volume.
    Deformed(crate::cli::detector::BenchDeformedArgs),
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
    Perception(crate::cli::perception::BenchPerceptionArgs),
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
pub enum KinCommand {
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
pub struct PivotArgs {
    /// RCM position along the needle (1 = at the tip).
    #[arg(long, default_value_t = 1.0)]
    pub lambda: f64,
    /// Total pivot angle (deg), swept ±angle/2.
    #[arg(long, default_value_t = 30.0)]
    pub angle: f64,
    /// Angular speed (deg/s).
    #[arg(long, default_value_t = 10.0)]
    pub speed: f64,
    /// Control-loop rate (Hz); default from the limits file. The thesis's 15 ms loop is 66.67 Hz.
    #[arg(long)]
    pub rate: Option<f64>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long)]
    pub json: bool,
    /// Write the 1 ms time series (t_s, angle_deg, d_rcm_um, lambda) here.
    #[arg(long)]
    pub csv: Option<PathBuf>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::ValueEnum;

    #[test]
    fn every_builtin_needle_flag_names_a_built_in_model() {
        for needle in BuiltinNeedle::value_variants() {
            let model = perception::NeedleModel::builtin(needle.name()).expect("a built-in needle");
            let flag = needle.to_possible_value().expect("a flag value");
            assert_eq!(flag.get_name(), needle.name(), "{model:?}");
        }
    }
}
