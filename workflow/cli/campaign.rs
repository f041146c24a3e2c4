//! Fault-injection campaigns (SPEC §9): the catalogue × seeds × trigger phases, run in parallel
//! in simulated time, judged against the catalogue's expectations and the hard bounds read from
//! the recorded trajectory, and reported per run and per fault.

use crate::campaign_triggers::{TriggerOffset, TriggerTemplate};
use crate::faults::{FaultCatalogue, FaultDefinition, FaultSpec, PHASE_NAMES};
use crate::procedure::RunConfig;
use crate::report::inputs::{CampaignHeader, CampaignResults, CampaignRow, ShardIdentity, CAMPAIGN_SCHEMA_VERSION};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

mod execute;
mod judge;
pub mod loopback;
pub mod merge;
mod outputs;
pub mod slurm;

pub(crate) use execute::row;
pub use execute::{execute, TwinTrajectories};
pub use judge::{judge, Effect, Judgement};
pub use merge::merge_cli;
pub(crate) use outputs::write_outputs;
pub use outputs::{per_fault_summary, summary_table, FaultSummary, CSV_COLUMNS};

/// The most parallel runs `--jobs` accepts (each is a thread with its own simulator).
pub const MAX_JOBS: usize = 1024;

pub const STANDARD_CAMPAIGN: &str = include_str!("../../specs/campaigns/standard.toml");
pub const QUICK_CAMPAIGN: &str = include_str!("../../specs/campaigns/quick.toml");

/// One `[[case]]` of a campaign file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CampaignCase {
    /// Fault id; absent for a nominal case.
    #[serde(default)]
    pub fault: Option<String>,
    #[serde(default)]
    pub params: BTreeMap<String, f64>,
    /// `t=SECONDS` or `phase=NAME+SECONDS`; absent for nominal cases.
    #[serde(default)]
    pub trigger: Option<String>,
    /// Seeds: a list, or `count` seeds starting at `first_seed`.
    #[serde(default)]
    pub seeds: Vec<u64>,
    #[serde(default)]
    pub seed_count: Option<u64>,
    #[serde(default)]
    pub first_seed: Option<u64>,
    /// Overrides the catalogue's `detected_by` for this case, with the reason: a fault can meet
    /// another detector on another estimator (the image pipeline refuses volumes under a wrong
    /// needle model, so SR-TIMING catches it, where the surrogate's misplaced tip trips
    /// SR-CONSIST). The hard bounds are judged all the same.
    #[serde(default)]
    pub expect_detected_by: Option<Vec<safety::RequirementId>>,
    /// Overrides the catalogue's `max_latency_ms` for this case (with `expect_detected_by`).
    #[serde(default)]
    pub expect_max_latency_ms: Option<f64>,
    /// Scenario name or file (default nominal).
    #[serde(default)]
    pub scenario: Option<String>,
    /// Run over the robot link on loopback (a robot server thread behind a chaos proxy, the
    /// stepped client). Implied by a link fault.
    #[serde(default)]
    pub robot_link: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CampaignFile {
    pub name: String,
    pub description: String,
    /// Expand every catalogued fault over each of its phases with this many seeds.
    #[serde(default)]
    pub all_faults_seeds: Option<u64>,
    /// When expanded faults fire after their phase starts, per phase: seconds, or `"U(MIN,MAX)"`
    /// for an offset drawn per run.
    #[serde(default)]
    pub phase_offsets: BTreeMap<String, OffsetText>,
    #[serde(default)]
    pub case: Vec<CampaignCase>,
}

/// A trigger offset as written in a campaign file: a number of seconds or a `U(MIN,MAX)` text.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum OffsetText {
    Seconds(f64),
    Text(String),
}

impl OffsetText {
    fn parse(&self) -> Result<TriggerOffset, String> {
        match self {
            OffsetText::Seconds(v) => TriggerOffset::parse(&v.to_string()),
            OffsetText::Text(t) => TriggerOffset::parse(t),
        }
    }
}

