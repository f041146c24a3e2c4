//! `subretinal campaign merge DIR...`: join the shards of one campaign into the results a single
//! local run would have written, refusing anything that would mix evidence: shards of another
//! campaign (file, catalogue, scenarios, robot or limits) or commit, a shard twice, a shard missing, a shard
//! short of runs, or a results schema this binary does not read.

use super::{per_fault_summary, summary_table, write_outputs};
use crate::report::inputs::{CampaignHeader, CampaignResults, ShardIdentity, CAMPAIGN_SCHEMA_VERSION};
use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// `subretinal campaign merge DIR... --out OUT`.
pub fn merge_cli(dirs: &[PathBuf], out: &Path) -> Result<()> {
    let merged = merge_shards(dirs)?;
    write_outputs(&merged, out)?;
    print!("{}", summary_table(&merged.runs));
    let faults = per_fault_summary(&merged.runs).len();
    println!("merged {} shards: {} runs over {faults} faults (and nominal) into {}", dirs.len(), merged.runs.len(), out.display());
    Ok(())
}

/// One shard as read from `DIR/results.json`.
struct Shard {
    file: PathBuf,
    shard: ShardIdentity,
    results: CampaignResults,
}

/// Read `dir/results.json`, checking its schema version before its fields, so a file of a newer
/// schema is refused as such rather than as a parse error.
fn read_shard(dir: &Path) -> Result<Shard> {
    let file = dir.join("results.json");
    let text = std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let value: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("parsing {}", file.display()))?;
    match value.get("schema_version").map(|v| v.as_u64()) {
        Some(Some(v)) if v == u64::from(CAMPAIGN_SCHEMA_VERSION) => {}
        Some(v) => crate::bail_input!(
            "{}: schema_version {} is not one this binary reads (it reads {CAMPAIGN_SCHEMA_VERSION})",
            file.display(),
            v.map(|v| v.to_string()).unwrap_or_else(|| "(not a number)".into())
        ),
        None => crate::bail_input!("{}: no schema_version: not a campaign results file", file.display()),
    }
    let results: CampaignResults = serde_json::from_value(value).with_context(|| format!("parsing {}", file.display()))?;
    let Some(shard) = results.header.shard else {
        crate::bail_input!(
            "{}: no shard index/count in its header: a whole campaign's results, or written by a subretinal that did not record shards",
            file.display()
        )
    };
    if results.header.campaign_identity.is_none() {
        crate::bail_input!("{}: no campaign identity in its header: re-run that shard with this subretinal", file.display());
    }
    Ok(Shard { file, shard, results })
}

/// Runs the campaign gives shard `index` of `count` out of `total`.
fn runs_in_shard(total: usize, shard: ShardIdentity) -> usize {
    (total + shard.count - 1 - shard.index) / shard.count
}

