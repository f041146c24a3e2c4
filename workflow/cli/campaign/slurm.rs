//! Campaigns on a Slurm cluster: `campaign --slurm` writes a job-array script whose task I runs
//! `campaign --shard I/N` into `OUT/shard-I`, and a merge job that waits for the whole array
//! (`--dependency=afterok`) and merges the shards into `OUT`; both are submitted with
//! `sbatch --parsable`. `campaign status OUT` reads the scheduler's view (`sacct`, or
//! `scontrol` where accounting is off) and the shards' results.

use super::{load_campaign, merge::short, summary_table, CampaignArgs, LoadedCampaign};
use crate::campaign::faults::FaultCatalogue;
use crate::report::inputs::CampaignResults;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The `--slurm` flags of `subretinal campaign`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SlurmArgs {
    /// Submit the campaign to Slurm as a job array of shard tasks and a merge job, instead of
    /// running it here.
    #[arg(long, conflicts_with = "shard")]
    pub slurm: bool,
    /// Shard tasks in the job array (with --slurm; default 4, at most the campaign's runs).
    #[arg(long, requires = "slurm")]
    pub tasks: Option<usize>,
    /// Slurm partition for the array and the merge job (default: the cluster's default).
    #[arg(long, requires = "slurm")]
    pub partition: Option<String>,
    /// Wall-time limit of each shard task, [D-]HH:MM:SS (default: the partition's).
    #[arg(long, requires = "slurm")]
    pub time: Option<String>,
    /// Print the two scripts and the sbatch commands; submit nothing.
    #[arg(long, requires = "slurm")]
    pub dry_run: bool,
}

/// Shard tasks when `--tasks` is not given.
pub const DEFAULT_TASKS: usize = 4;

/// What `campaign --slurm` submitted, kept in `OUT/slurm/submission.json` for `campaign status`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Submission {
    pub campaign: String,
    pub campaign_file: String,
    pub campaign_identity: String,
    pub commit: String,
    pub runs: usize,
    pub tasks: usize,
    pub array_job: String,
    pub merge_job: String,
    pub submitted_at: String,
}

/// Everything the two scripts are made of; all paths absolute (slurmd runs them elsewhere).
#[derive(Debug, Clone, PartialEq)]
pub struct ArrayPlan {
    pub name: String,
    pub binary: PathBuf,
    pub workdir: PathBuf,
    pub out: PathBuf,
    /// `--robot` / `--limits` as given to this command, made absolute.
    pub global_args: Vec<String>,
    /// `--campaign FILE` or `--quick` (nothing for the built-in standard campaign).
    pub campaign_args: Vec<String>,
    pub tasks: usize,
    pub cpus_per_task: usize,
    pub partition: Option<String>,
    pub time: Option<String>,
}

impl ArrayPlan {
    fn directives(&self, job: &str) -> String {
        let mut d = format!("#SBATCH --job-name={}\n#SBATCH --chdir={}\n", quote(&format!("{}-{job}", self.name)), quote_path(&self.workdir));
        if let Some(p) = &self.partition {
            d.push_str(&format!("#SBATCH --partition={p}\n"));
        }
        d
    }

    fn command(&self, sub: &[String]) -> String {
        let mut words = vec![quote_path(&self.binary)];
        words.extend(self.global_args.iter().map(|a| quote(a)));
        words.push("campaign".into());
        words.extend(sub.iter().cloned());
        words.join(" ")
    }

    /// The job-array script: task I runs shard I/N into `OUT/shard-I`.
    pub fn array_script(&self) -> String {
        let mut s = String::from("#!/bin/bash\n");
        s.push_str(&self.directives("shards"));
        s.push_str(&format!("#SBATCH --array=0-{}\n", self.tasks - 1));
        s.push_str(&format!("#SBATCH --ntasks=1\n#SBATCH --cpus-per-task={}\n", self.cpus_per_task));
        if let Some(t) = &self.time {
            s.push_str(&format!("#SBATCH --time={t}\n"));
        }
        s.push_str(&format!("#SBATCH --output={}\n", quote_path(&self.out.join("slurm").join("shard-%a.log"))));
        s.push_str("set -euo pipefail\n");
        let mut sub = self.campaign_args.iter().map(|a| quote(a)).collect::<Vec<_>>();
        sub.push(format!("--shard \"${{SLURM_ARRAY_TASK_ID}}/{}\"", self.tasks));
        sub.push(format!("--jobs \"${{SLURM_CPUS_PER_TASK:-{}}}\"", self.cpus_per_task));
        sub.push(format!("--out {}/shard-\"${{SLURM_ARRAY_TASK_ID}}\"", quote_path(&self.out)));
        // Exit status 1 means some runs failed and the shard's results are written: the merge
        // job judges them, so the task succeeds for its `afterok` dependency.
        s.push_str(&format!("status=0\n{} || status=$?\nif [ \"$status\" -eq 1 ]; then exit 0; fi\nexit \"$status\"\n", self.command(&sub)));
        s
    }

