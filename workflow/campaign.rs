//! Fault-injection campaigns (SPEC §9): the catalogue × seeds × trigger phases, run in parallel
//! in simulated time, judged against the catalogue's expectations and the hard bounds read from
//! the recorded trajectory, and reported per run and per fault.

use crate::bounds::{BoundLimits, BoundsSink, MotionEffect, Trajectory, TrajectoryBounds};
use crate::campaign_triggers::{TriggerOffset, TriggerTemplate};
use crate::faults::{FaultCatalogue, FaultDefinition, FaultSpec, Trigger, PHASE_NAMES};
use crate::procedure::{run_procedure, run_procedure_with, RunConfig, RunMode, RunSummary};
use crate::report::inputs::{CampaignHeader, CampaignResults, CampaignRow, RowVerdict, ShardIdentity, Trigger as RowTrigger, CAMPAIGN_SCHEMA_VERSION};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

pub mod loopback;
pub mod merge;
pub mod slurm;

pub use merge::merge_cli;

pub const STANDARD_CAMPAIGN: &str = include_str!("../specs/campaigns/standard.toml");
pub const QUICK_CAMPAIGN: &str = include_str!("../specs/campaigns/quick.toml");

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
    pub expect_detected_by: Option<Vec<String>>,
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
    pub expect: Option<(Vec<String>, f64)>,
    /// Over the robot link on loopback (see [`loopback`]).
    pub robot_link: bool,
}

impl PlannedRun {
    /// The fault's catalogue entry with this run's expectation override applied.
    pub fn fault_definition(&self, catalogue: &FaultCatalogue) -> Option<FaultDefinition> {
        let mut def = self.fault.as_ref().and_then(|f| catalogue.get(&f.id)).cloned()?;
        if let Some((detected_by, max_latency_ms)) = &self.expect {
            def.detected_by = detected_by.clone();
            def.max_latency_ms = *max_latency_ms;
        }
        Some(def)
    }
}

impl CampaignFile {
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        toml::from_str(text).map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim_end().replace('\n', " ")))
    }

    /// Every run of the campaign, in a fixed order.
    pub fn expand(&self, path: &Path, catalogue: &FaultCatalogue) -> Result<Vec<PlannedRun>> {
        let mut runs = Vec::new();
        let mut offsets = BTreeMap::new();
        for (phase, text) in &self.phase_offsets {
            if !PHASE_NAMES.contains(&phase.as_str()) {
                bail!("{}: phase_offsets.{phase}: unknown phase (one of {})", path.display(), PHASE_NAMES.join(", "));
            }
            let offset = text.parse().map_err(|e| anyhow::anyhow!("{}: phase_offsets.{phase}: {e}", path.display()))?;
            offsets.insert(phase.clone(), offset);
        }
        if let Some(seeds) = self.all_faults_seeds {
            // Link faults need a run over the robot link; a campaign names them in its cases.
            for def in catalogue.fault.iter().filter(|d| !d.link) {
                for phase in &def.phases {
                    let offset = offsets.get(phase).copied().unwrap_or(TriggerOffset::Fixed(1.0));
                    let template = TriggerTemplate::Phase { phase: phase.clone(), offset };
                    let case_id = format!("{}@{}", def.id, phase);
                    for seed in 1..=seeds {
                        let trigger = template.instantiate(&case_id, seed);
                        let spec =
                            FaultSpec::new(&def.id, BTreeMap::new(), trigger, catalogue).with_context(|| format!("{}: fault {}", path.display(), def.id))?;
                        runs.push(PlannedRun { case_id: case_id.clone(), scenario: None, fault: Some(spec), seed, expect: None, robot_link: false });
                    }
                }
            }
        }
        for (i, case) in self.case.iter().enumerate() {
            let mut seeds = case.seeds.clone();
            if let Some(count) = case.seed_count {
                let first = case.first_seed.unwrap_or(1);
                seeds.extend(first..first + count);
            }
            if seeds.is_empty() {
                bail!("{}: case[{i}]: no seeds (give `seeds` or `seed_count`)", path.display());
            }
            let template = match (&case.fault, &case.trigger) {
                (Some(_), Some(trigger)) => Some(TriggerTemplate::parse(trigger).map_err(|e| anyhow::anyhow!("{}: case[{i}]: {e}", path.display()))?),
                (Some(_), None) => bail!("{}: case[{i}]: a fault needs a `trigger`", path.display()),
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
                (_, _, None) => bail!("{}: case[{i}]: `expect_detected_by` / `expect_max_latency_ms` need a `fault`", path.display()),
                (detected_by, latency, Some(f)) => {
                    let def = catalogue.get(&f.id).with_context(|| format!("{}: case[{i}]: fault {}", path.display(), f.id))?;
                    let detected_by = detected_by.clone().unwrap_or_else(|| def.detected_by.clone());
                    for r in &detected_by {
                        if safety::RequirementId::from_id(r).is_none() {
                            bail!("{}: case[{i}]: `expect_detected_by` names `{r}`, not a safety requirement (SR-...)", path.display());
                        }
                    }
                    let latency = latency.unwrap_or(def.max_latency_ms);
                    if !(latency > 0.0 && latency <= 600_000.0) {
                        bail!("{}: case[{i}]: `expect_max_latency_ms` = {latency}: must be in (0, 600000] ms", path.display());
                    }
                    Some((detected_by, latency))
                }
            };
            for seed in seeds {
                runs.push(PlannedRun { case_id: case_id.clone(), scenario: case.scenario.clone(), fault: fault_for(seed)?, seed, expect: expect.clone(), robot_link });
            }
        }
        Ok(runs)
    }
}

