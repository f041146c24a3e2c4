//! The two safety-case inputs that live in the repository: `specs/hazards.toml` (ISO 14971 risk
//! analysis with STPA unsafe-control-action references) and `specs/requirements.toml` (safety and
//! functional requirements with their acceptance criteria and verification links).
//!
//! Both are parsed into typed structs and then cross-validated, because a safety case whose links
//! dangle silently is worse than none: every problem found is reported with the file and the id.

use super::ReportError;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::path::{Path, PathBuf};

/// ISO 14971 severity of harm, ordered from least to most severe (score 1 to 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    Negligible,
    Minor,
    Serious,
    Critical,
    Catastrophic,
}

impl Severity {
    /// Score used in the risk matrix (1..=5).
    pub fn score(self) -> u8 {
        self as u8 + 1
    }
}

/// ISO 14971 probability of occurrence of harm, ordered (score 1 to 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Probability {
    Improbable,
    Remote,
    Occasional,
    Probable,
    Frequent,
}

impl Probability {
    /// Score used in the risk matrix (1..=5).
    pub fn score(self) -> u8 {
        self as u8 + 1
    }
}

macro_rules! display_snake {
    ($t:ty) => {
        impl fmt::Display for $t {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                let s = serde_json::to_value(self).ok().and_then(|v| v.as_str().map(str::to_owned));
                f.write_str(s.as_deref().unwrap_or("?"))
            }
        }
    };
}
display_snake!(Severity);
display_snake!(Probability);
display_snake!(ControlType);
display_snake!(RiskClass);

/// ISO 14971 risk-control option, in the standard's order of priority.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlType {
    /// Inherently safe design and manufacture.
    Design,
    /// Protective measures in the device (watchdog, gate, interlocks).
    Protective,
    /// Information for safety (messages, labelling, training).
    Information,
}

/// Where a risk score falls in the acceptability policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RiskClass {
    Acceptable,
    /// As low as reasonably practicable: acceptable only with a written justification.
    Alarp,
    Unacceptable,
}

/// Risk acceptability policy: score = severity × probability.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RiskPolicy {
    /// Scores up to this are broadly acceptable.
    pub acceptable_max: u8,
    /// Scores above `acceptable_max` and up to this are ALARP (need a justification).
    pub alarp_max: u8,
}

impl RiskPolicy {
    /// Classify a (severity, probability) pair.
    pub fn classify(&self, s: Severity, p: Probability) -> RiskClass {
        let score = s.score() * p.score();
        if score <= self.acceptable_max {
            RiskClass::Acceptable
        } else if score <= self.alarp_max {
            RiskClass::Alarp
        } else {
            RiskClass::Unacceptable
        }
    }
}

/// Context of the whole argument: what the system is for and within which limits.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HazardMeta {
    pub system: String,
    pub intended_use: String,
    pub operating_limits: String,
    #[serde(default)]
    pub assumptions: Vec<String>,
}

/// An STPA unsafe control action.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Uca {
    pub id: String,
    pub controller: String,
    pub control_action: String,
    /// STPA type: not_provided | provided | wrong_timing | wrong_duration.
    #[serde(rename = "type")]
    pub uca_type: String,
    pub context: String,
}

/// A risk control measure of a hazard, implemented by requirements.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Control {
    pub id: String,
    #[serde(rename = "type")]
    pub control_type: ControlType,
    pub description: String,
    pub requirements: Vec<String>,
}

/// One hazard with its ISO 14971 chain.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hazard {
    pub id: String,
    pub title: String,
    /// The potential source of harm.
    pub hazard: String,
    pub sequence_of_events: Vec<String>,
    pub hazardous_situation: String,
    pub harm: String,
    pub severity: Severity,
    pub probability_before: Probability,
    pub probability_after: Probability,
    /// STPA unsafe control actions that lead to this hazard.
    #[serde(default)]
    pub uca: Vec<String>,
    /// Required when the residual risk is ALARP.
    #[serde(default)]
    pub residual_justification: Option<String>,
    #[serde(default, rename = "control")]
    pub controls: Vec<Control>,
}

