//! Joining requirements to executed results: every `verified_by` link of a requirement becomes
//! one or more evidence records with a status that is a pass only when the results exist, come
//! from the report's own commit, and show no failure.

use super::inputs::{Artifact, CampaignRecord, RowVerdict, RunRecord, TestRecord, TestStatus};
use super::specs::{MetricSource, Requirement, Specs};
use serde::Serialize;
use std::collections::BTreeSet;
use std::fmt;

/// What kind of result an evidence record rests on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EvidenceKind {
    /// Automated tests (unit, integration, property).
    Test,
    /// Fault-injection campaign rows.
    Campaign,
    /// Nominal run summaries.
    Run,
    /// Risk-matrix evaluation of the hazard log.
    Analysis,
}

/// Status of a piece of evidence for the report's commit. Only `Pass` supports a goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EvidenceStatus {
    Pass,
    /// Results from another commit, or with no recorded commit.
    Stale,
    /// No result found for the link.
    Missing,
    Fail,
}

impl fmt::Display for EvidenceStatus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Pass => "pass",
            Self::Stale => "stale",
            Self::Missing => "missing",
            Self::Fail => "fail",
        })
    }
}

impl fmt::Display for EvidenceKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Test => "test",
            Self::Campaign => "campaign",
            Self::Run => "run",
            Self::Analysis => "analysis",
        })
    }
}

/// Result counts behind one record.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    pub passed: usize,
    pub failed: usize,
    pub skipped: usize,
}

/// One entry of the evidence register.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvidenceRecord {
    /// `E-001`… in register order.
    pub id: String,
    /// Requirement this record verifies (empty for analysis records).
    pub requirement: String,
    /// Hazard this record concerns (analysis records only).
    pub hazard: Option<String>,
    pub kind: EvidenceKind,
    /// The `verified_by` pattern or metric the record was selected by.
    pub selector: String,
    pub status: EvidenceStatus,
    /// Plain-language explanation of the status.
    pub reason: String,
    pub counts: Counts,
    /// Commit the results were produced on, as recorded.
    pub commit: Option<String>,
    pub seeds: Vec<u64>,
    pub artifacts: Vec<Artifact>,
    /// Shell command that reproduces the result.
    pub command: String,
    /// Matched test names / case ids / run names (at most [`MAX_ITEMS`]).
    pub items: Vec<String>,
    /// Worst value of the acceptance metric, if one was checked.
    pub worst_value: Option<f64>,
}

/// Cap on the item names stored per record, to keep the register readable.
pub const MAX_ITEMS: usize = 40;

/// Results nothing in requirements.toml links to; failures here still turn the verdict red.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Unmapped {
    pub tests_passed: usize,
    pub tests_failed: Vec<String>,
    pub campaign_passed: usize,
    pub campaign_failed: Vec<String>,
}

/// Glob match with `*` (any run, including `::`) and `?` (one character).
pub fn glob_match(pattern: &str, text: &str) -> bool {
    let p: Vec<char> = pattern.chars().collect();
    let t: Vec<char> = text.chars().collect();
    let (mut pi, mut ti, mut star, mut mark) = (0usize, 0usize, None::<usize>, 0usize);
    while ti < t.len() {
        if pi < p.len() && (p[pi] == '?' || p[pi] == t[ti]) {
            pi += 1;
            ti += 1;
        } else if pi < p.len() && p[pi] == '*' {
            star = Some(pi);
            mark = ti;
            pi += 1;
        } else if let Some(s) = star {
            pi = s + 1;
            mark += 1;
            ti = mark;
        } else {
            return false;
        }
    }
    while pi < p.len() && p[pi] == '*' {
        pi += 1;
    }
    pi == p.len()
}

/// A test pattern matches the full `binary::path::test` name or any `::`-suffix of it, so
/// `fault_injection::encoder_bias_*` matches `subretinal::fault_injection::encoder_bias_trips`.
pub fn test_matches(pattern: &str, name: &str) -> bool {
    if glob_match(pattern, name) {
        return true;
    }
    name.match_indices("::").any(|(i, _)| glob_match(pattern, &name[i + 2..]))
}

/// A campaign pattern matches a row's case id or its fault id.
pub fn row_matches(pattern: &str, case_id: &str, fault: Option<&str>) -> bool {
    glob_match(pattern, case_id) || fault.is_some_and(|f| glob_match(pattern, f))
}