    /// The merge job's script: merge every shard folder into `OUT`.
    pub fn merge_script(&self) -> String {
        let mut s = String::from("#!/bin/bash\n");
        s.push_str(&self.directives("merge"));
        s.push_str("#SBATCH --ntasks=1\n#SBATCH --cpus-per-task=1\n");
        s.push_str(&format!("#SBATCH --output={}\n", quote_path(&self.out.join("slurm").join("merge.log"))));
        s.push_str("set -euo pipefail\n");
        let mut sub = vec!["merge".to_string()];
        sub.extend((0..self.tasks).map(|i| quote_path(&self.out.join(format!("shard-{i}")))));
        sub.push(format!("--out {}", quote_path(&self.out)));
        s.push_str(&format!("exec {}\n", self.command(&sub)));
        s
    }
}

/// Quote a word for bash (single quotes unless it is plainly safe).
fn quote(word: &str) -> String {
    if !word.is_empty() && word.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=:+,%@".contains(c)) {
        word.to_string()
    } else {
        format!("'{}'", word.replace('\'', "'\\''"))
    }
}

fn quote_path(path: &Path) -> String {
    quote(&path.display().to_string())
}

fn absolute(path: &Path) -> Result<PathBuf> {
    if path.is_absolute() {
        return Ok(path.to_owned());
    }
    Ok(std::env::current_dir().context("reading the current directory")?.join(path))
}

/// `--time`: Slurm's `MM`, `MM:SS`, `HH:MM:SS`, `D-HH`, `D-HH:MM` or `D-HH:MM:SS`.
pub fn validate_time(text: &str) -> Result<()> {
    let (days, clock) = match text.split_once('-') {
        Some((d, c)) => (Some(d), c),
        None => (None, text),
    };
    let numbers = |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_digit());
    let parts: Vec<&str> = clock.split(':').collect();
    let ok = days.is_none_or(numbers) && parts.iter().all(|p| numbers(p)) && parts.len() <= 3 && parts.iter().skip(1).all(|p| p.len() <= 2);
    if !ok {
        bail!("--time {text}: expected a Slurm time limit, e.g. 02:00:00 or 1-00:00:00 ([D-]HH:MM:SS, MM or MM:SS)");
    }
    Ok(())
}

fn validate_partition(name: &str) -> Result<()> {
    if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.,".contains(c)) {
        bail!("--partition {name:?}: expected a partition name (letters, digits, - _ . and , between names)");
    }
    Ok(())
}

/// Build the plan of `campaign --slurm`, checking every flag.
pub fn plan(args: &CampaignArgs, loaded: &LoadedCampaign, runs: usize, robot: Option<&Path>, limits: Option<&Path>) -> Result<ArrayPlan> {
    let tasks = args.slurm.tasks.unwrap_or_else(|| DEFAULT_TASKS.min(runs.max(1)));
    if tasks == 0 || tasks > runs {
        bail!("--tasks {tasks}: must be between 1 and the campaign's {runs} runs ({})", loaded.path.display());
    }
    if let Some(p) = &args.slurm.partition {
        validate_partition(p)?;
    }
    if let Some(t) = &args.slurm.time {
        validate_time(t)?;
    }
    let cpus_per_task = args.jobs.unwrap_or(1);
    if cpus_per_task == 0 {
        bail!("--jobs 0: a shard task needs at least one CPU");
    }
    let campaign_args = match (&args.campaign, args.quick) {
        (Some(p), _) => vec!["--campaign".to_string(), absolute(p)?.display().to_string()],
        (None, true) => vec!["--quick".to_string()],
        (None, false) => Vec::new(),
    };
    let mut global_args = Vec::new();
    for (flag, path) in [("--robot", robot), ("--limits", limits)] {
        if let Some(p) = path {
            global_args.extend([flag.to_string(), absolute(p)?.display().to_string()]);
        }
    }
    Ok(ArrayPlan {
        name: format!("subretinal-{}", loaded.file.name),
        binary: std::env::current_exe().context("locating the subretinal binary")?,
        workdir: std::env::current_dir().context("reading the current directory")?,
        out: absolute(&args.out)?,
        global_args,
        campaign_args,
        tasks,
        cpus_per_task,
        partition: args.slurm.partition.clone(),
        time: args.slurm.time.clone(),
    })
}