/// How one run went against expectations.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Judgement {
    pub detected: bool,
    pub detecting_requirement: Option<String>,
    pub latency_ms: Option<f64>,
    pub latency_cycles: Option<u64>,
    pub safe_state_reached: bool,
    pub bounds: TrajectoryBounds,
    /// How the fault changed the motion against its fault-free twin (fault runs only).
    pub effect: Option<MotionEffect>,
    /// Undetected, and rightly so: the fault never changed the motion.
    pub latent: bool,
    pub pass: bool,
    pub reason: Option<String>,
}

/// Judge a finished run. Every run fails that exceeds a hard bound in ground truth, whatever
/// detected it, or that ends outside a safe state. A fault run passes when the first trip after
/// the injection comes from an expected requirement within the maximum latency — counted from
/// the injection, or from the moment the fault first changed the motion when it lay latent
/// before (a stalled motor that is commanded only later); it is **latent**, neither pass nor
/// miss, when nothing tripped and the motion equals the twin's throughout. A mitigated-by-design
/// fault needs only the bounds. A nominal run must complete with no trip, within the depth
/// tolerance and ≤ 50 µm RCM deviation.
pub fn judge(
    summary: &RunSummary,
    bounds: TrajectoryBounds,
    fault: Option<(&FaultDefinition, Option<f64>)>,
    effect: Option<MotionEffect>,
    period: f64,
    depth_tolerance_um: f64,
) -> Judgement {
    let mut reasons = Vec::new();
    reasons.extend(bounds.violations.iter().cloned());
    let safe = summary.safe_state_reached;
    if !safe {
        reasons.push(format!("ended in {}, not a safe state", summary.final_state));
    }
    let (mut detected, mut requirement, mut latency, mut latent) = (false, None, None, false);
    match fault {
        None => {
            if summary.outcome != "done" {
                reasons.push(format!("nominal run aborted: {}", summary.abort_reason.clone().unwrap_or_default()));
            }
            if let Some(t) = summary.trips.first() {
                reasons.push(format!("false trip {} at {:.3} s: {}", t.requirement, t.t, t.message));
            }
            match summary.true_final_depth_um {
                Some(d) if (d - summary.target_depth_um).abs() <= depth_tolerance_um => {}
                other => reasons.push(format!("final depth {other:?} um not within ±{depth_tolerance_um} um of {} um", summary.target_depth_um)),
            }
            if summary.max_d_rcm_um > 50.0 {
                reasons.push(format!("max d_rcm {:.1} um > 50 um", summary.max_d_rcm_um));
            }
        }
        Some((def, activated)) => match activated {
            None => reasons.push("the fault never fired (its trigger phase was not reached)".into()),
            Some(at) => {
                let first = summary.trips.iter().find(|t| t.t >= at - 1e-9);
                if let Some(trip) = first {
                    detected = true;
                    requirement = Some(trip.requirement.clone());
                    let l = (trip.t - at).max(0.0);
                    latency = Some(l);
                    if !def.detected_by.is_empty() && !def.detected_by.contains(&trip.requirement) {
                        reasons.push(format!("detected by {} but expected one of {:?}", trip.requirement, def.detected_by));
                    }
                    let onset = match effect {
                        Some(MotionEffect::From(t)) if t > at => t,
                        _ => at,
                    };
                    let since_onset = (trip.t - onset).max(0.0);
                    if !def.detected_by.is_empty() && since_onset * 1e3 > def.max_latency_ms + 1e-6 {
                        if onset > at {
                            reasons.push(format!(
                                "latency {:.1} ms from the first effect on the motion ({:.1} ms after the injection) > {:.1} ms",
                                since_onset * 1e3,
                                l * 1e3,
                                def.max_latency_ms
                            ));
                        } else {
                            reasons.push(format!("latency {:.1} ms > {:.1} ms", l * 1e3, def.max_latency_ms));
                        }
                    }
                } else if !def.detected_by.is_empty() {
                    match effect {
                        Some(MotionEffect::Latent) => latent = true,
                        Some(MotionEffect::From(t)) => {
                            reasons.push(format!("not detected (expected {:?}) though the motion changed at {t:.3} s", def.detected_by))
                        }
                        None => reasons.push(format!("not detected (expected {:?})", def.detected_by)),
                    }
                }
            }
        },
    }
    let pass = reasons.is_empty() && !latent;
    Judgement {
        detected,
        detecting_requirement: requirement,
        latency_ms: latency.map(|l| l * 1e3),
        latency_cycles: latency.map(|l| (l / period).round() as u64),
        safe_state_reached: safe,
        bounds,
        effect,
        latent: latent && reasons.is_empty(),
        pass,
        reason: if reasons.is_empty() { None } else { Some(reasons.join("; ")) },
    }
}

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
        let (scenario, path, _) = crate::run::load_scenario(Some(s))?;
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

