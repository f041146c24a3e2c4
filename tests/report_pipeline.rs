//! Evidence report logic on fixture results (tests/fixtures/report/): a passing commit covers
//! every hazard; failing, missing and stale evidence never shows as a pass.

use std::path::PathBuf;
use subretinal::report::{self, build_report, write_report, EvidenceKind, EvidenceStatus, Report, ReportInputs, Verdict};

const COMMIT: &str = "fixture-commit-0001";

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn fx(p: &str) -> PathBuf {
    root().join("tests/fixtures/report").join(p)
}

fn inputs() -> ReportInputs {
    let mut i = ReportInputs::new(&root(), COMMIT);
    i.generated_at = "2026-12-13T21:00:00Z".into();
    i
}

fn passing() -> ReportInputs {
    let mut i = inputs();
    i.test_results = vec![fx("pass/junit.xml")];
    i.campaign_results = vec![fx("pass/campaign")];
    i.runs = vec![fx("pass/runs")];
    i
}

/// A fresh scratch directory under the target dir (no tempfile dependency).
fn scratch(name: &str) -> PathBuf {
    let d = root().join("target/report-tests").join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("create scratch dir");
    d
}

fn non_pass(r: &Report) -> Vec<String> {
    r.evidence
        .iter()
        .filter(|e| e.status != EvidenceStatus::Pass)
        .map(|e| format!("{} {} {} {}: {}", e.id, e.requirement, e.kind, e.selector, e.reason))
        .collect()
}

#[test]
fn passing_commit_covers_every_hazard() {
    let r = build_report(&passing()).expect("report builds");
    assert!(non_pass(&r).is_empty(), "non-passing evidence: {:#?}", non_pass(&r));
    assert_eq!(r.verdict, Verdict::Green, "{:?}", r.verdict_reasons);
    assert!(r.hazards.len() >= 10);
    for h in &r.hazards {
        assert!(h.covered, "{} not covered: {:?} {:?} {:?}", h.id, h.implemented.gaps, h.effective.gaps, h.residual.gaps);
        for claim in [&h.implemented, &h.effective, &h.residual] {
            let g = r.gsn.get(&claim.goal).expect("claim goal in GSN");
            assert!(!g.undeveloped && !g.supported_by.is_empty(), "{} should be supported", g.id);
        }
    }
    for c in &r.coverage {
        assert_eq!(c.verified, c.total, "coverage of {}", c.level);
    }
    // Every requirement has test or campaign/run evidence; every record carries digests and a command.
    for req in &r.requirements {
        assert_eq!(req.status, EvidenceStatus::Pass, "{}", req.id);
        assert!(!req.evidence.is_empty());
    }
    for e in &r.evidence {
        assert!(!e.artifacts.is_empty() && e.artifacts.iter().all(|a| a.sha256.len() == 64), "{} artifacts", e.id);
        assert!(!e.command.is_empty(), "{} command", e.id);
    }
    let camp = r.evidence.iter().find(|e| e.kind == EvidenceKind::Campaign).expect("campaign evidence");
    assert_eq!(camp.seeds, vec![1, 2]);
    assert_eq!(camp.commit.as_deref(), Some(COMMIT));
    // The one test no requirement links to is counted, not lost.
    assert_eq!(r.unmapped.tests_passed, 1);
    assert_eq!(r.plots.depth.len(), 2);
    assert!(!r.plots.latency.is_empty());
}

#[test]
fn written_files_are_consistent() {
    let r = build_report(&passing()).expect("report builds");
    let out = scratch("written");
    let files = write_report(&r, &out).expect("written");
    assert_eq!(files.len(), 4);
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("evidence.json")).expect("evidence.json")).expect("json");
    assert_eq!(json["verdict"], "green");
    assert_eq!(json["commit"], COMMIT);
    let md = std::fs::read_to_string(out.join("report.md")).expect("report.md");
    let html = std::fs::read_to_string(out.join("report.html")).expect("report.html");
    for h in &r.hazards {
        assert!(md.contains(&h.id) && html.contains(&h.id), "{} in md/html", h.id);
    }
    assert!(md.contains("Verdict: 🟢 GREEN"));
    assert!(!html.contains("<script") && !html.contains("src=\"http"), "self-contained");
    assert_eq!(html.matches("<svg").count(), 3);
}

