//! Safety-case evidence report (SPEC §11).
//!
//! Joins three things no single tool joins: the hazard log (`specs/hazards.toml`, ISO 14971 with
//! STPA references), the requirements (`specs/requirements.toml`) and the executed results of the
//! exact commit (test-runner output, fault-injection campaign results, run summaries). The
//! output is a GSN argument whose leaf goals are supported only by passing evidence of this
//! commit; failed, missing or stale evidence leaves its goal undeveloped and is listed in plain
//! sight, so the report can never show a pass it does not have.
//!
//! Pipeline: [`build_report`] (pure: files in, [`Report`] out) → [`write_report`] (report.html,
//! report.md, evidence.json, argument.gsn.yaml). [`provenance`] names the commit and hashes the
//! inputs; the `subretinal report` command (the root package's `cli::report`) adds that
//! provenance and, with no inputs given, runs the test suite and the campaign itself.
//!
//! Usage (from the repository root):
//! - `subretinal report` — runs `cargo nextest run --profile ci --workspace`, `subretinal campaign`
//!   and a nominal `subretinal run` itself (`--quick`: the quick subset), then writes the report
//!   to `out/report/`, printing the verdict and how long it took.
//! - `subretinal report --test-results target/nextest/ci/junit.xml --campaign-results
//!   out/campaign --runs out/runs --out out/report` — from results produced earlier. Test
//!   results need their commit: a `<property name="commit">` in the JUnit or a sidecar
//!   `junit.xml.commit` (`git rev-parse HEAD > target/nextest/ci/junit.xml.commit`, with
//!   `-dirty` appended for a dirty tree); without it they count as stale.
//! - `--strict` exits non-zero unless the verdict is green.

pub mod evidence;
pub mod gsn;
pub mod inputs;
pub mod plots;
pub mod provenance;
pub mod render;
pub mod specs;

pub use evidence::{EvidenceKind, EvidenceRecord, EvidenceStatus};
pub use inputs::{CampaignHeader, CampaignResults, CampaignRow, RowVerdict, RunSummary, ShardIdentity, Trigger};
pub use provenance::{current_commit, now_rfc3339};

use evidence::{Counts, Unmapped};
use inputs::Artifact;
use serde::Serialize;
use specs::{ControlType, RiskClass, Specs};
use std::fmt;
use std::path::{Path, PathBuf};

/// Errors of the report library. Every variant names the file (and, for specs, the id) so a
/// safety engineer can go straight to the line that is wrong.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("{file}: invalid TOML: {reason}")]
    Toml { file: PathBuf, reason: String },
    #[error("{file}: cannot read: {reason}")]
    Parse { file: PathBuf, reason: String },
    #[error("specs are inconsistent:\n  {}", .0.iter().map(|i| i.to_string()).collect::<Vec<_>>().join("\n  "))]
    Validation(Vec<specs::SpecIssue>),
    #[error("cannot write {path}: {reason}")]
    Write { path: PathBuf, reason: String },
    #[error("{0}")]
    Render(String),
}

/// Everything a report is built from. Paths are read as given; `commit` is the commit the report
/// is *for* — results recorded on any other commit count as stale.
#[derive(Debug, Clone)]
pub struct ReportInputs {
    pub hazards: PathBuf,
    pub requirements: PathBuf,
    /// `results.json` files or directories holding one.
    pub campaign_results: Vec<PathBuf>,
    /// JUnit XML or libtest JSON files.
    pub test_results: Vec<PathBuf>,
    /// Run directories (with `summary.json`) or directories of them.
    pub runs: Vec<PathBuf>,
    pub commit: String,
    /// RFC 3339 time stamp printed in the report.
    pub generated_at: String,
}

impl ReportInputs {
    /// Inputs with the repository's default spec paths under `root` and no results.
    pub fn new(root: &Path, commit: impl Into<String>) -> Self {
        Self {
            hazards: root.join("specs/hazards.toml"),
            requirements: root.join("specs/requirements.toml"),
            campaign_results: Vec::new(),
            test_results: Vec::new(),
            runs: Vec::new(),
            commit: commit.into(),
            generated_at: now_rfc3339(),
        }
    }
}

/// Overall verdict of the safety case for the commit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Every hazard goal is supported by passing evidence of this commit; nothing failed.
    Green,
    /// Nothing failed, but evidence is missing or stale: the argument is incomplete.
    Amber,
    /// Evidence failed, or a residual risk is unacceptable.
    Red,
}

impl fmt::Display for Verdict {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Green => "green",
            Self::Amber => "amber",
            Self::Red => "red",
        })
    }
}