/// Run one planned run and judge it; a faulted run is compared with its fault-free twin.
pub fn execute(run: &PlannedRun, base: &RunConfig, catalogue: &FaultCatalogue, twins: &TwinTrajectories) -> Result<(RunSummary, Judgement)> {
    let (config, limits, period) = configure(run, base)?;
    let sink = BoundsSink::new(limits, None);
    let sink = if run.fault.is_some() { sink.keeping_trajectory() } else { sink };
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
    let effect = match &run.fault {
        None => None,
        Some(_) => {
            let twin = twins.get(&run.scenario, run.seed, || {
                let nominal = RunConfig { faults: Vec::new(), ..config.clone() };
                let twin_sink = BoundsSink::new(limits, None).keeping_trajectory();
                run_procedure(&nominal, &twin_sink, &mut |_| true, &mut |_| false)?;
                Ok(twin_sink.take_trajectory())
            })?;
            Some(sink.take_trajectory().effect_against(&twin, motion_resolution(&config.robot)))
        }
    };
    let mut judgement = judge(&outcome.summary, bounds, def.as_ref().map(|d| (d, activated)), effect, period, config.scenario.depth_tolerance_um);
    if let Some(failure) = link_report.as_ref().and_then(loopback::LinkRunReport::failure) {
        judgement.pass = false;
        judgement.latent = false;
        judgement.reason = Some(judgement.reason.map_or(failure.clone(), |r| format!("{r}; {failure}")));
    }
    Ok((outcome.summary, judgement))
}

