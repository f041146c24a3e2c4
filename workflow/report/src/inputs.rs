//! Machine-readable results the report reads: fault-injection campaign results (`results.json`,
//! whose schema is defined here so the campaign writer reuses the same types), run summaries
//! (`summary.json`, `timeseries.csv`) and test-runner output (nextest JUnit XML or libtest JSON).
//!
//! Readers are tolerant of missing optional fields, because several tools write these files and
//! older files must still be shown (as stale) rather than rejected.

use super::ReportError;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Version of the `results.json` schema written by `subretinal campaign`.
pub const CAMPAIGN_SCHEMA_VERSION: u32 = 1;

/// `DIR/results.json` of `subretinal campaign --out DIR`: a header and one row per run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CampaignResults {
    /// [`CAMPAIGN_SCHEMA_VERSION`]; lets the report refuse files it would misread.
    #[serde(default = "default_schema")]
    pub schema_version: u32,
    pub header: CampaignHeader,
    /// One row per executed run (case × seed × trigger).
    #[serde(default)]
    pub runs: Vec<CampaignRow>,
}

fn default_schema() -> u32 {
    CAMPAIGN_SCHEMA_VERSION
}

impl CampaignResults {
    /// Write `dir/results.json` (pretty JSON; `dir` is created). For the campaign writer, so
    /// writer and report share one schema.
    pub fn write_to(&self, dir: &Path) -> Result<PathBuf, ReportError> {
        std::fs::create_dir_all(dir).map_err(|e| ReportError::Write { path: dir.to_owned(), reason: e.to_string() })?;
        let path = dir.join("results.json");
        let text = serde_json::to_string_pretty(self).map_err(|e| ReportError::Render(format!("results.json: {e}")))?;
        std::fs::write(&path, text).map_err(|e| ReportError::Write { path: path.clone(), reason: e.to_string() })?;
        Ok(path)
    }
}

/// Provenance of a campaign: the report marks rows stale when `commit` is not the report's commit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CampaignHeader {
    /// `git rev-parse HEAD`, with `-dirty` appended when the tree had changes: use
    /// [`super::current_commit`] so the report compares like with like.
    pub commit: String,
    /// Path of the campaign definition (e.g. `specs/campaigns/standard.toml`).
    pub campaign_file: String,
    /// SHA-256 (hex) of the campaign definition, when known.
    #[serde(default)]
    pub campaign_sha256: Option<String>,
    /// Command line that reproduces the campaign.
    pub command: String,
    /// RFC 3339 UTC start time.
    pub started_at: String,
    /// RFC 3339 UTC end time.
    #[serde(default)]
    pub finished_at: Option<String>,
    /// SHA-256 (hex) over the campaign definition, the fault catalogue, the scenarios, the robot
    /// parameters and the limits the runs used: every shard of one campaign carries the same identity, and a
    /// merge refuses results of any other.
    #[serde(default)]
    pub campaign_identity: Option<String>,
    /// Runs in the whole campaign, over all its shards.
    #[serde(default)]
    pub campaign_runs: Option<usize>,
    /// Which share of the campaign's runs this file holds; `None` for a whole campaign.
    #[serde(default)]
    pub shard: Option<ShardIdentity>,
}

/// Shard `index` of `count`: the campaign's runs whose position k (in the campaign's fixed
/// order) has k mod count = index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardIdentity {
    pub index: usize,
    pub count: usize,
}

/// When a fault was injected.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Trigger {
    /// At a simulated time since the start of the run.
    Time { t_s: f64 },
    /// On entering a workflow phase, optionally delayed.
    Phase {
        phase: String,
        #[serde(default)]
        offset_s: Option<f64>,
    },
    /// At a control-cycle index.
    Cycle { cycle: u64 },
}

/// Outcome of one campaign run as judged by the campaign against the fault's expectations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RowVerdict {
    Pass,
    Fail,
    /// A fault that never changed the motion and so rightly tripped nothing: not a miss, and
    /// not evidence that a detector works.
    Latent,
}