/// Status of one leaf claim of a hazard (implemented / effective / residual acceptable).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClaimStatus {
    /// GSN goal id.
    pub goal: String,
    /// True only when there is evidence and all of it passes.
    pub supported: bool,
    /// Worst status of the evidence (`missing` when there is none).
    pub status: EvidenceStatus,
    pub evidence: Vec<String>,
    /// One line per problem: evidence id, status and why.
    pub gaps: Vec<String>,
}

/// Risk assessment and argument status of one hazard.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HazardAssessment {
    pub id: String,
    pub title: String,
    pub score_before: u8,
    pub risk_before: RiskClass,
    pub score_after: u8,
    pub risk_after: RiskClass,
    pub requirements: Vec<String>,
    pub implemented: ClaimStatus,
    pub effective: ClaimStatus,
    pub residual: ClaimStatus,
    /// All three claims supported.
    pub covered: bool,
    pub status: EvidenceStatus,
}

/// Status of one requirement over all its evidence.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RequirementStatus {
    pub id: String,
    pub status: EvidenceStatus,
    pub evidence: Vec<String>,
    /// Hazards whose controls use this requirement.
    pub hazards: Vec<String>,
}

/// One row of the trace matrix hazard → control → requirement → evidence.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TraceRow {
    pub hazard: String,
    pub control: String,
    pub control_type: ControlType,
    pub requirement: String,
    /// Evidence ids with their status, e.g. `E-004 pass`.
    pub evidence: Vec<(String, EvidenceStatus)>,
    pub status: EvidenceStatus,
}

/// Coverage at one level of the trace.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Coverage {
    pub level: String,
    pub total: usize,
    /// Structurally linked to the next level.
    pub linked: usize,
    /// Backed by passing evidence of this commit.
    pub verified: usize,
}

/// The complete safety-case report, serialised as evidence.json.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub commit: String,
    pub generated_at: String,
    pub verdict: Verdict,
    pub verdict_reasons: Vec<String>,
    pub specs: Specs,
    pub hazards: Vec<HazardAssessment>,
    pub requirements: Vec<RequirementStatus>,
    pub evidence: Vec<EvidenceRecord>,
    pub trace: Vec<TraceRow>,
    pub coverage: Vec<Coverage>,
    pub unmapped: Unmapped,
    pub gsn: gsn::Gsn,
    pub plots: plots::PlotData,
    /// Every file read, with its SHA-256.
    pub inputs: Vec<Artifact>,
    pub warnings: Vec<String>,
}

impl Report {
    /// Look up an evidence record by id.
    pub fn evidence(&self, id: &str) -> Option<&EvidenceRecord> {
        self.evidence.iter().find(|e| e.id == id)
    }
    /// Look up a hazard assessment by id.
    pub fn hazard(&self, id: &str) -> Option<&HazardAssessment> {
        self.hazards.iter().find(|h| h.id == id)
    }
}

fn worst<'a>(it: impl IntoIterator<Item = &'a EvidenceRecord>) -> Option<EvidenceStatus> {
    it.into_iter().map(|e| e.status).max()
}

fn claim(goal: String, records: &[&EvidenceRecord], empty_reason: &str) -> ClaimStatus {
    let status = worst(records.iter().copied()).unwrap_or(EvidenceStatus::Missing);
    let mut gaps: Vec<String> = records
        .iter()
        .filter(|e| e.status != EvidenceStatus::Pass)
        .map(|e| format!("{} {} ({} `{}` → {}): {}", e.id, e.status, e.kind, e.selector, e.requirement, e.reason))
        .collect();
    if records.is_empty() {
        gaps.push(empty_reason.to_owned());
    }
    ClaimStatus {
        goal,
        supported: !records.is_empty() && status == EvidenceStatus::Pass,
        status,
        evidence: records.iter().map(|e| e.id.clone()).collect(),
        gaps,
    }
}

/// Every result file loaded, with the digest of every file read.
struct Loaded {
    specs: Specs,
    tests: Vec<inputs::TestRecord>,
    campaigns: Vec<inputs::CampaignRecord>,
    runs: Vec<inputs::RunRecord>,
    hazards_sha: String,
    /// Every file read, in the order the report lists them.
    artifacts: Vec<Artifact>,
}