/// Run `sbatch ARGS` and return the job id it prints (`--parsable`: `ID` or `ID;CLUSTER`).
fn sbatch(args: &[&str]) -> Result<String> {
    let out = Command::new("sbatch").args(args).output().with_context(|| format!("running sbatch {} (is Slurm installed?)", args.join(" ")))?;
    if !out.status.success() {
        bail!("sbatch {} failed ({}): {}", args.join(" "), out.status, String::from_utf8_lossy(&out.stderr).trim());
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let id = text.trim().split(';').next().unwrap_or("").to_string();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        bail!("sbatch {}: expected a job id, got {:?}", args.join(" "), text.trim());
    }
    Ok(id)
}

/// `subretinal campaign --slurm ...`.
pub fn submit_cli(
    args: &CampaignArgs,
    robot_path: Option<&Path>,
    limits_path: Option<&Path>,
    robot: &devices::RobotParams,
    limits: &safety::Limits,
) -> Result<()> {
    let loaded = load_campaign(args)?;
    let runs = loaded.file.expand(&loaded.path, &FaultCatalogue::builtin())?.len();
    let identity = super::campaign_identity(&loaded, robot, limits)?;
    let plan = plan(args, &loaded, runs, robot_path, limits_path)?;
    let (array_script, merge_script) = (plan.array_script(), plan.merge_script());
    let dir = plan.out.join("slurm");
    let (array_path, merge_path) = (dir.join("array.sh"), dir.join("merge.sh"));
    let merge_flags = |id: &str| [format!("--dependency=afterok:{id}"), "--kill-on-invalid-dep=yes".to_string()];
    if args.slurm.dry_run {
        println!("# {}\n{array_script}", array_path.display());
        println!("# {}\n{merge_script}", merge_path.display());
        println!("# submitted as:\nsbatch --parsable {}", quote_path(&array_path));
        println!("sbatch --parsable {} {}", merge_flags("<array job id>").join(" "), quote_path(&merge_path));
        return Ok(());
    }
    let record = dir.join("submission.json");
    if record.exists() {
        bail!("{}: already holds a submitted campaign; give another --out", plan.out.display());
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    std::fs::write(&array_path, &array_script).with_context(|| format!("writing {}", array_path.display()))?;
    std::fs::write(&merge_path, &merge_script).with_context(|| format!("writing {}", merge_path.display()))?;
    let array_job = sbatch(&["--parsable", &array_path.display().to_string()])?;
    let [dep, kill] = merge_flags(&array_job);
    let merge_job = match sbatch(&["--parsable", &dep, &kill, &merge_path.display().to_string()]) {
        Ok(id) => id,
        Err(e) => {
            let cancelled = Command::new("scancel").arg(&array_job).status().is_ok_and(|s| s.success());
            return Err(
                e.context(format!("submitting the merge job (array job {array_job} {})", if cancelled { "cancelled" } else { "could not be cancelled" }))
            );
        }
    };
    let submission = Submission {
        campaign: loaded.file.name.clone(),
        campaign_file: loaded.path.display().to_string(),
        campaign_identity: identity,
        commit: crate::provenance::commit_id(),
        runs,
        tasks: plan.tasks,
        array_job: array_job.clone(),
        merge_job: merge_job.clone(),
        submitted_at: super::now_iso(),
    };
    std::fs::write(&record, serde_json::to_string_pretty(&submission)?).with_context(|| format!("writing {}", record.display()))?;
    println!("campaign {} ({runs} runs): array job {array_job} ({} shard tasks), merge job {merge_job} after it", submission.campaign, plan.tasks);
    println!("  shard results  {}/shard-0 .. shard-{}", plan.out.display(), plan.tasks - 1);
    println!("  logs           {}/shard-<I>.log, merge.log", dir.display());
    println!("  merged results {}/results.json, results.csv, summary.json", plan.out.display());
    println!("  progress       subretinal campaign status {}", plan.out.display());
    Ok(())
}

/// A job's (or array task's) state as the scheduler reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobState {
    pub state: String,
    pub reason: Option<String>,
}