/// One run of a campaign.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CampaignRow {
    /// Campaign case id (e.g. `encoder_bias@insertion`); requirement patterns match it.
    pub case_id: String,
    /// Fault id from specs/faults.toml; `None` for a nominal (fault-free) run.
    #[serde(default)]
    pub fault: Option<String>,
    /// Fault parameters as given in the campaign (free-form).
    #[serde(default)]
    pub params: serde_json::Value,
    /// When the fault was injected; `None` for nominal runs.
    #[serde(default)]
    pub trigger: Option<Trigger>,
    pub seed: u64,
    /// Whether the watchdog (or a check) detected the fault.
    pub detected: bool,
    /// Requirement id (SR-…) whose monitor tripped first.
    #[serde(default)]
    pub detecting_requirement: Option<String>,
    /// Requirement the fault catalogue expects to detect it.
    #[serde(default)]
    pub expected_requirement: Option<String>,
    /// Cycles from injection to detection.
    #[serde(default)]
    pub latency_cycles: Option<u64>,
    /// Milliseconds (simulated) from injection to detection.
    #[serde(default)]
    pub latency_ms: Option<f64>,
    /// The catalogue's maximum allowed detection latency, ms.
    #[serde(default)]
    pub max_latency_ms: Option<f64>,
    /// Hold or retract completed, e-stop engaged.
    pub safe_state_reached: bool,
    /// Peak distance of the needle shaft from the RCM point, µm.
    pub peak_d_rcm_um: f64,
    /// Peak tip depth below the ILM, µm (negative: above the ILM).
    pub peak_depth_um: f64,
    /// Peak tip speed, mm/s.
    pub peak_tip_speed_mm_s: f64,
    pub verdict: RowVerdict,
    /// When the fault first changed the ground-truth motion against its fault-free twin run (s);
    /// `None` for nominal runs and latent faults.
    #[serde(default)]
    pub effect_onset_s: Option<f64>,
    /// Why the campaign judged the row failed (empty for passes).
    #[serde(default)]
    pub reason: Option<String>,
    /// The run's digest (its run summary's): the same scenario, seed and fault give the same
    /// digest wherever the run is executed.
    #[serde(default)]
    pub digest: Option<String>,
}

impl CampaignRow {
    /// Value of a campaign metric by name (see [`super::specs::CAMPAIGN_METRICS`]).
    pub fn metric(&self, name: &str) -> Option<f64> {
        match name {
            "peak_d_rcm_um" => Some(self.peak_d_rcm_um),
            "peak_depth_um" => Some(self.peak_depth_um),
            "peak_tip_speed_mm_s" => Some(self.peak_tip_speed_mm_s),
            "latency_ms" => self.latency_ms,
            "latency_cycles" => self.latency_cycles.map(|c| c as f64),
            _ => None,
        }
    }
}

/// A workflow phase interval of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseSpan {
    pub name: String,
    pub start_s: f64,
    pub end_s: f64,
}

/// `DIR/summary.json` of `subretinal run --out DIR`. All fields but the commit are optional so
/// older or partial summaries still load.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    #[serde(default)]
    pub outcome: Option<String>,
    #[serde(default)]
    pub target_depth_um: Option<f64>,
    #[serde(default)]
    pub final_depth_um: Option<f64>,
    #[serde(default)]
    pub max_d_rcm_um: Option<f64>,
    #[serde(default)]
    pub max_tip_speed_mm_s: Option<f64>,
    #[serde(default)]
    pub phases: Vec<PhaseSpan>,
    #[serde(default)]
    pub trips: Vec<serde_json::Value>,
    #[serde(default)]
    pub perception: Option<serde_json::Value>,
    #[serde(default)]
    pub seed: Option<u64>,
    #[serde(default)]
    pub digest: Option<String>,
    #[serde(default)]
    pub recording: Option<String>,
    /// As [`CampaignHeader::commit`]; a summary without one counts as stale evidence.
    #[serde(default)]
    pub commit: Option<String>,
}

impl RunSummary {
    /// Value of a run metric by name (see [`super::specs::RUN_METRICS`]).
    pub fn metric(&self, name: &str) -> Option<f64> {
        match name {
            "final_depth_error_um" => Some((self.final_depth_um? - self.target_depth_um?).abs()),
            "max_d_rcm_um" => self.max_d_rcm_um,
            "max_tip_speed_mm_s" => self.max_tip_speed_mm_s,
            _ => None,
        }
    }
}

/// Time series of one run (`timeseries.csv`: columns `t_s,depth_um,d_rcm_um`, any order).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TimeSeries {
    pub t_s: Vec<f64>,
    pub depth_um: Vec<Option<f64>>,
    pub d_rcm_um: Vec<Option<f64>>,
}