/// Load and validate the specs, then load every result file and digest everything read.
fn load_inputs(inputs: &ReportInputs) -> Result<Loaded, ReportError> {
    let specs = specs::load_specs(&inputs.hazards, &inputs.requirements)?;
    let tests = inputs.test_results.iter().map(|p| inputs::load_tests(p)).collect::<Result<Vec<_>, _>>()?;
    let campaigns = inputs.campaign_results.iter().map(|p| inputs::load_campaign(p)).collect::<Result<Vec<_>, _>>()?;
    let mut runs = Vec::new();
    for p in &inputs.runs {
        runs.extend(inputs::load_runs(p)?);
    }
    let hazards_sha = inputs::sha256_file(&inputs.hazards)?;
    let mut artifacts = vec![
        Artifact { path: inputs.hazards.clone(), sha256: hazards_sha.clone() },
        Artifact { path: inputs.requirements.clone(), sha256: inputs::sha256_file(&inputs.requirements)? },
    ];
    artifacts.extend(tests.iter().map(|t| t.artifact.clone()));
    artifacts.extend(campaigns.iter().map(|c| c.artifact.clone()));
    for r in &runs {
        artifacts.push(r.summary_artifact.clone());
        artifacts.extend(r.timeseries_artifact.clone());
    }
    Ok(Loaded { specs, tests, campaigns, runs, hazards_sha, artifacts })
}

/// Residual-risk analysis records: one per hazard, from the risk policy (ids assigned later).
fn residual_records(specs: &Specs, hazards_path: &Path, hazards_sha: &str, commit: &str) -> Vec<EvidenceRecord> {
    let policy = &specs.hazards.risk_policy;
    let mut records = Vec::new();
    for h in &specs.hazards.hazards {
        let class = policy.classify(h.severity, h.probability_after);
        let score = h.severity.score() * h.probability_after.score();
        let justified = h.residual_justification.as_deref().is_some_and(|j| !j.trim().is_empty());
        let (status, reason) = match class {
            RiskClass::Acceptable => (EvidenceStatus::Pass, format!("residual risk {} × {} = {score}: acceptable", h.severity, h.probability_after)),
            RiskClass::Alarp if justified => (EvidenceStatus::Pass, format!("residual risk {score}: ALARP, justified")),
            RiskClass::Alarp => (EvidenceStatus::Fail, format!("residual risk {score}: ALARP without residual_justification")),
            RiskClass::Unacceptable => (EvidenceStatus::Fail, format!("residual risk {score}: unacceptable")),
        };
        records.push(EvidenceRecord {
            id: String::new(),
            requirement: String::new(),
            hazard: Some(h.id.clone()),
            kind: EvidenceKind::Analysis,
            selector: format!("risk matrix {}", h.id),
            status,
            reason,
            counts: Counts { passed: usize::from(status == EvidenceStatus::Pass), failed: usize::from(status != EvidenceStatus::Pass), skipped: 0 },
            commit: Some(commit.to_owned()),
            seeds: Vec::new(),
            artifacts: vec![Artifact { path: hazards_path.to_owned(), sha256: hazards_sha.to_owned() }],
            command: "subretinal report".into(),
            items: Vec::new(),
            worst_value: Some(f64::from(score)),
        });
    }
    records
}

/// The records of `kinds` that verify requirement `req`.
fn by_req<'a>(records: &'a [EvidenceRecord], req: &str, kinds: &[EvidenceKind]) -> Vec<&'a EvidenceRecord> {
    records.iter().filter(|e| e.requirement == req && kinds.contains(&e.kind)).collect()
}

/// Assess one hazard's three claims, appending its trace rows (one per control and requirement).
fn assess_hazard(h: &specs::Hazard, policy: &specs::RiskPolicy, records: &[EvidenceRecord], trace: &mut Vec<TraceRow>) -> HazardAssessment {
    let mut reqs: Vec<String> = Vec::new();
    for c in &h.controls {
        for r in &c.requirements {
            if !reqs.contains(r) {
                reqs.push(r.clone());
            }
            let ev = by_req(records, r, &[EvidenceKind::Test, EvidenceKind::Campaign, EvidenceKind::Run]);
            trace.push(TraceRow {
                hazard: h.id.clone(),
                control: c.id.clone(),
                control_type: c.control_type,
                requirement: r.clone(),
                evidence: ev.iter().map(|e| (e.id.clone(), e.status)).collect(),
                status: worst(ev.iter().copied()).unwrap_or(EvidenceStatus::Missing),
            });
        }
    }
    let impl_ev: Vec<&EvidenceRecord> = reqs.iter().flat_map(|r| by_req(records, r, &[EvidenceKind::Test])).collect();
    let eff_ev: Vec<&EvidenceRecord> = reqs.iter().flat_map(|r| by_req(records, r, &[EvidenceKind::Campaign, EvidenceKind::Run])).collect();
    let implemented = claim(gsn::goal_id(&h.id, "impl"), &impl_ev, "no test evidence is linked to the requirements of these controls");
    let effective = claim(gsn::goal_id(&h.id, "eff"), &eff_ev, "no fault-injection or run evidence is linked to the requirements of these controls");
    let res_ev: Vec<&EvidenceRecord> = records.iter().filter(|e| e.kind == EvidenceKind::Analysis && e.hazard.as_deref() == Some(&h.id)).collect();
    let mut residual = claim(gsn::goal_id(&h.id, "res"), &res_ev, "no risk evaluation");
    if residual.supported && !(implemented.supported && effective.supported) {
        // The residual probability assumes working controls: without that, the claim is open.
        residual.supported = false;
        residual.status = implemented.status.max(effective.status);
        residual.gaps.push("probability after control assumes the controls are implemented and effective, which is not shown".into());
    }
    let covered = implemented.supported && effective.supported && residual.supported;
    let status = implemented.status.max(effective.status).max(residual.status);
    HazardAssessment {
        id: h.id.clone(),
        title: h.title.clone(),
        score_before: h.severity.score() * h.probability_before.score(),
        risk_before: policy.classify(h.severity, h.probability_before),
        score_after: h.severity.score() * h.probability_after.score(),
        risk_after: policy.classify(h.severity, h.probability_after),
        requirements: reqs,
        implemented,
        effective,
        residual,
        covered,
        status,
    }
}