#[test]
fn failing_campaign_row_makes_its_goal_undeveloped_and_the_verdict_red() {
    let mut i = passing();
    i.campaign_results = vec![fx("fail/results.json")];
    let r = build_report(&i).expect("report builds");
    assert_eq!(r.verdict, Verdict::Red);
    // encoder_bias verifies SR-PLAUS, the control of H-06.
    let failed: Vec<_> = r.evidence.iter().filter(|e| e.status == EvidenceStatus::Fail).collect();
    assert_eq!(failed.len(), 1, "{failed:#?}");
    assert_eq!(failed[0].requirement, "SR-PLAUS");
    assert_eq!(failed[0].counts.failed, 1);
    assert!(failed[0].reason.contains("encoder.bias"), "{}", failed[0].reason);
    let h6 = r.hazard("H-06").expect("H-06");
    assert!(!h6.covered && !h6.effective.supported);
    assert_eq!(h6.effective.status, EvidenceStatus::Fail);
    assert!(h6.implemented.supported, "tests still pass");
    assert!(!h6.residual.supported, "residual rests on effective controls");
    let g = r.gsn.get(&h6.effective.goal).expect("goal");
    assert!(g.undeveloped && g.supported_by.is_empty());
    assert!(g.classes.contains(&"fail".to_owned()));
    let gap = r.gsn.get(&g.in_context_of[0]).expect("gap context");
    assert!(gap.text.contains(&failed[0].id), "{}", gap.text);
    // No solution for the failed record anywhere in the argument.
    assert!(r.gsn.get(&format!("Sn-{}", failed[0].id)).is_none());
    // Unaffected hazards stay covered.
    assert!(r.hazard("H-01").expect("H-01").covered);
    let html = report::render::html(&r);
    assert!(html.contains("Verdict: RED") && html.contains("UNDEVELOPED"));
}

#[test]
fn failing_test_makes_implementation_goals_undeveloped() {
    let mut i = passing();
    i.test_results = vec![fx("junit_failing.xml")];
    let r = build_report(&i).expect("report builds");
    assert_eq!(r.verdict, Verdict::Red);
    for h in ["H-02", "H-10", "H-12"] {
        let a = r.hazard(h).expect("hazard");
        assert_eq!(a.implemented.status, EvidenceStatus::Fail, "{h}");
        assert!(r.gsn.get(&a.implemented.goal).expect("goal").undeveloped);
    }
    assert!(r.hazard("H-03").expect("H-03").covered);
}

#[test]
fn stale_campaign_is_marked_stale_never_pass() {
    let mut i = passing();
    i.campaign_results = vec![fx("stale/results.json")];
    let r = build_report(&i).expect("report builds");
    let camp: Vec<_> = r.evidence.iter().filter(|e| e.kind == EvidenceKind::Campaign).collect();
    assert!(!camp.is_empty());
    for e in &camp {
        assert_eq!(e.status, EvidenceStatus::Stale, "{}", e.id);
        assert!(e.reason.contains("0123456789abcdef"), "{}", e.reason);
    }
    assert_ne!(r.verdict, Verdict::Green);
    assert_eq!(r.verdict, Verdict::Amber, "stale is incomplete, not failed: {:?}", r.verdict_reasons);
    for h in &r.hazards {
        assert!(!h.effective.supported, "{}", h.id);
        assert!(r.gsn.get(&h.effective.goal).expect("goal").undeveloped);
    }
    let md = report::render::markdown(&r);
    assert!(md.contains("| stale |"));
}

#[test]
fn test_results_without_a_recorded_commit_are_stale() {
    let mut i = passing();
    i.test_results = vec![fx("junit_no_commit.xml")];
    let r = build_report(&i).expect("report builds");
    let tests: Vec<_> = r.evidence.iter().filter(|e| e.kind == EvidenceKind::Test).collect();
    assert!(tests.iter().all(|e| e.status == EvidenceStatus::Stale));
    assert!(tests[0].reason.contains("no commit recorded"));
    assert_eq!(r.verdict, Verdict::Amber);
}

#[test]
fn sidecar_commit_file_gives_provenance() {
    let d = scratch("sidecar");
    let f = d.join("junit.xml");
    std::fs::copy(fx("junit_no_commit.xml"), &f).expect("copy");
    std::fs::write(d.join("junit.xml.commit"), format!("{COMMIT}\n")).expect("sidecar");
    let mut i = passing();
    i.test_results = vec![f];
    let r = build_report(&i).expect("report builds");
    assert_eq!(r.verdict, Verdict::Green, "{:?}", r.verdict_reasons);
}

#[test]
fn no_results_means_everything_missing() {
    let r = build_report(&inputs()).expect("report builds");
    assert_eq!(r.verdict, Verdict::Amber);
    assert!(r.hazards.iter().all(|h| !h.covered));
    let verifying: Vec<_> = r.evidence.iter().filter(|e| e.kind != EvidenceKind::Analysis).collect();
    assert!(verifying.iter().all(|e| e.status == EvidenceStatus::Missing));
    assert!(r.coverage.iter().all(|c| c.verified == 0 || c.level == "evidence records"));
}

#[test]
fn metric_over_its_limit_fails_even_when_the_campaign_said_pass() {
    let text = std::fs::read_to_string(fx("pass/campaign/results.json")).expect("fixture");
    let mut v: serde_json::Value = serde_json::from_str(&text).expect("json");
    for row in v["runs"].as_array_mut().expect("runs") {
        if row["fault"] == "perception.depth_bias" {
            row["peak_depth_um"] = serde_json::json!(240.0);
        }
    }
    let d = scratch("metric");
    std::fs::write(d.join("results.json"), serde_json::to_string(&v).expect("ser")).expect("write");
    let mut i = passing();
    i.campaign_results = vec![d];
    let r = build_report(&i).expect("report builds");
    let bad: Vec<_> = r.evidence.iter().filter(|e| e.status == EvidenceStatus::Fail).collect();
    assert_eq!(bad.len(), 1, "{bad:#?}");
    assert_eq!(bad[0].requirement, "SR-DEPTH");
    assert_eq!(bad[0].worst_value, Some(240.0));
    assert_eq!(r.verdict, Verdict::Red);
    assert!(!r.hazard("H-02").expect("H-02").effective.supported);
}