fn staleness(recorded: Option<&str>, commit: &str) -> Option<String> {
    match recorded {
        None => Some("no commit recorded with these results: provenance unknown".into()),
        Some(c) if c != commit => Some(format!("results are from commit {c}, not {commit}")),
        Some(_) => None,
    }
}

fn fmt_num(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e9 {
        format!("{v:.0}")
    } else {
        format!("{v:.3}")
    }
}

fn blank(req: &Requirement, kind: EvidenceKind, selector: &str) -> EvidenceRecord {
    EvidenceRecord {
        id: String::new(),
        requirement: req.id.clone(),
        hazard: None,
        kind,
        selector: selector.to_owned(),
        status: EvidenceStatus::Missing,
        reason: String::new(),
        counts: Counts::default(),
        commit: None,
        seeds: Vec::new(),
        artifacts: Vec::new(),
        command: String::new(),
        items: Vec::new(),
        worst_value: None,
    }
}

fn checkout(commit: &str) -> String {
    let base = commit.trim_end_matches("-dirty");
    format!("git checkout {base} && ")
}

/// Build the test, campaign and run records for every requirement, plus what nothing links to.
pub fn collect(specs: &Specs, tests: &[TestRecord], campaigns: &[CampaignRecord], runs: &[RunRecord], commit: &str) -> (Vec<EvidenceRecord>, Unmapped) {
    let mut out = Vec::new();
    let mut used_tests: BTreeSet<(usize, usize)> = BTreeSet::new();
    let mut used_rows: BTreeSet<(usize, usize)> = BTreeSet::new();
    for req in &specs.requirements.requirements {
        for pat in &req.verified_by.tests {
            out.extend(test_records(req, pat, tests, commit, &mut used_tests));
        }
        for pat in &req.verified_by.campaign {
            out.extend(campaign_records(req, pat, campaigns, commit, &mut used_rows));
        }
        if req.uses_runs() {
            out.extend(run_records(req, runs, commit));
        }
    }
    let mut unmapped = Unmapped::default();
    for (fi, f) in tests.iter().enumerate() {
        for (ci, c) in f.cases.iter().enumerate() {
            if used_tests.contains(&(fi, ci)) {
                continue;
            }
            match c.status {
                TestStatus::Passed => unmapped.tests_passed += 1,
                TestStatus::Failed => unmapped.tests_failed.push(c.name.clone()),
                TestStatus::Skipped => {}
            }
        }
    }
    for (fi, f) in campaigns.iter().enumerate() {
        for (ri, r) in f.results.runs.iter().enumerate() {
            if used_rows.contains(&(fi, ri)) {
                continue;
            }
            match r.verdict {
                RowVerdict::Pass | RowVerdict::Latent => unmapped.campaign_passed += 1,
                RowVerdict::Fail => unmapped.campaign_failed.push(format!("{} (seed {})", r.case_id, r.seed)),
            }
        }
    }
    (out, unmapped)
}