/// A file read as evidence, with its digest so the register pins exactly what was read.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Artifact {
    pub path: PathBuf,
    pub sha256: String,
}

/// One loaded run directory.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunRecord {
    pub dir: PathBuf,
    pub name: String,
    pub summary: RunSummary,
    pub summary_artifact: Artifact,
    pub timeseries: Option<TimeSeries>,
    pub timeseries_artifact: Option<Artifact>,
}

/// One loaded campaign results file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CampaignRecord {
    pub artifact: Artifact,
    pub results: CampaignResults,
}

/// Outcome of one test case as the runner reported it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TestStatus {
    Passed,
    Failed,
    Skipped,
}

/// One test case.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TestCase {
    /// `binary::path::test` (JUnit: `testsuite@name` `::` `testcase@name`).
    pub name: String,
    /// The test binary (JUnit testsuite; empty for libtest JSON).
    pub binary: String,
    /// The test's path inside its binary.
    pub test: String,
    pub status: TestStatus,
    pub time_s: Option<f64>,
}

/// A test-results file (JUnit XML or libtest JSON lines).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TestRecord {
    pub artifact: Artifact,
    /// Commit the tests ran on: a JUnit `<property name="commit">`, or the sidecar
    /// `<file>.commit`; `None` when unrecorded (then the evidence is stale: provenance unknown).
    pub commit: Option<String>,
    pub cases: Vec<TestCase>,
}

/// SHA-256 of a file's bytes, lower-case hex.
pub fn sha256_file(path: &Path) -> Result<String, ReportError> {
    let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
    Ok(sha256_hex(&bytes))
}

pub use crate::provenance::sha256_hex;

fn io_err(path: &Path, e: std::io::Error) -> ReportError {
    ReportError::Io { path: path.to_owned(), reason: e.to_string() }
}

fn artifact(path: &Path, bytes: &[u8]) -> Artifact {
    Artifact { path: path.to_owned(), sha256: sha256_hex(bytes) }
}

/// Load a campaign's results: `path` is a `results.json` or a directory holding one.
pub fn load_campaign(path: &Path) -> Result<CampaignRecord, ReportError> {
    let file = if path.is_dir() { path.join("results.json") } else { path.to_owned() };
    let bytes = std::fs::read(&file).map_err(|e| io_err(&file, e))?;
    let results: CampaignResults = serde_json::from_slice(&bytes).map_err(|e| ReportError::Parse { file: file.clone(), reason: e.to_string() })?;
    if results.schema_version != CAMPAIGN_SCHEMA_VERSION {
        return Err(ReportError::Parse {
            file,
            reason: format!("schema_version {} is not supported (expected {CAMPAIGN_SCHEMA_VERSION})", results.schema_version),
        });
    }
    Ok(CampaignRecord { artifact: artifact(&file, &bytes), results })
}

/// Load run directories: `path` holds a `summary.json` itself, or sub-directories that do.
pub fn load_runs(path: &Path) -> Result<Vec<RunRecord>, ReportError> {
    if path.join("summary.json").is_file() {
        return Ok(vec![load_run(path)?]);
    }
    let mut dirs: Vec<PathBuf> =
        std::fs::read_dir(path).map_err(|e| io_err(path, e))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.join("summary.json").is_file()).collect();
    dirs.sort();
    if dirs.is_empty() {
        return Err(ReportError::Io { path: path.to_owned(), reason: "no summary.json here or in any sub-directory".into() });
    }
    dirs.iter().map(|d| load_run(d)).collect()
}

fn load_run(dir: &Path) -> Result<RunRecord, ReportError> {
    let file = dir.join("summary.json");
    let bytes = std::fs::read(&file).map_err(|e| io_err(&file, e))?;
    let summary: RunSummary = serde_json::from_slice(&bytes).map_err(|e| ReportError::Parse { file: file.clone(), reason: e.to_string() })?;
    let ts_path = dir.join("timeseries.csv");
    let (timeseries, timeseries_artifact) = if ts_path.is_file() {
        let ts_bytes = std::fs::read(&ts_path).map_err(|e| io_err(&ts_path, e))?;
        let text = String::from_utf8_lossy(&ts_bytes);
        (Some(parse_timeseries(&ts_path, &text)?), Some(artifact(&ts_path, &ts_bytes)))
    } else {
        (None, None)
    };
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| dir.display().to_string());
    Ok(RunRecord { dir: dir.to_owned(), name, summary, summary_artifact: artifact(&file, &bytes), timeseries, timeseries_artifact })
}

