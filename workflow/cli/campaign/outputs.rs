//! What a campaign writes and prints: `results.json`, `results.csv`, `summary.json` and the
//! per-fault terminal table.

use crate::report::inputs::{CampaignResults, CampaignRow, RowVerdict, Trigger as RowTrigger};
use anyhow::{Context, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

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