#[test]
fn run_outside_depth_tolerance_fails_the_functional_requirement() {
    let d = scratch("runs");
    for run in ["run-seed-1", "run-seed-2"] {
        let src = fx("pass/runs").join(run);
        let dst = d.join(run);
        std::fs::create_dir_all(&dst).expect("mkdir");
        let mut s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(src.join("summary.json")).expect("summary")).expect("json");
        if run == "run-seed-2" {
            s["final_depth_um"] = serde_json::json!(215.0);
        }
        // Older summaries may lack optional fields: drop some.
        s.as_object_mut().expect("object").remove("phases");
        std::fs::write(dst.join("summary.json"), s.to_string()).expect("write");
    }
    let mut i = passing();
    i.runs = vec![d];
    let r = build_report(&i).expect("report builds");
    let rec = r.evidence.iter().find(|e| e.requirement == "FR-DEPTH-ACC" && e.kind == EvidenceKind::Run).expect("run record");
    assert_eq!(rec.status, EvidenceStatus::Fail);
    assert_eq!(rec.counts.failed, 1);
    assert_eq!(rec.worst_value, Some(15.0));
    assert_eq!(r.verdict, Verdict::Red);
    assert!(r.plots.depth.is_empty(), "no time series in these runs");
}

#[test]
fn libtest_json_is_read() {
    let t = report::inputs::load_tests(&fx("libtest.json")).expect("libtest json");
    assert_eq!(t.cases.len(), 3);
    assert_eq!(t.commit, None);
    let statuses: Vec<_> = t.cases.iter().map(|c| c.status).collect();
    use report::inputs::TestStatus::*;
    assert_eq!(statuses, vec![Passed, Failed, Skipped]);
}

#[test]
fn campaign_schema_round_trips() {
    let c = report::inputs::load_campaign(&fx("pass/campaign")).expect("campaign");
    let back: report::CampaignResults = serde_json::from_str(&serde_json::to_string(&c.results).expect("ser")).expect("de");
    assert_eq!(back, c.results);
    let written = c.results.write_to(&scratch("campaign-write")).expect("write");
    assert_eq!(report::inputs::load_campaign(&written).expect("reload").results, c.results);
    assert!(c.results.runs.iter().any(|r| r.fault.is_none() && r.trigger.is_none()));
    assert!(matches!(c.results.runs[1].trigger, Some(report::Trigger::Phase { .. } | report::Trigger::Time { .. })));
}

#[test]
fn glob_patterns_match_test_paths() {
    use report::evidence::test_matches;
    assert!(test_matches("fault_injection::encoder_bias_*", "subretinal::fault_injection::encoder_bias_is_detected"));
    assert!(test_matches("monitors::rcm::*", "safety::monitors::rcm::tests::trips"));
    assert!(test_matches("*blind*", "subretinal::fault_injection::blind_advance"));
    assert!(!test_matches("monitors::rcm::*", "safety::monitors::speed::tests::rcm"));
    assert!(test_matches("segmentation::*near_truth", "perception::segmentation::tests::segments_needle_and_visual_tip_near_truth"));
}

#[test]
fn cli_writes_the_report_from_given_results() {
    let out = scratch("cli");
    let args = subretinal::cli::report::ReportArgs {
        campaign_results: vec![fx("pass/campaign")],
        test_results: vec![fx("pass/junit.xml")],
        runs: vec![fx("pass/runs")],
        out: out.clone(),
        hazards: root().join("specs/hazards.toml"),
        requirements: root().join("specs/requirements.toml"),
        quick: false,
        strict: false,
    };
    // The fixtures are of another commit than the checkout: the CLI must call them stale.
    subretinal::cli::report::run_report_cli(&args).expect("cli runs");
    for f in report::REPORT_FILES {
        assert!(out.join(f).is_file(), "{f}");
    }
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("evidence.json")).expect("json")).expect("json");
    assert_ne!(json["verdict"], "green", "fixtures of another commit cannot make this commit green");
    let strict = subretinal::cli::report::ReportArgs { strict: true, ..args };
    assert!(subretinal::cli::report::run_report_cli(&strict).is_err());
}

#[test]
fn current_commit_is_head_with_dirty_marker() {
    let c = report::current_commit(&root()).expect("inside a git checkout");
    let head = c.strip_suffix("-dirty").unwrap_or(&c);
    assert_eq!(head.len(), 40, "{c}");
    assert!(head.chars().all(|ch| ch.is_ascii_hexdigit()), "{c}");
}