/// Status of every requirement over its test, campaign and run evidence.
fn requirement_statuses(specs: &Specs, records: &[EvidenceRecord]) -> Vec<RequirementStatus> {
    specs
        .requirements
        .requirements
        .iter()
        .map(|r| {
            let ev = by_req(records, &r.id, &[EvidenceKind::Test, EvidenceKind::Campaign, EvidenceKind::Run]);
            RequirementStatus {
                id: r.id.clone(),
                status: worst(ev.iter().copied()).unwrap_or(EvidenceStatus::Missing),
                evidence: ev.iter().map(|e| e.id.clone()).collect(),
                hazards: specs.hazards.hazards.iter().filter(|h| h.controls.iter().any(|c| c.requirements.contains(&r.id))).map(|h| h.id.clone()).collect(),
            }
        })
        .collect()
}

/// Coverage at each level of the trace, hazards down to evidence records.
fn coverage(specs: &Specs, hazards: &[HazardAssessment], requirements: &[RequirementStatus], records: &[EvidenceRecord]) -> Vec<Coverage> {
    let controls: Vec<&specs::Control> = specs.hazards.hazards.iter().flat_map(|h| &h.controls).collect();
    let req_ok = |id: &str| requirements.iter().any(|r| r.id == id && r.status == EvidenceStatus::Pass);
    vec![
        Coverage {
            level: "hazards → controls".into(),
            total: hazards.len(),
            linked: specs.hazards.hazards.iter().filter(|h| !h.controls.is_empty()).count(),
            verified: hazards.iter().filter(|h| h.covered).count(),
        },
        Coverage {
            level: "controls → requirements".into(),
            total: controls.len(),
            linked: controls.iter().filter(|c| !c.requirements.is_empty()).count(),
            verified: controls.iter().filter(|c| c.requirements.iter().all(|r| req_ok(r))).count(),
        },
        Coverage {
            level: "requirements → evidence".into(),
            total: requirements.len(),
            linked: requirements.iter().filter(|r| !r.evidence.is_empty()).count(),
            verified: requirements.iter().filter(|r| r.status == EvidenceStatus::Pass).count(),
        },
        Coverage {
            level: "evidence records".into(),
            total: records.len(),
            linked: records.iter().filter(|e| e.status != EvidenceStatus::Missing).count(),
            verified: records.iter().filter(|e| e.status == EvidenceStatus::Pass).count(),
        },
    ]
}