/// Parse `timeseries.csv`; unknown columns are ignored, empty cells are gaps.
pub fn parse_timeseries(path: &Path, text: &str) -> Result<TimeSeries, ReportError> {
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').map(str::trim).collect();
    let col = |n: &str| header.iter().position(|h| *h == n);
    let t = col("t_s").ok_or_else(|| ReportError::Parse { file: path.to_owned(), reason: "no `t_s` column".into() })?;
    let (d, r) = (col("depth_um"), col("d_rcm_um"));
    let mut ts = TimeSeries::default();
    for (i, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        let num = |c: Option<usize>| c.and_then(|c| cells.get(c)).and_then(|s| s.parse::<f64>().ok()).filter(|v| v.is_finite());
        let tv = num(Some(t)).ok_or_else(|| ReportError::Parse { file: path.to_owned(), reason: format!("row {}: bad t_s", i + 2) })?;
        ts.t_s.push(tv);
        ts.depth_um.push(num(d));
        ts.d_rcm_um.push(num(r));
    }
    Ok(ts)
}

/// Load test results: nextest/JUnit XML (starts with `<`) or libtest JSON lines.
pub fn load_tests(path: &Path) -> Result<TestRecord, ReportError> {
    let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
    let text = String::from_utf8_lossy(&bytes);
    let (mut commit, cases) = if text.trim_start().starts_with('<') { parse_junit(path, &text)? } else { (None, parse_libtest_json(path, &text)?) };
    let mut sidecar = path.as_os_str().to_owned();
    sidecar.push(".commit");
    if commit.is_none() {
        if let Ok(s) = std::fs::read_to_string(PathBuf::from(sidecar)) {
            let s = s.trim();
            if !s.is_empty() {
                commit = Some(s.to_owned());
            }
        }
    }
    Ok(TestRecord { artifact: artifact(path, &bytes), commit, cases })
}

fn parse_junit(path: &Path, text: &str) -> Result<(Option<String>, Vec<TestCase>), ReportError> {
    let doc = roxmltree::Document::parse(text).map_err(|e| ReportError::Parse { file: path.to_owned(), reason: e.to_string() })?;
    let mut commit = None;
    for p in doc.descendants().filter(|n| n.has_tag_name("property")) {
        if p.attribute("name") == Some("commit") {
            commit = p.attribute("value").map(str::to_owned);
        }
    }
    let mut cases = Vec::new();
    for tc in doc.descendants().filter(|n| n.has_tag_name("testcase")) {
        let case = tc.attribute("name").unwrap_or("");
        let suite = tc.ancestors().find(|a| a.has_tag_name("testsuite")).and_then(|s| s.attribute("name")).or_else(|| tc.attribute("classname")).unwrap_or("");
        let name = if suite.is_empty() { case.to_owned() } else { format!("{suite}::{case}") };
        let child = |t: &str| tc.children().any(|c| c.has_tag_name(t));
        let status = if child("failure") || child("error") {
            TestStatus::Failed
        } else if child("skipped") {
            TestStatus::Skipped
        } else {
            TestStatus::Passed
        };
        cases.push(TestCase { name, binary: suite.to_owned(), test: case.to_owned(), status, time_s: tc.attribute("time").and_then(|t| t.parse().ok()) });
    }
    Ok((commit, cases))
}

fn parse_libtest_json(path: &Path, text: &str) -> Result<Vec<TestCase>, ReportError> {
    let mut cases = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let v: serde_json::Value =
            serde_json::from_str(line).map_err(|e| ReportError::Parse { file: path.to_owned(), reason: format!("line {}: {e}", i + 1) })?;
        if v.get("type").and_then(|t| t.as_str()) != Some("test") {
            continue;
        }
        let status = match v.get("event").and_then(|e| e.as_str()) {
            Some("ok") => TestStatus::Passed,
            Some("failed") | Some("timeout") => TestStatus::Failed,
            Some("ignored") => TestStatus::Skipped,
            _ => continue,
        };
        let name = v.get("name").and_then(|n| n.as_str()).unwrap_or("").to_owned();
        cases.push(TestCase { test: name.clone(), binary: String::new(), name, status, time_s: v.get("exec_time").and_then(|t| t.as_f64()) });
    }
    Ok(cases)
}