/// `specs/hazards.toml`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HazardsFile {
    pub schema_version: u32,
    pub meta: HazardMeta,
    pub risk_policy: RiskPolicy,
    #[serde(default)]
    pub uca: Vec<Uca>,
    #[serde(default, rename = "hazard")]
    pub hazards: Vec<Hazard>,
}

/// Safety requirement (SPEC §8) or functional/performance requirement (SPEC §12).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RequirementKind {
    Safety,
    Functional,
}

/// Verification methods (IEC 62304 / ISO 14971 vocabulary).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VerificationMethod {
    Test,
    FaultInjection,
    Analysis,
    Inspection,
    Demonstration,
}

/// Which kind of recorded result a machine-checked acceptance metric is read from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MetricSource {
    /// A column of the campaign's results.json rows (see [`super::inputs::CampaignRow`]).
    Campaign,
    /// A value of each run's summary.json (see [`super::inputs::RunSummary::metric`]).
    Runs,
}

/// Metrics a campaign row provides.
pub const CAMPAIGN_METRICS: &[&str] = &["peak_d_rcm_um", "peak_depth_um", "peak_tip_speed_mm_s", "latency_ms", "latency_cycles"];
/// Metrics a run summary provides.
pub const RUN_METRICS: &[&str] = &["final_depth_error_um", "max_d_rcm_um", "max_tip_speed_mm_s"];

/// Quantitative acceptance criterion. `limit` is an upper bound on `metric` when a metric is
/// given (checked against every matching campaign row or run); otherwise the linked tests assert it.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Acceptance {
    pub criterion: String,
    pub limit: f64,
    pub unit: String,
    #[serde(default)]
    pub metric: Option<String>,
    #[serde(default)]
    pub source: Option<MetricSource>,
}

/// Links from a requirement to what verifies it.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VerifiedBy {
    /// Test-name patterns (`*` and `?` globs), matched against `binary::path::test` or any
    /// `::`-suffix of it.
    #[serde(default)]
    pub tests: Vec<String>,
    /// Campaign case or fault id patterns (globs).
    #[serde(default)]
    pub campaign: Vec<String>,
}

/// One requirement of `specs/requirements.toml`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Requirement {
    pub id: String,
    pub kind: RequirementKind,
    pub title: String,
    pub text: String,
    pub rationale: String,
    /// Hazard ids (`H-…`) and document references this requirement comes from.
    pub derived_from: Vec<String>,
    pub verification: Vec<VerificationMethod>,
    pub acceptance: Acceptance,
    #[serde(default)]
    pub verified_by: VerifiedBy,
}

impl Requirement {
    /// True when run summaries are read as evidence for this requirement.
    pub fn uses_runs(&self) -> bool {
        self.acceptance.source == Some(MetricSource::Runs) && self.acceptance.metric.is_some()
    }
}

/// `specs/requirements.toml`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RequirementsFile {
    pub schema_version: u32,
    #[serde(rename = "requirement")]
    pub requirements: Vec<Requirement>,
}

/// One problem found while cross-checking the specs: which file, which id, what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct SpecIssue {
    pub file: PathBuf,
    pub id: String,
    pub reason: String,
}

impl fmt::Display for SpecIssue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}: {}", self.file.display(), self.id, self.reason)
    }
}

/// Both spec files, parsed and validated.
#[derive(Debug, Clone, Serialize)]
pub struct Specs {
    pub hazards_path: PathBuf,
    pub requirements_path: PathBuf,
    pub hazards: HazardsFile,
    pub requirements: RequirementsFile,
    /// Non-fatal findings (e.g. a requirement no control uses).
    pub warnings: Vec<SpecIssue>,
}