fn test_records(req: &Requirement, pat: &str, files: &[TestRecord], commit: &str, used: &mut BTreeSet<(usize, usize)>) -> Vec<EvidenceRecord> {
    if files.is_empty() {
        let mut r = blank(req, EvidenceKind::Test, pat);
        r.reason = "no test results were given to the report".into();
        r.command = format!("{}cargo nextest run --profile ci", checkout(commit));
        return vec![r];
    }
    let mut out = Vec::new();
    for (fi, f) in files.iter().enumerate() {
        let matched: Vec<usize> = f.cases.iter().enumerate().filter(|(_, c)| test_matches(pat, &c.name)).map(|(i, _)| i).collect();
        if matched.is_empty() {
            continue;
        }
        let mut r = blank(req, EvidenceKind::Test, pat);
        r.artifacts.push(f.artifact.clone());
        r.commit = f.commit.clone();
        let mut failed = Vec::new();
        for &i in &matched {
            used.insert((fi, i));
            let c = &f.cases[i];
            match c.status {
                TestStatus::Passed => r.counts.passed += 1,
                TestStatus::Failed => {
                    r.counts.failed += 1;
                    failed.push(c.name.clone());
                }
                TestStatus::Skipped => r.counts.skipped += 1,
            }
            if r.items.len() < MAX_ITEMS {
                r.items.push(c.name.clone());
            }
        }
        let filter = if matched.len() <= 6 {
            matched.iter().map(|&i| format!("test(={})", f.cases[i].test)).collect::<Vec<_>>().join(" | ")
        } else {
            let lit: String = pat.rsplit("::").next().unwrap_or(pat).split(['*', '?']).max_by_key(|s| s.len()).unwrap_or("").to_owned();
            format!("test(~{lit})")
        };
        r.command = format!("{}cargo nextest run --profile ci -E '{filter}'", checkout(f.commit.as_deref().unwrap_or(commit)));
        (r.status, r.reason) = if let Some(why) = staleness(f.commit.as_deref(), commit) {
            (EvidenceStatus::Stale, why)
        } else if r.counts.failed > 0 {
            (EvidenceStatus::Fail, format!("{} of {} matching tests failed: {}", r.counts.failed, matched.len(), failed.join(", ")))
        } else if r.counts.passed == 0 {
            (EvidenceStatus::Missing, "every matching test was skipped".into())
        } else {
            (EvidenceStatus::Pass, format!("{} matching tests passed", r.counts.passed))
        };
        out.push(r);
    }
    if out.is_empty() {
        let mut r = blank(req, EvidenceKind::Test, pat);
        r.artifacts = files.iter().map(|f| f.artifact.clone()).collect();
        r.reason = format!("no executed test matches `{pat}`");
        r.command = format!("{}cargo nextest run --profile ci", checkout(commit));
        out.push(r);
    }
    out
}

fn campaign_records(req: &Requirement, pat: &str, files: &[CampaignRecord], commit: &str, used: &mut BTreeSet<(usize, usize)>) -> Vec<EvidenceRecord> {
    let metric = match (&req.acceptance.metric, req.acceptance.source) {
        (Some(m), Some(MetricSource::Campaign)) => Some(m.as_str()),
        _ => None,
    };
    let mut out = Vec::new();
    for (fi, f) in files.iter().enumerate() {
        let rows: Vec<usize> = f.results.runs.iter().enumerate().filter(|(_, r)| row_matches(pat, &r.case_id, r.fault.as_deref())).map(|(i, _)| i).collect();
        if rows.is_empty() {
            continue;
        }
        let mut r = blank(req, EvidenceKind::Campaign, pat);
        r.artifacts.push(f.artifact.clone());
        r.commit = Some(f.results.header.commit.clone());
        r.command = format!("{}{}", checkout(&f.results.header.commit), f.results.header.command);
        let mut fails = Vec::new();
        let mut seeds = BTreeSet::new();
        for &i in &rows {
            used.insert((fi, i));
            let row = &f.results.runs[i];
            seeds.insert(row.seed);
            let value = metric.and_then(|m| row.metric(m));
            if let Some(v) = value {
                r.worst_value = Some(r.worst_value.map_or(v, |w: f64| w.max(v)));
            }
            let over = value.is_some_and(|v| v > req.acceptance.limit);
            if row.verdict == RowVerdict::Fail || over {
                r.counts.failed += 1;
                let why = if over {
                    format!("{} = {} {} > {}", metric.unwrap_or(""), fmt_num(value.unwrap_or(f64::NAN)), req.acceptance.unit, fmt_num(req.acceptance.limit))
                } else {
                    row.reason.clone().unwrap_or_else(|| "campaign verdict fail".into())
                };
                fails.push(format!("{} seed {}: {why}", row.case_id, row.seed));
            } else {
                r.counts.passed += 1;
            }
            if r.items.len() < MAX_ITEMS && !r.items.contains(&row.case_id) {
                r.items.push(row.case_id.clone());
            }
        }
        r.seeds = seeds.into_iter().collect();
        (r.status, r.reason) = if let Some(why) = staleness(Some(&f.results.header.commit), commit) {
            (EvidenceStatus::Stale, why)
        } else if r.counts.failed > 0 {
            (EvidenceStatus::Fail, format!("{} of {} runs failed: {}", r.counts.failed, rows.len(), fails.join("; ")))
        } else {
            (EvidenceStatus::Pass, format!("{} runs passed", r.counts.passed))
        };
        out.push(r);
    }
    if out.is_empty() {
        let mut r = blank(req, EvidenceKind::Campaign, pat);
        r.artifacts = files.iter().map(|f| f.artifact.clone()).collect();
        r.reason = if files.is_empty() { "no campaign results were given to the report".into() } else { format!("no campaign run matches `{pat}`") };
        r.command = format!("{}subretinal campaign --out out/campaign", checkout(commit));
        out.push(r);
    }
    out
}