/// The verdict with its reasons: red on any failure, amber on any gap, green otherwise.
fn verdict(records: &[EvidenceRecord], unmapped: &Unmapped, hazards: &[HazardAssessment], commit: &str) -> (Verdict, Vec<String>) {
    let mut reasons = Vec::new();
    let count = |s: EvidenceStatus| records.iter().filter(|e| e.status == s).count();
    let (n_fail, n_missing, n_stale) = (count(EvidenceStatus::Fail), count(EvidenceStatus::Missing), count(EvidenceStatus::Stale));
    if n_fail > 0 {
        reasons.push(format!("{n_fail} evidence records failed"));
    }
    if !unmapped.tests_failed.is_empty() {
        reasons.push(format!("{} tests not linked to any requirement failed: {}", unmapped.tests_failed.len(), unmapped.tests_failed.join(", ")));
    }
    if !unmapped.campaign_failed.is_empty() {
        reasons.push(format!("{} campaign runs not linked to any requirement failed: {}", unmapped.campaign_failed.len(), unmapped.campaign_failed.join(", ")));
    }
    let red = !reasons.is_empty();
    if n_missing > 0 {
        reasons.push(format!("{n_missing} evidence records missing"));
    }
    if n_stale > 0 {
        reasons.push(format!("{n_stale} evidence records stale (from another commit)"));
    }
    let uncovered: Vec<&str> = hazards.iter().filter(|h| !h.covered).map(|h| h.id.as_str()).collect();
    if !uncovered.is_empty() {
        reasons.push(format!("hazards not shown controlled: {}", uncovered.join(", ")));
    }
    let verdict = if red {
        Verdict::Red
    } else if !reasons.is_empty() {
        Verdict::Amber
    } else {
        reasons.push(format!("all {} hazards supported by passing evidence of commit {commit}", hazards.len()));
        Verdict::Green
    };
    (verdict, reasons)
}

/// Spec warnings plus campaign rows naming unknown requirements, each distinct line once.
fn warnings(specs: &Specs, campaigns: &[inputs::CampaignRecord]) -> Vec<String> {
    let mut warnings: Vec<String> = specs.warnings.iter().map(|w| w.to_string()).collect();
    for c in campaigns {
        for row in &c.results.runs {
            if let Some(r) = &row.detecting_requirement {
                if specs.requirement(r).is_none() {
                    warnings.push(format!("{}: case {} names unknown detecting requirement `{r}`", c.artifact.path.display(), row.case_id));
                }
            }
        }
    }
    // One line per distinct problem, in first-seen order (rows repeat per seed).
    let mut seen = std::collections::BTreeSet::new();
    warnings.retain(|w| seen.insert(w.clone()));
    warnings
}

/// Build the report: load and validate the specs, load every result file, join them.
pub fn build_report(inputs: &ReportInputs) -> Result<Report, ReportError> {
    let Loaded { specs, tests, campaigns, runs, hazards_sha, artifacts } = load_inputs(inputs)?;
    let commit = inputs.commit.as_str();
    let (mut records, unmapped) = evidence::collect(&specs, &tests, &campaigns, &runs, commit);
    records.extend(residual_records(&specs, &inputs.hazards, &hazards_sha, commit));
    for (i, r) in records.iter_mut().enumerate() {
        r.id = format!("E-{:03}", i + 1);
    }

    let mut trace = Vec::new();
    let hazards: Vec<HazardAssessment> = specs.hazards.hazards.iter().map(|h| assess_hazard(h, &specs.hazards.risk_policy, &records, &mut trace)).collect();
    let requirements = requirement_statuses(&specs, &records);
    let coverage = coverage(&specs, &hazards, &requirements, &records);
    let (verdict, reasons) = verdict(&records, &unmapped, &hazards, commit);
    let warnings = warnings(&specs, &campaigns);

    let gsn = gsn::build(&specs, &hazards, &records, commit, &inputs.generated_at, &hazards_sha);
    let plots = plots::PlotData::from_inputs(&specs, &campaigns, &runs);
    Ok(Report {
        commit: commit.to_owned(),
        generated_at: inputs.generated_at.clone(),
        verdict,
        verdict_reasons: reasons,
        specs,
        hazards,
        requirements,
        evidence: records,
        trace,
        coverage,
        unmapped,
        gsn,
        plots,
        inputs: artifacts,
        warnings,
    })
}

/// Names of the files [`write_report`] writes, in order.
pub const REPORT_FILES: [&str; 4] = ["report.html", "report.md", "evidence.json", "argument.gsn.yaml"];

/// Write report.html, report.md, evidence.json and argument.gsn.yaml into `out_dir` (created).
/// Returns the paths written.
pub fn write_report(report: &Report, out_dir: &Path) -> Result<Vec<PathBuf>, ReportError> {
    std::fs::create_dir_all(out_dir).map_err(|e| ReportError::Write { path: out_dir.to_owned(), reason: e.to_string() })?;
    let json = serde_json::to_string_pretty(report).map_err(|e| ReportError::Render(format!("evidence.json: {e}")))?;
    let contents = [render::html(report), render::markdown(report), json, report.gsn.to_yaml()?];
    let mut written = Vec::new();
    for (name, text) in REPORT_FILES.iter().zip(contents) {
        let path = out_dir.join(name);
        std::fs::write(&path, text).map_err(|e| ReportError::Write { path: path.clone(), reason: e.to_string() })?;
        written.push(path);
    }
    Ok(written)
}