/// Merge the shards in `dirs` (any order) into the whole campaign's results, rows in the
/// campaign's own order.
pub fn merge_shards(dirs: &[PathBuf]) -> Result<CampaignResults> {
    let shards = dirs.iter().map(|d| read_shard(d)).collect::<Result<Vec<_>>>()?;
    let first = shards.first().context("campaign merge needs at least one DIR")?;
    let header = &first.results.header;
    let count = first.shard.count;
    let mut by_index: BTreeMap<usize, &Shard> = BTreeMap::new();
    for s in &shards {
        let h = &s.results.header;
        if h.campaign_identity != header.campaign_identity {
            crate::bail_input!(
                "{}: campaign identity {} ({}) differs from {} ({}) of {}: shards of different campaigns, or of a campaign whose file, fault catalogue, scenarios, robot or limits changed, cannot be merged",
                s.file.display(),
                short(&h.campaign_identity),
                h.campaign_file,
                short(&header.campaign_identity),
                header.campaign_file,
                first.file.display()
            );
        }
        if h.commit != header.commit {
            crate::bail_input!(
                "{}: commit {} differs from {} of {}: shards must come from one commit",
                s.file.display(),
                h.commit,
                header.commit,
                first.file.display()
            );
        }
        if s.shard.count != count || h.campaign_runs != header.campaign_runs {
            crate::bail_input!(
                "{}: shard {}/{} of {:?} runs, but {} is a shard of {count} of {:?} runs",
                s.file.display(),
                s.shard.index,
                s.shard.count,
                h.campaign_runs,
                first.file.display(),
                header.campaign_runs
            );
        }
        if let Some(other) = by_index.insert(s.shard.index, s) {
            crate::bail_input!("shard {}/{count} given twice: {} and {}", s.shard.index, other.file.display(), s.file.display());
        }
    }
    let missing: Vec<String> = (0..count).filter(|i| !by_index.contains_key(i)).map(|i| i.to_string()).collect();
    if !missing.is_empty() {
        crate::bail_input!(
            "shard{} {} of {count} missing (given: {})",
            if missing.len() > 1 { "s" } else { "" },
            missing.join(", "),
            dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(" ")
        );
    }
    let total = header.campaign_runs.with_context(|| format!("{}: no campaign_runs in its header", first.file.display()))?;
    for s in by_index.values() {
        let expected = runs_in_shard(total, s.shard);
        if s.results.runs.len() != expected {
            crate::bail_input!("{}: shard {}/{count} holds {} runs, the campaign gives it {expected}", s.file.display(), s.shard.index, s.results.runs.len());
        }
    }
    let runs = (0..total).map(|k| by_index[&(k % count)].results.runs[k / count].clone()).collect();
    let started_at = shards.iter().map(|s| s.results.header.started_at.clone()).min_by_key(|t| unix_seconds(t)).unwrap_or_default();
    let finished_at = shards.iter().filter_map(|s| s.results.header.finished_at.clone()).max_by_key(|t| unix_seconds(t));
    Ok(CampaignResults {
        schema_version: CAMPAIGN_SCHEMA_VERSION,
        header: CampaignHeader {
            commit: header.commit.clone(),
            campaign_file: header.campaign_file.clone(),
            campaign_sha256: header.campaign_sha256.clone(),
            command: whole_campaign_command(&header.command),
            started_at,
            finished_at,
            campaign_identity: header.campaign_identity.clone(),
            campaign_runs: Some(total),
            shard: None,
        },
        runs,
    })
}

/// A shard's command line without its `--shard` and `--out`: the command that runs the whole
/// campaign on one machine.
fn whole_campaign_command(shard_command: &str) -> String {
    let mut out = Vec::new();
    let mut words = shard_command.split(' ');
    while let Some(w) = words.next() {
        match w {
            "--shard" | "--out" | "--jobs" => {
                words.next();
            }
            w if w.starts_with("--shard=") || w.starts_with("--out=") || w.starts_with("--jobs=") => {}
            w => out.push(w),
        }
    }
    out.join(" ")
}

/// Seconds of a `unix:SECONDS` timestamp, for ordering (unknown forms sort first).
fn unix_seconds(t: &str) -> u64 {
    t.strip_prefix("unix:").and_then(|s| s.parse().ok()).unwrap_or(0)
}

/// The first 12 hex digits of an identity, for messages.
pub(crate) fn short(identity: &Option<String>) -> String {
    identity.as_deref().map(|s| s.chars().take(12).collect()).unwrap_or_else(|| "(none)".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shard_sizes_cover_the_campaign_once() {
        for total in 0..20 {
            for count in 1..7 {
                let sum: usize = (0..count).map(|index| runs_in_shard(total, ShardIdentity { index, count })).sum();
                assert_eq!(sum, total, "{total} runs over {count} shards");
                for index in 0..count {
                    let direct = (0..total).filter(|k| k % count == index).count();
                    assert_eq!(runs_in_shard(total, ShardIdentity { index, count }), direct);
                }
            }
        }
    }

    #[test]
    fn the_whole_campaign_command_drops_the_shard_and_its_folder() {
        assert_eq!(
            whole_campaign_command("/bin/subretinal campaign --campaign /c.toml --shard 1/3 --out /o/shard-1 --jobs 2"),
            "/bin/subretinal campaign --campaign /c.toml"
        );
    }
}