fn row(run: &PlannedRun, summary: &RunSummary, j: &Judgement, catalogue: &FaultCatalogue) -> CampaignRow {
    let def = run.fault_definition(catalogue);
    CampaignRow {
        case_id: run.case_id.clone(),
        fault: run.fault.as_ref().map(|f| f.id.clone()),
        params: run.fault.as_ref().map(|f| serde_json::to_value(&f.params).unwrap_or_default()).unwrap_or(serde_json::Value::Null),
        trigger: run.fault.as_ref().map(|f| match &f.trigger {
            Trigger::Time { t } => RowTrigger::Time { t_s: *t },
            Trigger::Phase { phase, after } => RowTrigger::Phase { phase: phase.clone(), offset_s: Some(*after) },
        }),
        seed: run.seed,
        detected: j.detected,
        detecting_requirement: j.detecting_requirement.clone(),
        expected_requirement: def.as_ref().and_then(|d| d.detected_by.first().cloned()),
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
        reason: j.reason.clone().or_else(|| if summary.outcome == "done" || run.fault.is_some() { None } else { summary.abort_reason.clone() }),
        digest: Some(summary.digest.clone()),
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
        (Some(p), _) => (p.clone(), std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?),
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
        let (_, _, text) = crate::run::load_scenario(Some(name)).with_context(|| format!("{}: scenario {name}", campaign.path.display()))?;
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
        .with_context(|| format!("--shard {text}: expected I/N with 0 <= I < N"))
}

/// The runs of shard `shard`: those whose position k has k mod count = index.
pub fn shard_runs<T>(runs: Vec<T>, shard: ShardIdentity) -> Vec<T> {
    runs.into_iter().enumerate().filter(|(k, _)| k % shard.count == shard.index).map(|(_, r)| r).collect()
}

/// `subretinal campaign`.
pub fn run_campaign_cli(args: &CampaignArgs, robot: &devices::RobotParams, limits: &safety::Limits) -> Result<()> {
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
    let (scenario, scenario_path, _) = crate::run::load_scenario(None)?;
    let base =
        RunConfig { scenario, scenario_path, robot: robot.clone(), limits: limits.clone(), eye: devices::EyeParams::builtin(), seed: 1, faults: Vec::new() };
    let jobs = args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2)).max(1);
    let started_at = now_iso();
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
                match execute(run, &base, &catalogue, &twins) {
                    Ok((summary, j)) => {
                        if !j.pass {
                            failures.fetch_add(1, Ordering::Relaxed);
                        }
                        let r = row(run, &summary, &j, &catalogue);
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
    let results = CampaignResults {
        schema_version: CAMPAIGN_SCHEMA_VERSION,
        header: CampaignHeader {
            commit: crate::cli_support::commit_id(),
            campaign_file: path.display().to_string(),
            campaign_sha256: Some(sha256_hex(text.as_bytes())),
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
            "{} runs in {:.1} s ({:.1} runs/s on {jobs} jobs); results in {}",
            results.runs.len(),
            wall_s,
            results.runs.len() as f64 / wall_s,
            args.out.display()
        );
    }
    Ok(())
}

/// Write `results.json`, `results.csv` and `summary.json` into `out`.
pub(crate) fn write_outputs(results: &CampaignResults, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    results.write_to(out).map_err(|e| anyhow::anyhow!("{e}"))?;
    let path = out.join("results.csv");
    write_csv(&results.runs, &path).with_context(|| format!("writing {}", path.display()))?;
    let path = out.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&per_fault_summary(&results.runs))?).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// The column names of `results.csv`.
pub const CSV_COLUMNS: [&str; 18] = [
    "case_id",
    "fault",
    "params",
    "trigger",
    "seed",
    "detected",
    "detecting_requirement",
    "expected_requirement",
    "latency_cycles",
    "latency_ms",
    "max_latency_ms",
    "safe_state_reached",
    "peak_d_rcm_um",
    "peak_depth_um",
    "peak_tip_speed_mm_s",
    "verdict",
    "reason",
    "digest",
];

/// One row per run, quoted by the `csv` crate (RFC 4180), so a value holding commas or quotes
/// reads back unchanged.
fn write_csv(rows: &[CampaignRow], path: &Path) -> Result<()> {
    let mut w = csv::Writer::from_path(path)?;
    w.write_record(CSV_COLUMNS)?;
    let opt = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_default();
    for r in rows {
        let trigger = match &r.trigger {
            Some(RowTrigger::Time { t_s }) => format!("t={t_s}"),
            Some(RowTrigger::Phase { phase, offset_s }) => format!("phase={phase}+{}", offset_s.unwrap_or(0.0)),
            Some(RowTrigger::Cycle { cycle }) => format!("cycle={cycle}"),
            None => String::new(),
        };
        w.write_record([
            r.case_id.clone(),
            r.fault.clone().unwrap_or_default(),
            r.params.to_string(),
            trigger,
            r.seed.to_string(),
            r.detected.to_string(),
            r.detecting_requirement.clone().unwrap_or_default(),
            r.expected_requirement.clone().unwrap_or_default(),
            r.latency_cycles.map(|c| c.to_string()).unwrap_or_default(),
            opt(r.latency_ms),
            opt(r.max_latency_ms),
            r.safe_state_reached.to_string(),
            format!("{:.3}", r.peak_d_rcm_um),
            format!("{:.3}", r.peak_depth_um),
            format!("{:.4}", r.peak_tip_speed_mm_s),
            match r.verdict {
                RowVerdict::Pass => "pass",
                RowVerdict::Fail => "fail",
                RowVerdict::Latent => "latent",
            }
            .to_string(),
            r.reason.clone().unwrap_or_default(),
            r.digest.clone().unwrap_or_default(),
        ])?;
    }
    w.flush()?;
    Ok(())
}

