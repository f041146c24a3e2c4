//! `subretinal report`: provenance (the git commit), and — when no results are given — running
//! the test suite and the standard campaign itself so the report is always of *this* commit.

use anyhow::{bail, Context};
use report::{build_report, current_commit, now_rfc3339, write_report, ReportInputs, Verdict};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Arguments of `subretinal report`. With none of `--campaign-results`, `--test-results`,
/// `--runs`, the command produces the evidence itself: `cargo nextest run --profile ci`
/// (JUnit into OUT/evidence/junit.xml), `subretinal campaign --out OUT/evidence/campaign` and
/// `subretinal run --out OUT/evidence/run-nominal`.
#[derive(Debug, Clone, clap::Args)]
pub struct ReportArgs {
    /// Campaign output directory (with results.json) or a results.json file; repeatable.
    #[arg(long, value_name = "DIR")]
    pub campaign_results: Vec<PathBuf>,
    /// Test results: nextest JUnit XML or libtest JSON lines; repeatable. The commit is read
    /// from a `<property name="commit">` or a sidecar FILE.commit.
    #[arg(long, value_name = "FILE")]
    pub test_results: Vec<PathBuf>,
    /// A run directory (summary.json, timeseries.csv) or a directory of them; repeatable.
    #[arg(long, value_name = "DIR")]
    pub runs: Vec<PathBuf>,
    /// Where report.html, report.md, evidence.json and argument.gsn.yaml go.
    #[arg(long, value_name = "DIR", default_value = "out/report")]
    pub out: PathBuf,
    /// Hazard log.
    #[arg(long, value_name = "FILE", default_value = "specs/hazards.toml")]
    pub hazards: PathBuf,
    /// Requirements.
    #[arg(long, value_name = "FILE", default_value = "specs/requirements.toml")]
    pub requirements: PathBuf,
    /// When producing evidence itself: the quick subset (tests not named slow/soak/stress,
    /// `campaign --quick`) instead of the whole suite and the standard campaign.
    #[arg(long)]
    pub quick: bool,
    /// Exit with an error unless the verdict is green (for CI gates).
    #[arg(long)]
    pub strict: bool,
}

fn secs(d: Duration) -> String {
    format!("{:.1} s", d.as_secs_f64())
}

/// Run the test suite with nextest's `ci` profile and return the JUnit file (copied under
/// `dir`, with a `.commit` sidecar recording the commit the tests ran on).
fn run_tests(repo: &Path, dir: &Path, commit: &str, quick: bool) -> anyhow::Result<PathBuf> {
    // Under `cargo run`, CARGO names the cargo that built us; otherwise the one on PATH.
    let mut cmd = Command::new(std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into()));
    cmd.current_dir(repo).args(["nextest", "run", "--profile", "ci", "--workspace", "--no-fail-fast"]);
    if quick {
        cmd.args(["-E", "not test(/slow|soak|stress/)"]);
    }
    eprintln!("report: running {cmd:?}");
    let status = cmd.status().context("cannot start `cargo nextest` (install cargo-nextest, or pass --test-results FILE)")?;
    let target = std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| repo.join("target"));
    let junit = target.join("nextest/ci/junit.xml");
    if !junit.is_file() {
        bail!("`cargo nextest run --profile ci` ({status}) wrote no {}: .config/nextest.toml needs `[profile.ci.junit] path = \"junit.xml\"`", junit.display());
    }
    if !status.success() {
        eprintln!("report: some tests failed ({status}); they are reported as failed evidence");
    }
    let dest = dir.join("junit.xml");
    std::fs::copy(&junit, &dest).with_context(|| format!("copy {} to {}", junit.display(), dest.display()))?;
    std::fs::write(dir.join("junit.xml.commit"), format!("{commit}\n")).context("write junit.xml.commit")?;
    Ok(dest)
}

/// Copy this very executable next to the evidence before anything runs, so a rebuild during the
/// minutes the test suite takes cannot replace (or delete) the binary the campaign must come from.
fn snapshot_self(dir: &std::path::Path) -> anyhow::Result<std::path::PathBuf> {
    let exe = std::env::current_exe().context("cannot locate the subretinal executable")?;
    let copy = dir.join("subretinal-evidence");
    std::fs::copy(&exe, &copy).with_context(|| format!("copy {} to {}", exe.display(), copy.display()))?;
    Ok(copy)
}

