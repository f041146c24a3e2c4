//! Fault-injection campaigns (SPEC §9): the catalogue × seeds × trigger phases, run in parallel
//! in simulated time, judged against the catalogue's expectations and the hard bounds read from
//! the recorded trajectory, and reported per run and per fault.

use crate::campaign::faults::FaultCatalogue;
use crate::campaign::plan::{CampaignFile, PlannedRun, QUICK_CAMPAIGN, STANDARD_CAMPAIGN};
use crate::control_core::procedure::RunConfig;
use crate::report::inputs::{CampaignHeader, CampaignResults, CampaignRow, ShardIdentity, CAMPAIGN_SCHEMA_VERSION};
use anyhow::{bail, Context, Result};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

mod execute;
pub mod loopback;
pub mod merge;
mod outputs;
pub mod slurm;

pub(crate) use execute::row;
pub use execute::{execute, TwinTrajectories};
pub use merge::merge_cli;
pub(crate) use outputs::write_outputs;
pub use outputs::{per_fault_summary, summary_table, FaultSummary, CSV_COLUMNS};

/// The most parallel runs `--jobs` accepts (each is a thread with its own simulator).
pub const MAX_JOBS: usize = 1024;

#[derive(Debug, Clone, clap::Args)]
pub struct CampaignArgs {
    /// Campaign file (default: the built-in specs/campaigns/standard.toml).
    #[arg(long)]
    pub campaign: Option<PathBuf>,
    /// The small built-in campaign (every fault once, a few nominal runs).
    #[arg(long)]
    pub quick: bool,
    /// Parallel runs (default: the number of cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Run only shard I of N (runs whose index ≡ I mod N), e.g. 0/4.
    #[arg(long)]
    pub shard: Option<String>,
    #[arg(long, default_value = "out/campaign")]
    pub out: PathBuf,
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub slurm: slurm::SlurmArgs,
}

/// A campaign definition as read: where from, its text and its parsed form.
pub struct LoadedCampaign {
    pub path: PathBuf,
    pub text: String,
    pub file: CampaignFile,
}

/// The campaign `--campaign` / `--quick` name (default: the built-in standard campaign).
pub fn load_campaign(args: &CampaignArgs) -> Result<LoadedCampaign> {
    let (path, text) = match (&args.campaign, args.quick) {
        (Some(p), _) => (p.clone(), std::fs::read_to_string(p).map_err(|e| crate::input_error!("reading campaign {}: {e}", p.display()))?),
        (None, true) => (PathBuf::from("specs/campaigns/quick.toml"), QUICK_CAMPAIGN.to_string()),
        (None, false) => (PathBuf::from("specs/campaigns/standard.toml"), STANDARD_CAMPAIGN.to_string()),
    };
    let file = CampaignFile::parse(&path, &text)?;
    Ok(LoadedCampaign { path, text, file })
}

/// The campaign's identity: SHA-256 over the campaign text, the fault catalogue text, the text
/// of every scenario its runs use (named or files) and the robot parameters and limits, each
/// length-prefixed so no two inputs collide.
pub fn campaign_identity(campaign: &LoadedCampaign, robot: &devices::RobotParams, limits: &safety::Limits) -> Result<String> {
    use sha2::{Digest, Sha256};
    let robot = serde_json::to_string(robot).context("serialising the robot parameters")?;
    let limits = serde_json::to_string(limits).context("serialising the limits")?;
    // Runs without a scenario use the default one.
    let mut scenarios: std::collections::BTreeSet<&str> = campaign.file.case.iter().filter_map(|c| c.scenario.as_deref()).collect();
    scenarios.insert("nominal");
    let mut parts = vec![campaign.text.clone(), crate::campaign::faults::FAULTS_TOML.to_string(), robot, limits];
    for name in scenarios {
        let (_, _, text) = crate::cli::run::load_scenario(Some(name)).with_context(|| format!("{}: scenario {name}", campaign.path.display()))?;
        parts.extend([name.to_string(), text]);
    }
    let mut hasher = Sha256::new();
    for part in &parts {
        hasher.update((part.len() as u64).to_le_bytes());
        hasher.update(part.as_bytes());
    }
    Ok(format!("{:x}", hasher.finalize()))
}

/// Parse `--shard I/N`.
pub fn parse_shard(text: &str) -> Result<ShardIdentity> {
    text.split_once('/')
        .and_then(|(i, n)| Some(ShardIdentity { index: i.trim().parse().ok()?, count: n.trim().parse().ok()? }))
        .filter(|s| s.count > 0 && s.index < s.count)
        .ok_or_else(|| crate::input_error!("--shard {text}: expected I/N with 0 <= I < N"))
}

/// The runs of shard `shard`: those whose position k has k mod count = index.
pub fn shard_runs<T>(runs: Vec<T>, shard: ShardIdentity) -> Vec<T> {
    runs.into_iter().enumerate().filter(|(k, _)| k % shard.count == shard.index).map(|(_, r)| r).collect()
}