/// Task ids of an array-task field: `3`, `1-4`, `[0-2,5]`, `[0-9%2]`.
fn task_ids(spec: &str) -> Vec<usize> {
    let spec = spec.trim_start_matches('[').trim_end_matches(']');
    let spec = spec.split('%').next().unwrap_or("");
    let mut ids = Vec::new();
    for part in spec.split(',') {
        match part.split_once('-') {
            Some((a, b)) => {
                if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                    ids.extend(a..=b.min(a + 1_000_000));
                }
            }
            None => ids.extend(part.parse::<usize>().ok()),
        }
    }
    ids
}

/// Where a state is known: "array" task I, or the merge job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum JobKey {
    Shard(usize),
    Merge,
}

/// States from `sacct` (accounting on): `JobID|State|Reason` lines.
fn from_sacct(s: &Submission) -> Option<BTreeMap<JobKey, JobState>> {
    let jobs = format!("{},{}", s.array_job, s.merge_job);
    let out = Command::new("sacct").args(["-n", "-P", "-X", "-j", &jobs, "-o", "JobID,State,Reason"]).output().ok()?;
    if !out.status.success() {
        return None;
    }
    let mut states = BTreeMap::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let f: Vec<&str> = line.split('|').collect();
        let (Some(id), Some(state)) = (f.first(), f.get(1)) else { continue };
        let state = JobState {
            state: state.split(' ').next().unwrap_or(state).to_string(),
            reason: f.get(2).filter(|r| !r.is_empty() && **r != "None").map(|r| r.to_string()),
        };
        if *id == s.merge_job {
            states.insert(JobKey::Merge, state);
        } else if let Some(tasks) = id.strip_prefix(&format!("{}_", s.array_job)) {
            for t in task_ids(tasks) {
                states.insert(JobKey::Shard(t), state.clone());
            }
        }
    }
    (!states.is_empty()).then_some(states)
}

/// States from `scontrol -o show job` (accounting off; the controller forgets a job MinJobAge
/// after it ends).
fn from_scontrol(s: &Submission) -> BTreeMap<JobKey, JobState> {
    let mut states = BTreeMap::new();
    for job in [&s.array_job, &s.merge_job] {
        let Ok(out) = Command::new("scontrol").args(["-o", "show", "job", job]).output() else { continue };
        for line in String::from_utf8_lossy(&out.stdout).lines() {
            let fields: BTreeMap<&str, &str> = line.split_whitespace().filter_map(|w| w.split_once('=')).collect();
            let Some(state) = fields.get("JobState") else { continue };
            let state = JobState { state: state.to_string(), reason: fields.get("Reason").filter(|r| **r != "None").map(|r| r.to_string()) };
            match (job == &s.merge_job, fields.get("ArrayTaskId")) {
                (true, _) => {
                    states.insert(JobKey::Merge, state);
                }
                (false, Some(tasks)) => {
                    for t in task_ids(tasks) {
                        states.insert(JobKey::Shard(t), state.clone());
                    }
                }
                (false, None) => {}
            }
        }
    }
    states
}

/// The last progress line (`K/N runs, F failed, T s`) a running shard wrote to its log.
fn last_progress(log: &Path) -> Option<String> {
    let text = std::fs::read_to_string(log).ok()?;
    text.lines().rev().find(|l| l.contains(" runs, ") && l.ends_with(" s")).map(|l| l.trim().to_string())
}

/// The last lines of a failed job's log, indented under its status line.
fn print_log_if_failed(state: Option<&JobState>, log: &Path) {
    let failed =
        state.is_some_and(|s| matches!(s.state.as_str(), "FAILED" | "CANCELLED" | "TIMEOUT" | "OUT_OF_MEMORY" | "NODE_FAIL" | "BOOT_FAIL" | "DEADLINE"));
    if !failed {
        return;
    }
    let text = std::fs::read_to_string(log).unwrap_or_else(|e| format!("(no log: {e})"));
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    println!("             {}:", log.display());
    for line in &lines[lines.len().saturating_sub(5)..] {
        println!("               {line}");
    }
}