/// Run a subcommand of the snapshot of this executable (so the evidence comes from the same build).
fn run_self(exe: &std::path::Path, args: &[&str], what: &str) -> anyhow::Result<()> {
    eprintln!("report: running {} {}", exe.display(), args.join(" "));
    let out = Command::new(exe).args(args).output().with_context(|| format!("cannot start {}", exe.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        if err.contains("unrecognized subcommand") || err.contains("unexpected argument") {
            bail!(
                "`subretinal {}` is not available in this build, so the {what} cannot be produced; pass its results explicitly instead ({})",
                args[0],
                err.trim()
            );
        }
        // A failing campaign or run still writes its results; they are judged, not trusted.
        eprintln!("report: `subretinal {}` exited with {}: {}", args.join(" "), out.status, err.trim());
    }
    Ok(())
}

/// Check, before minutes are spent on tests, that every tool the evidence run needs exists:
/// `cargo nextest`, and the `campaign` and `run` subcommands of this executable.
fn preflight() -> anyhow::Result<()> {
    let nextest = Command::new(std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into())).args(["nextest", "--version"]).output();
    if !nextest.as_ref().is_ok_and(|o| o.status.success()) {
        bail!("`cargo nextest` is not available: install cargo-nextest, or pass --test-results FILE (and --campaign-results DIR, --runs DIR)");
    }
    let exe = std::env::current_exe().context("cannot locate the subretinal executable")?;
    for sub in ["campaign", "run"] {
        let out = Command::new(&exe).args([sub, "--help"]).output().with_context(|| format!("cannot start {}", exe.display()))?;
        if !out.status.success() {
            bail!(
                "`{} {sub}` is not available in this build, so `report` cannot produce its evidence itself; pass --test-results FILE, --campaign-results DIR and --runs DIR instead",
                exe.display()
            );
        }
    }
    Ok(())
}

/// The `report` subcommand.
pub fn run_report_cli(args: &ReportArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let repo = std::env::current_dir().context("no current directory")?;
    let commit = current_commit(&repo)?;
    let mut inputs = ReportInputs {
        hazards: args.hazards.clone(),
        requirements: args.requirements.clone(),
        campaign_results: args.campaign_results.clone(),
        test_results: args.test_results.clone(),
        runs: args.runs.clone(),
        commit: commit.clone(),
        generated_at: now_rfc3339(),
    };
    let mut timings = Vec::new();
    if inputs.campaign_results.is_empty() && inputs.test_results.is_empty() && inputs.runs.is_empty() {
        // Fail early on bad specs before spending minutes producing evidence.
        report::specs::load_specs(&inputs.hazards, &inputs.requirements)?;
        preflight()?;
        let dir = args.out.join("evidence");
        std::fs::create_dir_all(&dir).with_context(|| format!("create {}", dir.display()))?;
        let exe = snapshot_self(&dir)?;
        let t = Instant::now();
        inputs.test_results.push(run_tests(&repo, &dir, &commit, args.quick)?);
        timings.push(format!("tests {}", secs(t.elapsed())));

        let t = Instant::now();
        let camp = dir.join("campaign");
        let camp_s = camp.to_string_lossy().into_owned();
        let mut cargs = vec!["campaign", "--out", camp_s.as_str()];
        if args.quick {
            cargs.push("--quick");
        }
        run_self(&exe, &cargs, "fault-injection campaign")?;
        if !camp.join("results.json").is_file() {
            bail!("`subretinal {}` wrote no {}", cargs.join(" "), camp.join("results.json").display());
        }
        inputs.campaign_results.push(camp);
        timings.push(format!("campaign {}", secs(t.elapsed())));

        let t = Instant::now();
        let run = dir.join("run-nominal");
        let run_s = run.to_string_lossy().into_owned();
        run_self(&exe, &["run", "--out", run_s.as_str()], "nominal run")?;
        if !run.join("summary.json").is_file() {
            bail!("`subretinal run --out {run_s}` wrote no summary.json");
        }
        inputs.runs.push(run);
        timings.push(format!("nominal run {}", secs(t.elapsed())));
    }
    let t = Instant::now();
    let report = build_report(&inputs)?;
    let written = write_report(&report, &args.out)?;
    timings.push(format!("report {}", secs(t.elapsed())));
    for w in &report.warnings {
        eprintln!("warning: {w}");
    }
    for p in &written {
        println!("wrote {}", p.display());
    }
    let n = report.hazards.len();
    let covered = report.hazards.iter().filter(|h| h.covered).count();
    println!("verdict: {} — {covered}/{n} hazards shown controlled, commit {commit}", report.verdict.to_string().to_uppercase());
    for r in &report.verdict_reasons {
        println!("  {r}");
    }
    println!("took {} ({})", secs(t0.elapsed()), timings.join(", "));
    if args.strict && report.verdict != Verdict::Green {
        bail!("verdict is {} (--strict)", report.verdict);
    }
    Ok(())
}