/// `subretinal campaign`.
pub fn run_campaign_cli(args: &CampaignArgs, robot: &devices::RobotParams, limits: &safety::Limits) -> Result<crate::cli::exit_status::ExitStatus> {
    let wall = std::time::Instant::now();
    let loaded = load_campaign(args)?;
    let identity = campaign_identity(&loaded, robot, limits)?;
    let LoadedCampaign { path, text, file: campaign } = loaded;
    let catalogue = FaultCatalogue::builtin();
    let mut runs = campaign.expand(&path, &catalogue)?;
    let campaign_runs = runs.len();
    let shard = args.shard.as_deref().map(parse_shard).transpose()?;
    if let Some(shard) = shard {
        runs = shard_runs(runs, shard);
    }
    let (scenario, scenario_path, _) = crate::cli::run::load_scenario(None)?;
    let base =
        RunConfig { scenario, scenario_path, robot: robot.clone(), limits: limits.clone(), eye: devices::EyeParams::builtin(), seed: 1, faults: Vec::new() };
    if let Some(jobs) = args.jobs.filter(|j| !(1..=MAX_JOBS).contains(j)) {
        crate::bail_input!("--jobs {jobs}: must be in [1, {MAX_JOBS}]");
    }
    let jobs = args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2));
    let started_at = now_iso();
    let rows = execute_runs(&runs, &base, &catalogue, jobs, wall)?;
    let results = CampaignResults {
        schema_version: CAMPAIGN_SCHEMA_VERSION,
        header: CampaignHeader {
            commit: crate::provenance::commit_id(),
            campaign_file: path.display().to_string(),
            campaign_sha256: Some(crate::provenance::sha256_hex(text.as_bytes())),
            command: std::env::args().collect::<Vec<_>>().join(" "),
            started_at,
            finished_at: Some(now_iso()),
            campaign_identity: Some(identity),
            campaign_runs: Some(campaign_runs),
            shard,
        },
        runs: rows,
    };
    write_outputs(&results, &args.out)?;
    let wall_s = wall.elapsed().as_secs_f64();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&per_fault_summary(&results.runs))?);
    } else {
        print!("{}", summary_table(&results.runs));
        println!(
            "{} runs in {:.1} s ({} runs/s on {jobs} jobs); results in {}",
            results.runs.len(),
            wall_s,
            three_significant(results.runs.len() as f64 / wall_s),
            args.out.display()
        );
    }
    let failed = results.runs.iter().filter(|r| r.verdict == crate::report::inputs::RowVerdict::Fail).count();
    if failed > 0 {
        eprintln!("{failed} of {} runs failed", results.runs.len());
        return Ok(crate::cli::exit_status::ExitStatus::Failed);
    }
    Ok(crate::cli::exit_status::ExitStatus::Done)
}

/// Execute `runs` on `jobs` threads, each taking the next run not yet taken, with a progress bar
/// (progress lines every 5 % without a terminal); the rows in the runs' order.
fn execute_runs(runs: &[PlannedRun], base: &RunConfig, catalogue: &FaultCatalogue, jobs: usize, wall: std::time::Instant) -> Result<Vec<CampaignRow>> {
    let bar = indicatif::ProgressBar::new(runs.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} runs {elapsed_precise} (eta {eta}) {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let twins = TwinTrajectories::default();
    // Without a terminal (a batch job's log) the bar is hidden: progress lines every 5 %.
    let log_every = (!std::io::IsTerminal::is_terminal(&std::io::stderr())).then(|| (runs.len() / 20).max(1));
    let finished = AtomicUsize::new(0);
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<CampaignRow>>> = Mutex::new(vec![None; runs.len()]);
    let failures = AtomicUsize::new(0);
    let errors: Mutex<Vec<String>> = Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| loop {
                let k = next.fetch_add(1, Ordering::Relaxed);
                let Some(run) = runs.get(k) else { break };
                match execute(run, base, catalogue, &twins) {
                    Ok((summary, j)) => {
                        if !j.pass {
                            failures.fetch_add(1, Ordering::Relaxed);
                        }
                        let r = row(run, &summary, &j, catalogue);
                        if let Ok(mut all) = results.lock() {
                            all[k] = Some(r);
                        }
                    }
                    Err(e) => {
                        if let Ok(mut errs) = errors.lock() {
                            errs.push(format!("{} seed {}: {e:#}", run.case_id, run.seed));
                        }
                    }
                }
                bar.set_message(format!("{} failed", failures.load(Ordering::Relaxed)));
                bar.inc(1);
                let done = finished.fetch_add(1, Ordering::Relaxed) + 1;
                if log_every.is_some_and(|every| done.is_multiple_of(every) || done == runs.len()) {
                    eprintln!("{done}/{} runs, {} failed, {:.0} s", runs.len(), failures.load(Ordering::Relaxed), wall.elapsed().as_secs_f64());
                }
            });
        }
    });
    bar.finish();
    let errors = errors.into_inner().unwrap_or_default();
    if !errors.is_empty() {
        bail!("{} runs could not be executed:\n{}", errors.len(), errors.join("\n"));
    }
    let rows: Vec<CampaignRow> = results.into_inner().unwrap_or_default().into_iter().flatten().collect();
    Ok(rows)
}

/// A rate to three significant digits (image campaigns run at hundredths of a run per second,
/// surrogate ones at several runs per second).
fn three_significant(x: f64) -> String {
    if !(x.is_finite() && x > 0.0) {
        return format!("{x}");
    }
    let decimals = (2 - x.log10().floor() as i32).clamp(0, 6) as usize;
    format!("{x:.decimals$}")
}

pub(crate) fn now_iso() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    format!("unix:{secs}")
}