/// `subretinal campaign status DIR`.
pub fn status_cli(dir: &Path) -> Result<()> {
    let record = dir.join("slurm").join("submission.json");
    let text = std::fs::read_to_string(&record)
        .with_context(|| format!("reading {} (was {} written by `campaign --slurm --out`?)", record.display(), dir.display()))?;
    let s: Submission = serde_json::from_str(&text).with_context(|| format!("parsing {}", record.display()))?;
    let (states, source) = match from_sacct(&s) {
        Some(states) => (states, "sacct"),
        None => (from_scontrol(&s), "scontrol"),
    };
    println!(
        "campaign {} ({} runs, identity {}, commit {}): array job {} ({} tasks), merge job {}; scheduler states from {source}",
        s.campaign,
        s.runs,
        short(&Some(s.campaign_identity.clone())),
        s.commit,
        s.array_job,
        s.tasks,
        s.merge_job
    );
    let show = |key: JobKey| match states.get(&key) {
        Some(JobState { state, reason: Some(r) }) => format!("{state} ({r})"),
        Some(JobState { state, reason: None }) => state.clone(),
        None => "no record".to_string(),
    };
    let mut with_results = 0;
    for i in 0..s.tasks {
        let file = dir.join(format!("shard-{i}")).join("results.json");
        let results = match std::fs::read(&file) {
            Ok(bytes) => match serde_json::from_slice::<CampaignResults>(&bytes) {
                Ok(r) => {
                    with_results += 1;
                    format!("{} runs, {} failed", r.runs.len(), r.runs.iter().filter(|r| r.verdict == crate::report::RowVerdict::Fail).count())
                }
                Err(e) => format!("unreadable: {e}"),
            },
            Err(_) => {
                let log = dir.join("slurm").join(format!("shard-{i}.log"));
                let progress = last_progress(&log).map(|p| format!(": {p}")).unwrap_or_default();
                format!("no results yet ({} runs to do){progress}", (s.runs + s.tasks - 1 - i) / s.tasks)
            }
        };
        println!("  shard {i:<4} {:<24} {results}", show(JobKey::Shard(i)));
        print_log_if_failed(states.get(&JobKey::Shard(i)), &dir.join("slurm").join(format!("shard-{i}.log")));
    }
    println!("  merge      {:<24} log {}", show(JobKey::Merge), dir.join("slurm").join("merge.log").display());
    print_log_if_failed(states.get(&JobKey::Merge), &dir.join("slurm").join("merge.log"));
    let merged = dir.join("results.json");
    match std::fs::read(&merged).ok().map(|b| serde_json::from_slice::<CampaignResults>(&b)) {
        Some(Ok(r)) if r.header.shard.is_none() && r.header.campaign_identity.as_deref() == Some(s.campaign_identity.as_str()) => {
            println!("{with_results} of {} shards have results; merged into {}:", s.tasks, merged.display());
            print!("{}", summary_table(&r.runs));
        }
        Some(Ok(_)) => bail!("{}: not the merged results of this submission (identity or shard header differs)", merged.display()),
        Some(Err(e)) => bail!("{}: {e}", merged.display()),
        None => println!("{with_results} of {} shards have results; not merged yet", s.tasks),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn array_task_fields_expand() {
        assert_eq!(task_ids("3"), vec![3]);
        assert_eq!(task_ids("1-3"), vec![1, 2, 3]);
        assert_eq!(task_ids("[0-2,5]"), vec![0, 1, 2, 5]);
        assert_eq!(task_ids("[4-5%2]"), vec![4, 5]);
    }

    #[test]
    fn time_limits_follow_slurm_forms() {
        for ok in ["30", "30:00", "02:00:00", "1-00:00:00", "1-12"] {
            assert!(validate_time(ok).is_ok(), "{ok}");
        }
        for bad in ["", "2h", "1:2:3:4", "-01:00", "01:000"] {
            assert!(validate_time(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn words_with_spaces_or_quotes_are_quoted_for_bash() {
        assert_eq!(quote("/a/b-c.toml"), "/a/b-c.toml");
        assert_eq!(quote("/a b/it's"), "'/a b/it'\\''s'");
    }
}