impl Specs {
    /// Look a requirement up by id.
    pub fn requirement(&self, id: &str) -> Option<&Requirement> {
        self.requirements.requirements.iter().find(|r| r.id == id)
    }
}

fn read(path: &Path) -> Result<String, ReportError> {
    std::fs::read_to_string(path).map_err(|e| ReportError::Io { path: path.to_owned(), reason: e.to_string() })
}

fn parse<T: serde::de::DeserializeOwned>(path: &Path, text: &str) -> Result<T, ReportError> {
    toml::from_str(text).map_err(|e| ReportError::Toml { file: path.to_owned(), reason: e.to_string() })
}

/// Load and cross-validate both spec files. Fatal problems (dangling ids, a hazard without a
/// control, a control without a requirement, a requirement without evidence links, duplicate
/// ids, non-quantitative acceptance) are all collected and returned together.
pub fn load_specs(hazards_path: &Path, requirements_path: &Path) -> Result<Specs, ReportError> {
    let hazards: HazardsFile = parse(hazards_path, &read(hazards_path)?)?;
    let requirements: RequirementsFile = parse(requirements_path, &read(requirements_path)?)?;
    validate(hazards_path, hazards, requirements_path, requirements)
}

/// Cross-validate already parsed specs (see [`load_specs`]).
pub fn validate(hazards_path: &Path, hazards: HazardsFile, requirements_path: &Path, requirements: RequirementsFile) -> Result<Specs, ReportError> {
    let hp = hazards_path.to_owned();
    let rp = requirements_path.to_owned();
    let mut errors = Vec::new();
    let mut warnings = Vec::new();

    check_headers(&hp, &hazards, &rp, &requirements, &mut errors);
    let uca_ids = check_ucas(&hp, &hazards, &mut errors);
    let req_ids: BTreeMap<&str, &Requirement> = requirements.requirements.iter().map(|r| (r.id.as_str(), r)).collect();
    check_requirement_ids(&rp, &requirements, &mut errors);
    let hazard_ids: BTreeSet<&str> = hazards.hazards.iter().map(|h| h.id.as_str()).collect();
    if hazards.hazards.is_empty() {
        errors.push(issue(&hp, "hazard", "no hazards defined".into()));
    }
    let used = check_hazards(&hp, &hazards, &rp, &uca_ids, &req_ids, &mut errors);
    for u in &hazards.uca {
        if !used.ucas.contains(u.id.as_str()) {
            warnings.push(issue(&hp, &u.id, "unsafe control action not linked to any hazard".into()));
        }
    }
    for r in &requirements.requirements {
        check_requirement(&rp, r, &hp, &hazard_ids, &mut errors);
        if !used.reqs.contains(r.id.as_str()) {
            warnings.push(issue(&rp, &r.id, "requirement is not used by any hazard control".into()));
        }
    }

    if errors.is_empty() {
        Ok(Specs { hazards_path: hp, requirements_path: rp, hazards, requirements, warnings })
    } else {
        Err(ReportError::Validation(errors))
    }
}

/// A problem found in `file` at `id`.
fn issue(file: &Path, id: &str, reason: String) -> SpecIssue {
    SpecIssue { file: file.to_owned(), id: id.to_owned(), reason }
}

/// Schema versions of both files and the bounds of the risk policy.
fn check_headers(hp: &Path, hazards: &HazardsFile, rp: &Path, requirements: &RequirementsFile, errors: &mut Vec<SpecIssue>) {
    if hazards.schema_version != 1 {
        errors.push(issue(hp, "schema_version", format!("unsupported schema_version {} (expected 1)", hazards.schema_version)));
    }
    if requirements.schema_version != 1 {
        errors.push(issue(rp, "schema_version", format!("unsupported schema_version {} (expected 1)", requirements.schema_version)));
    }
    if hazards.risk_policy.acceptable_max > hazards.risk_policy.alarp_max || hazards.risk_policy.alarp_max > 25 {
        errors.push(issue(hp, "risk_policy", "need acceptable_max <= alarp_max <= 25".into()));
    }
}