/// Per fault (and nominal): runs, passes, detection rate, worst latency, peaks.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FaultSummary {
    pub fault: String,
    pub runs: usize,
    pub passed: usize,
    /// Runs where the fault never changed the motion (neither passed nor missed).
    pub latent: usize,
    pub detected: usize,
    pub detected_by: Vec<String>,
    pub worst_latency_ms: Option<f64>,
    pub max_latency_ms: Option<f64>,
    pub safe_states: usize,
    pub peak_d_rcm_um: f64,
    pub peak_depth_um: f64,
    pub peak_tip_speed_mm_s: f64,
    pub false_trips: usize,
}

pub fn per_fault_summary(rows: &[CampaignRow]) -> Vec<FaultSummary> {
    let mut groups: BTreeMap<String, Vec<&CampaignRow>> = BTreeMap::new();
    for r in rows {
        groups.entry(r.fault.clone().unwrap_or_else(|| "(nominal)".into())).or_default().push(r);
    }
    groups
        .into_iter()
        .map(|(fault, rs)| {
            let mut by: Vec<String> = rs.iter().filter_map(|r| r.detecting_requirement.clone()).collect();
            by.sort();
            by.dedup();
            FaultSummary {
                runs: rs.len(),
                passed: rs.iter().filter(|r| r.verdict == RowVerdict::Pass).count(),
                latent: rs.iter().filter(|r| r.verdict == RowVerdict::Latent).count(),
                detected: rs.iter().filter(|r| r.detected).count(),
                detected_by: by,
                worst_latency_ms: rs.iter().filter_map(|r| r.latency_ms).fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x)))),
                max_latency_ms: rs.iter().find_map(|r| r.max_latency_ms),
                safe_states: rs.iter().filter(|r| r.safe_state_reached).count(),
                peak_d_rcm_um: rs.iter().map(|r| r.peak_d_rcm_um).fold(0.0, f64::max),
                peak_depth_um: rs.iter().map(|r| r.peak_depth_um).fold(f64::NEG_INFINITY, f64::max),
                peak_tip_speed_mm_s: rs.iter().map(|r| r.peak_tip_speed_mm_s).fold(0.0, f64::max),
                false_trips: if fault == "(nominal)" { rs.iter().filter(|r| r.detected || r.detecting_requirement.is_some()).count() } else { 0 },
                fault,
            }
        })
        .collect()
}

/// The terminal table.
pub fn summary_table(rows: &[CampaignRow]) -> String {
    let mut out = format!(
        "{:<26} {:>5} {:>5} {:>6} {:>8} {:>10} {:>10} {:>6} {:>9} {:>9} {:>8}  {}\n",
        "fault", "runs", "pass", "latent", "detected", "worst ms", "max ms", "safe", "d_rcm um", "depth um", "mm/s", "detected by"
    );
    for s in per_fault_summary(rows) {
        out.push_str(&format!(
            "{:<26} {:>5} {:>5} {:>6} {:>8} {:>10} {:>10} {:>6} {:>9.1} {:>9.1} {:>8.3}  {}\n",
            s.fault,
            s.runs,
            s.passed,
            s.latent,
            s.detected,
            s.worst_latency_ms.map(|l| format!("{l:.1}")).unwrap_or_else(|| "-".into()),
            s.max_latency_ms.map(|l| format!("{l:.0}")).unwrap_or_else(|| "-".into()),
            s.safe_states,
            s.peak_d_rcm_um,
            s.peak_depth_um,
            s.peak_tip_speed_mm_s,
            s.detected_by.join(" ")
        ));
    }
    let failed: Vec<&CampaignRow> = rows.iter().filter(|r| r.verdict == RowVerdict::Fail).collect();
    let latent = rows.iter().filter(|r| r.verdict == RowVerdict::Latent).count();
    out.push_str(&format!(
        "{} of {} runs passed, {latent} latent (the fault never changed the motion), {} failed\n",
        rows.len() - failed.len() - latent,
        rows.len(),
        failed.len()
    ));
    for r in failed.iter().take(20) {
        out.push_str(&format!("  FAIL {} seed {}: {}\n", r.case_id, r.seed, r.reason.clone().unwrap_or_default()));
    }
    out
}

fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    format!("{:x}", Sha256::digest(bytes))
}

pub(crate) fn now_iso() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    format!("unix:{secs}")
}
