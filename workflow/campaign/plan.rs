//! Campaign files (`specs/campaigns/*.toml`, SPEC §9) and their expansion into planned runs: the
//! catalogue's faults over their phases and seeds, and the file's cases, each refused with the
//! file, the case and the allowed range when it cannot be run.

use super::faults::{FaultCatalogue, FaultDefinition, FaultError, FaultSpec, PHASE_NAMES};
use super::triggers::{TriggerOffset, TriggerTemplate};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Why a campaign file cannot be planned. The message starts with the file.
#[derive(Debug, thiserror::Error)]
pub enum CampaignError {
    /// The file, a case or a value in it is invalid (the message names which, and the range).
    #[error("{0}")]
    Invalid(String),
    /// A case's fault spec is refused by the catalogue.
    #[error("{context}")]
    Fault {
        context: String,
        #[source]
        source: FaultError,
    },
}

/// A [`CampaignError::Invalid`] from a format string.
macro_rules! invalid {
    ($($arg:tt)*) => {
        CampaignError::Invalid(format!($($arg)*))
    };
}

/// Return a [`CampaignError::Invalid`] from a format string.
macro_rules! refuse {
    ($($arg:tt)*) => {
        return Err(invalid!($($arg)*))
    };
}

/// The standard campaign (`subretinal campaign`) and the quick one (`--quick`).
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
    /// Over the robot link on loopback (the campaign command's `loopback`).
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
    pub fn parse(path: &Path, text: &str) -> Result<Self, CampaignError> {
        toml::from_str(text).map_err(|e| invalid!("{}: {}", path.display(), e.to_string().trim_end().replace('\n', " ")))
    }

    /// The `all_faults_seeds` part of the expansion: every non-link fault in each of its phases,
    /// for seeds 1..=N, at the phase's offset (`phase_offsets`, checked here either way).
    fn all_faults_runs(&self, path: &Path, catalogue: &FaultCatalogue) -> Result<Vec<PlannedRun>, CampaignError> {
        let mut runs = Vec::new();
        let mut offsets = BTreeMap::new();
        for (phase, text) in &self.phase_offsets {
            if !PHASE_NAMES.contains(&phase.as_str()) {
                refuse!("{}: phase_offsets.{phase}: unknown phase (one of {})", path.display(), PHASE_NAMES.join(", "));
            }
            let offset = text.parse().map_err(|e| invalid!("{}: phase_offsets.{phase}: {e}", path.display()))?;
            offsets.insert(phase.clone(), offset);
        }
        if let Some(seeds) = self.all_faults_seeds.filter(|&n| n > MAX_SEEDS_PER_CASE) {
            refuse!("{}: `all_faults_seeds` = {seeds}: must be in [0, {MAX_SEEDS_PER_CASE}]", path.display());
        }
        if let Some(seeds) = self.all_faults_seeds {
            let cases: u64 = catalogue.fault.iter().filter(|d| !d.link).map(|d| d.phases.len() as u64).sum();
            if cases.saturating_mul(seeds) > MAX_CAMPAIGN_RUNS as u64 {
                refuse!(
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
                            .map_err(|source| CampaignError::Fault { context: format!("{}: fault {}", path.display(), def.id), source })?;
                        runs.push(PlannedRun { case_id: case_id.clone(), scenario: None, fault: Some(spec), seed, expect: None, robot_link: false });
                    }
                }
            }
        }
        Ok(runs)
    }

    /// Every run of the campaign, in a fixed order.
    pub fn expand(&self, path: &Path, catalogue: &FaultCatalogue) -> Result<Vec<PlannedRun>, CampaignError> {
        let mut runs = self.all_faults_runs(path, catalogue)?;
        for (i, case) in self.case.iter().enumerate() {
            let mut seeds = case.seeds.clone();
            if let Some(count) = case.seed_count {
                let first = case.first_seed.unwrap_or(1);
                if count > MAX_SEEDS_PER_CASE {
                    refuse!("{}: case[{i}]: `seed_count` = {count}: must be in [1, {MAX_SEEDS_PER_CASE}]", path.display());
                }
                let Some(end) = first.checked_add(count) else {
                    refuse!("{}: case[{i}]: `first_seed` + `seed_count` = {first} + {count} overflows a 64-bit seed", path.display());
                };
                seeds.extend(first..end);
            }
            if seeds.len() as u64 > MAX_SEEDS_PER_CASE {
                refuse!("{}: case[{i}]: {} seeds: at most {MAX_SEEDS_PER_CASE} per case", path.display(), seeds.len());
            }
            if runs.len() + seeds.len() > MAX_CAMPAIGN_RUNS {
                refuse!("{}: case[{i}]: the campaign would plan over {MAX_CAMPAIGN_RUNS} runs", path.display());
            }
            if seeds.is_empty() {
                refuse!("{}: case[{i}]: no seeds (give `seeds` or `seed_count`)", path.display());
            }
            let template = match (&case.fault, &case.trigger) {
                (Some(_), Some(trigger)) => Some(TriggerTemplate::parse(trigger).map_err(|e| invalid!("{}: case[{i}]: {e}", path.display()))?),
                (Some(_), None) => refuse!("{}: case[{i}]: a fault needs a `trigger`", path.display()),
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
            let fault_for = |seed: u64| -> Result<Option<FaultSpec>, CampaignError> {
                let (Some(id), Some(template)) = (&case.fault, &template) else {
                    return Ok(None);
                };
                let spec = FaultSpec::new(id, case.params.clone(), template.instantiate(&format!("case[{i}]:{case_id}"), seed), catalogue)
                    .map_err(|source| CampaignError::Fault { context: format!("{}: case[{i}]", path.display()), source })?;
                Ok(Some(spec))
            };
            let fault = fault_for(seeds[0])?;
            let expect = match (&case.expect_detected_by, case.expect_max_latency_ms, &fault) {
                (None, None, _) => None,
                (_, _, None) => refuse!("{}: case[{i}]: `expect_detected_by` / `expect_max_latency_ms` need a `fault`", path.display()),
                (detected_by, latency, Some(f)) => {
                    let def = catalogue.definition(f.id).ok_or_else(|| invalid!("{}: case[{i}]: fault {}", path.display(), f.id))?;
                    let detected_by = detected_by.clone().unwrap_or_else(|| def.detected_by.clone());
                    let latency = latency.unwrap_or(def.max_latency_ms);
                    if !(latency > 0.0 && latency <= 600_000.0) {
                        refuse!("{}: case[{i}]: `expect_max_latency_ms` = {latency}: must be in (0, 600000] ms", path.display());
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