/// Unsafe control actions: unique ids and STPA types. Returns the ids defined.
fn check_ucas<'a>(hp: &Path, hazards: &'a HazardsFile, errors: &mut Vec<SpecIssue>) -> BTreeSet<&'a str> {
    let mut uca_ids = BTreeSet::new();
    for u in &hazards.uca {
        if !uca_ids.insert(u.id.as_str()) {
            errors.push(issue(hp, &u.id, "duplicate unsafe-control-action id".into()));
        }
        if !["not_provided", "provided", "wrong_timing", "wrong_duration"].contains(&u.uca_type.as_str()) {
            errors.push(issue(hp, &u.id, format!("type `{}` is not an STPA UCA type (not_provided, provided, wrong_timing, wrong_duration)", u.uca_type)));
        }
    }
    uca_ids
}

/// Requirement ids are unique.
fn check_requirement_ids(rp: &Path, requirements: &RequirementsFile, errors: &mut Vec<SpecIssue>) {
    let mut seen_req = BTreeSet::new();
    for r in &requirements.requirements {
        if !seen_req.insert(r.id.as_str()) {
            errors.push(issue(rp, &r.id, "duplicate requirement id".into()));
        }
    }
}

/// The UCA and requirement ids that hazards and their controls reference.
struct Used<'a> {
    ucas: BTreeSet<&'a str>,
    reqs: BTreeSet<&'a str>,
}

/// Hazards and their controls: unique ids, a complete ISO 14971 chain, and links that resolve.
fn check_hazards<'a>(
    hp: &Path,
    hazards: &'a HazardsFile,
    rp: &Path,
    uca_ids: &BTreeSet<&str>,
    req_ids: &BTreeMap<&str, &Requirement>,
    errors: &mut Vec<SpecIssue>,
) -> Used<'a> {
    let mut seen_h = BTreeSet::new();
    let mut seen_ctl = BTreeSet::new();
    let mut used = Used { ucas: BTreeSet::new(), reqs: BTreeSet::new() };
    for h in &hazards.hazards {
        if !seen_h.insert(h.id.as_str()) {
            errors.push(issue(hp, &h.id, "duplicate hazard id".into()));
        }
        if h.sequence_of_events.is_empty() || h.hazardous_situation.trim().is_empty() || h.harm.trim().is_empty() {
            errors.push(issue(hp, &h.id, "ISO 14971 chain incomplete: sequence_of_events, hazardous_situation and harm are required".into()));
        }
        if h.probability_after > h.probability_before {
            errors.push(issue(hp, &h.id, "probability_after is higher than probability_before".into()));
        }
        if h.controls.is_empty() {
            errors.push(issue(hp, &h.id, "hazard has no control".into()));
        }
        if h.uca.is_empty() {
            errors.push(issue(hp, &h.id, "hazard references no STPA unsafe control action".into()));
        }
        for u in &h.uca {
            if !uca_ids.contains(u.as_str()) {
                errors.push(issue(hp, &h.id, format!("unknown unsafe control action `{u}`")));
            }
            used.ucas.insert(u.as_str());
        }
        for c in &h.controls {
            if !seen_ctl.insert(c.id.as_str()) {
                errors.push(issue(hp, &c.id, "duplicate control id".into()));
            }
            if c.requirements.is_empty() {
                errors.push(issue(hp, &c.id, format!("control of {} has no requirement", h.id)));
            }
            for r in &c.requirements {
                if !req_ids.contains_key(r.as_str()) {
                    errors.push(issue(hp, &c.id, format!("requirement `{r}` is not defined in {}", rp.display())));
                }
                used.reqs.insert(r.as_str());
            }
        }
    }
    used
}