fn run_records(req: &Requirement, runs: &[RunRecord], commit: &str) -> Vec<EvidenceRecord> {
    let metric = req.acceptance.metric.as_deref().unwrap_or("");
    let selector = format!("{metric} ≤ {} {}", fmt_num(req.acceptance.limit), req.acceptance.unit);
    let (fresh, stale): (Vec<&RunRecord>, Vec<&RunRecord>) = runs.iter().partition(|r| r.summary.commit.as_deref() == Some(commit));
    let mut out = Vec::new();
    let make = |group: &[&RunRecord]| {
        let mut r = blank(req, EvidenceKind::Run, &selector);
        let mut fails = Vec::new();
        let mut seeds = BTreeSet::new();
        for run in group {
            r.artifacts.push(run.summary_artifact.clone());
            r.artifacts.extend(run.timeseries_artifact.clone());
            seeds.extend(run.summary.seed);
            if r.items.len() < MAX_ITEMS {
                r.items.push(run.name.clone());
            }
            match run.summary.metric(metric) {
                Some(v) => {
                    r.worst_value = Some(r.worst_value.map_or(v, |w: f64| w.max(v)));
                    if v > req.acceptance.limit {
                        r.counts.failed += 1;
                        fails.push(format!("{}: {metric} = {} {}", run.name, fmt_num(v), req.acceptance.unit));
                    } else {
                        r.counts.passed += 1;
                    }
                }
                None => r.counts.skipped += 1,
            }
        }
        r.seeds = seeds.into_iter().collect();
        r.commit = group.first().and_then(|g| g.summary.commit.clone());
        r.command = match r.seeds.first() {
            Some(s) => format!("{}subretinal run --seed {s} --out out/run", checkout(r.commit.as_deref().unwrap_or(commit))),
            None => format!("{}subretinal run --out out/run", checkout(commit)),
        };
        (r, fails)
    };
    if !fresh.is_empty() {
        let (mut r, fails) = make(&fresh);
        (r.status, r.reason) = if r.counts.failed > 0 {
            (EvidenceStatus::Fail, format!("{} of {} runs over the limit: {}", r.counts.failed, fresh.len(), fails.join("; ")))
        } else if r.counts.passed == 0 {
            (EvidenceStatus::Missing, format!("no run summary reports `{metric}`"))
        } else {
            (EvidenceStatus::Pass, format!("{} runs within the limit", r.counts.passed))
        };
        out.push(r);
    }
    if !stale.is_empty() {
        let (mut r, _) = make(&stale);
        let commits: BTreeSet<String> = stale.iter().map(|s| s.summary.commit.clone().unwrap_or_else(|| "unrecorded".into())).collect();
        r.status = EvidenceStatus::Stale;
        r.reason = format!("{} runs from other commits ({}), not {commit}", stale.len(), commits.into_iter().collect::<Vec<_>>().join(", "));
        out.push(r);
    }
    if out.is_empty() {
        let mut r = blank(req, EvidenceKind::Run, &selector);
        r.reason = "no run summaries were given to the report".into();
        r.command = format!("{}subretinal run --out out/run", checkout(commit));
        out.push(r);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn glob_handles_stars_and_question_marks() {
        assert!(glob_match("*", ""));
        assert!(glob_match("a*c", "abbbc"));
        assert!(glob_match("a?c", "abc"));
        assert!(!glob_match("a?c", "ac"));
        assert!(glob_match("encoder_*", "encoder_bias"));
        assert!(!glob_match("encoder_*", "motor_stall"));
        assert!(glob_match("*x*y*", "__x__y__"));
    }

    #[test]
    fn rows_match_by_case_or_fault() {
        assert!(row_matches("encoder_*", "case-7", Some("encoder_drift")));
        assert!(row_matches("nominal*", "nominal", None));
        assert!(!row_matches("eye_*", "nominal", None));
    }

    #[test]
    fn status_order_puts_fail_last() {
        assert!(EvidenceStatus::Pass < EvidenceStatus::Stale);
        assert!(EvidenceStatus::Stale < EvidenceStatus::Missing);
        assert!(EvidenceStatus::Missing < EvidenceStatus::Fail);
    }
}