/// One run to do.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedRun {
    pub case_id: String,
    pub scenario: Option<String>,
    pub fault: Option<FaultSpec>,
    pub seed: u64,
    /// The case's override of the catalogue's detection expectation: (detected_by, max latency ms).
    pub expect: Option<(Vec<safety::RequirementId>, f64)>,
    /// Over the robot link on loopback (see [`loopback`]).
    pub robot_link: bool,
}

impl PlannedRun {
    /// The fault's catalogue entry with this run's expectation override applied.
    pub fn fault_definition(&self, catalogue: &FaultCatalogue) -> Option<FaultDefinition> {
        let mut def = self.fault.as_ref().and_then(|f| catalogue.definition(f.id)).cloned()?;
        if let Some((detected_by, max_latency_ms)) = &self.expect {
            def.detected_by = detected_by.clone();
            def.max_latency_ms = *max_latency_ms;
        }
        Some(def)
    }
}

/// Seeds one case (or `all_faults_seeds`) may ask for: a bound on what a file can make the
/// campaign allocate, far above any campaign that could finish (a run takes seconds).
pub const MAX_SEEDS_PER_CASE: u64 = 100_000;
/// Runs one campaign may plan.
pub const MAX_CAMPAIGN_RUNS: usize = 1_000_000;

impl CampaignFile {
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        toml::from_str(text).map_err(|e| crate::input_error!("{}: {}", path.display(), e.to_string().trim_end().replace('\n', " ")))
    }

    /// The `all_faults_seeds` part of the expansion: every non-link fault in each of its phases,
    /// for seeds 1..=N, at the phase's offset (`phase_offsets`, checked here either way).
    fn all_faults_runs(&self, path: &Path, catalogue: &FaultCatalogue) -> Result<Vec<PlannedRun>> {
        let mut runs = Vec::new();
        let mut offsets = BTreeMap::new();
        for (phase, text) in &self.phase_offsets {
            if !PHASE_NAMES.contains(&phase.as_str()) {
                crate::bail_input!("{}: phase_offsets.{phase}: unknown phase (one of {})", path.display(), PHASE_NAMES.join(", "));
            }
            let offset = text.parse().map_err(|e| crate::input_error!("{}: phase_offsets.{phase}: {e}", path.display()))?;
            offsets.insert(phase.clone(), offset);
        }
        if let Some(seeds) = self.all_faults_seeds.filter(|&n| n > MAX_SEEDS_PER_CASE) {
            crate::bail_input!("{}: `all_faults_seeds` = {seeds}: must be in [0, {MAX_SEEDS_PER_CASE}]", path.display());
        }
        if let Some(seeds) = self.all_faults_seeds {
            let cases: u64 = catalogue.fault.iter().filter(|d| !d.link).map(|d| d.phases.len() as u64).sum();
            if cases.saturating_mul(seeds) > MAX_CAMPAIGN_RUNS as u64 {
                crate::bail_input!(
                    "{}: `all_faults_seeds` = {seeds} plans {} runs: a campaign has at most {MAX_CAMPAIGN_RUNS}",
                    path.display(),
                    cases.saturating_mul(seeds)
                );
            }
            // Link faults need a run over the robot link; a campaign names them in its cases.
            for def in catalogue.fault.iter().filter(|d| !d.link) {
                for phase in &def.phases {
                    let offset = offsets.get(phase).copied().unwrap_or(TriggerOffset::Fixed(1.0));
                    let template = TriggerTemplate::Phase { phase: phase.clone(), offset };
                    let case_id = format!("{}@{}", def.id, phase);
                    for seed in 1..=seeds {
                        let trigger = template.instantiate(&case_id, seed);
                        let spec = FaultSpec::new(def.id.as_str(), BTreeMap::new(), trigger, catalogue)
                            .with_context(|| format!("{}: fault {}", path.display(), def.id))?;
                        runs.push(PlannedRun { case_id: case_id.clone(), scenario: None, fault: Some(spec), seed, expect: None, robot_link: false });
                    }
                }
            }
        }
        Ok(runs)
    }

    /// Every run of the campaign, in a fixed order.
    pub fn expand(&self, path: &Path, catalogue: &FaultCatalogue) -> Result<Vec<PlannedRun>> {
        let mut runs = self.all_faults_runs(path, catalogue)?;
        for (i, case) in self.case.iter().enumerate() {
            let mut seeds = case.seeds.clone();
            if let Some(count) = case.seed_count {
                let first = case.first_seed.unwrap_or(1);
                if count > MAX_SEEDS_PER_CASE {
                    crate::bail_input!("{}: case[{i}]: `seed_count` = {count}: must be in [1, {MAX_SEEDS_PER_CASE}]", path.display());
                }
                let Some(end) = first.checked_add(count) else {
                    crate::bail_input!("{}: case[{i}]: `first_seed` + `seed_count` = {first} + {count} overflows a 64-bit seed", path.display());
                };
                seeds.extend(first..end);
            }
            if seeds.len() as u64 > MAX_SEEDS_PER_CASE {
                crate::bail_input!("{}: case[{i}]: {} seeds: at most {MAX_SEEDS_PER_CASE} per case", path.display(), seeds.len());
            }
            if runs.len() + seeds.len() > MAX_CAMPAIGN_RUNS {
                crate::bail_input!("{}: case[{i}]: the campaign would plan over {MAX_CAMPAIGN_RUNS} runs", path.display());
            }
            if seeds.is_empty() {
                crate::bail_input!("{}: case[{i}]: no seeds (give `seeds` or `seed_count`)", path.display());
            }
            let template = match (&case.fault, &case.trigger) {
                (Some(_), Some(trigger)) => Some(TriggerTemplate::parse(trigger).map_err(|e| crate::input_error!("{}: case[{i}]: {e}", path.display()))?),
                (Some(_), None) => crate::bail_input!("{}: case[{i}]: a fault needs a `trigger`", path.display()),
                (None, _) => None,
            };
            let link_fault = case.fault.as_deref().and_then(|id| catalogue.get(id)).is_some_and(|d| d.link);
            let robot_link = case.robot_link || link_fault;
            let case_id = match (&case.fault, &template) {
                (Some(id), Some(t)) => format!("{id}@{}", t.label()),
                _ if robot_link => format!("nominal:{}+link", case.scenario.as_deref().unwrap_or("nominal")),
                _ => format!("nominal:{}", case.scenario.as_deref().unwrap_or("nominal")),
            };
            // The fault as it runs for `seed`, its trigger drawn for that run.
            let fault_for = |seed: u64| -> Result<Option<FaultSpec>> {
                let (Some(id), Some(template)) = (&case.fault, &template) else {
                    return Ok(None);
                };
                let spec = FaultSpec::new(id, case.params.clone(), template.instantiate(&format!("case[{i}]:{case_id}"), seed), catalogue)
                    .with_context(|| format!("{}: case[{i}]", path.display()))?;
                Ok(Some(spec))
            };
            let fault = fault_for(seeds[0])?;
            let expect = match (&case.expect_detected_by, case.expect_max_latency_ms, &fault) {
                (None, None, _) => None,
                (_, _, None) => crate::bail_input!("{}: case[{i}]: `expect_detected_by` / `expect_max_latency_ms` need a `fault`", path.display()),
                (detected_by, latency, Some(f)) => {
                    let def = catalogue.definition(f.id).with_context(|| format!("{}: case[{i}]: fault {}", path.display(), f.id))?;
                    let detected_by = detected_by.clone().unwrap_or_else(|| def.detected_by.clone());
                    let latency = latency.unwrap_or(def.max_latency_ms);
                    if !(latency > 0.0 && latency <= 600_000.0) {
                        crate::bail_input!("{}: case[{i}]: `expect_max_latency_ms` = {latency}: must be in (0, 600000] ms", path.display());
                    }
                    Some((detected_by, latency))
                }
            };
            for seed in seeds {
                runs.push(PlannedRun {
                    case_id: case_id.clone(),
                    scenario: case.scenario.clone(),
                    fault: fault_for(seed)?,
                    seed,
                    expect: expect.clone(),
                    robot_link,
                });
            }
        }
        Ok(runs)
    }
}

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
    let mut parts = vec![campaign.text.clone(), crate::faults::FAULTS_TOML.to_string(), robot, limits];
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
                if log_every.is_some_and(|every| done % every == 0 || done == runs.len()) {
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