/// One requirement: text, derivation, verification, a quantitative acceptance and an evidence link.
fn check_requirement(rp: &Path, r: &Requirement, hp: &Path, hazard_ids: &BTreeSet<&str>, errors: &mut Vec<SpecIssue>) {
    if r.text.trim().is_empty() || r.rationale.trim().is_empty() {
        errors.push(issue(rp, &r.id, "text and rationale are required".into()));
    }
    if r.derived_from.is_empty() {
        errors.push(issue(rp, &r.id, "derived_from is empty".into()));
    }
    for d in &r.derived_from {
        if looks_like_hazard_id(d) && !hazard_ids.contains(d.as_str()) {
            errors.push(issue(rp, &r.id, format!("derived_from hazard `{d}` is not defined in {}", hp.display())));
        }
    }
    if r.verification.is_empty() {
        errors.push(issue(rp, &r.id, "no verification method".into()));
    }
    check_acceptance(rp, r, errors);
    if r.verified_by.tests.is_empty() && r.verified_by.campaign.is_empty() && !r.uses_runs() {
        errors.push(issue(rp, &r.id, "requirement has no evidence link (verified_by.tests, verified_by.campaign or a runs metric)".into()));
    }
    for p in r.verified_by.tests.iter().chain(&r.verified_by.campaign) {
        if p.trim().is_empty() {
            errors.push(issue(rp, &r.id, "empty verified_by pattern".into()));
        }
    }
}

/// The acceptance criterion is quantitative, and a metric names its source and exists there.
fn check_acceptance(rp: &Path, r: &Requirement, errors: &mut Vec<SpecIssue>) {
    if !r.acceptance.limit.is_finite() || r.acceptance.criterion.trim().is_empty() || r.acceptance.unit.trim().is_empty() {
        errors.push(issue(rp, &r.id, "acceptance needs a criterion, a finite limit and a unit".into()));
    }
    match (&r.acceptance.metric, r.acceptance.source) {
        (Some(m), Some(MetricSource::Campaign)) if !CAMPAIGN_METRICS.contains(&m.as_str()) => {
            errors.push(issue(rp, &r.id, format!("acceptance.metric `{m}` is not a campaign metric ({})", CAMPAIGN_METRICS.join(", "))))
        }
        (Some(m), Some(MetricSource::Runs)) if !RUN_METRICS.contains(&m.as_str()) => {
            errors.push(issue(rp, &r.id, format!("acceptance.metric `{m}` is not a run metric ({})", RUN_METRICS.join(", "))))
        }
        (Some(_), None) => errors.push(issue(rp, &r.id, "acceptance.metric given without acceptance.source".into())),
        (None, Some(_)) => errors.push(issue(rp, &r.id, "acceptance.source given without acceptance.metric".into())),
        _ => {}
    }
    if r.acceptance.source == Some(MetricSource::Campaign) && r.verified_by.campaign.is_empty() {
        errors.push(issue(rp, &r.id, "acceptance reads campaign rows but verified_by.campaign is empty".into()));
    }
}

/// Hazard ids are `H-` followed by an alphanumeric tag; other derived_from entries are documents.
fn looks_like_hazard_id(s: &str) -> bool {
    s.strip_prefix("H-").is_some_and(|rest| !rest.is_empty() && rest.chars().all(|c| c.is_ascii_alphanumeric() || c == '-'))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn risk_policy_classifies_scores() {
        let p = RiskPolicy { acceptable_max: 4, alarp_max: 9 };
        assert_eq!(p.classify(Severity::Critical, Probability::Improbable), RiskClass::Acceptable);
        assert_eq!(p.classify(Severity::Serious, Probability::Remote), RiskClass::Alarp);
        assert_eq!(p.classify(Severity::Catastrophic, Probability::Occasional), RiskClass::Unacceptable);
        assert_eq!(Severity::Catastrophic.to_string(), "catastrophic");
    }

    #[test]
    fn hazard_ids_are_recognised_in_derived_from() {
        assert!(looks_like_hazard_id("H-01"));
        assert!(!looks_like_hazard_id("SPEC §8"));
        assert!(!looks_like_hazard_id("H-"));
    }
}
