//! specs/hazards.toml and specs/requirements.toml: the real files are complete and consistent,
//! and broken links are errors that name the file and the id.

use std::path::{Path, PathBuf};
use subretinal::report::specs::{load_specs, ControlType};
use subretinal::report::ReportError;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn real() -> (PathBuf, PathBuf) {
    (root().join("specs/hazards.toml"), root().join("specs/requirements.toml"))
}

/// Write edited copies of the real specs to a scratch dir and load them.
fn load_edited(
    name: &str,
    edit_h: impl Fn(String) -> String,
    edit_r: impl Fn(String) -> String,
) -> (Result<subretinal::report::specs::Specs, ReportError>, PathBuf, PathBuf) {
    let d = root().join("target/report-tests").join(format!("specs-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("scratch");
    let (h, r) = real();
    let hp = d.join("hazards.toml");
    let rp = d.join("requirements.toml");
    std::fs::write(&hp, edit_h(std::fs::read_to_string(h).expect("hazards"))).expect("write");
    std::fs::write(&rp, edit_r(std::fs::read_to_string(r).expect("requirements"))).expect("write");
    (load_specs(&hp, &rp), hp, rp)
}

fn issues(e: ReportError) -> Vec<(PathBuf, String, String)> {
    match e {
        ReportError::Validation(v) => v.into_iter().map(|i| (i.file, i.id, i.reason)).collect(),
        other => panic!("expected a validation error, got {other}"),
    }
}

#[test]
fn real_specs_are_complete() {
    let (h, r) = real();
    let s = load_specs(&h, &r).unwrap_or_else(|e| panic!("{e}"));
    assert!(s.hazards.hazards.len() >= 10);
    let ids: Vec<&str> = s.requirements.requirements.iter().map(|r| r.id.as_str()).collect();
    for sr in [
        "SR-RCM",
        "SR-SPEED",
        "SR-ACCEL",
        "SR-DEPTH",
        "SR-BLIND",
        "SR-TRACK",
        "SR-PLAUS",
        "SR-TIMING",
        "SR-CONSIST",
        "SR-CAL",
        "SR-MODE",
        "SR-CONFIG",
        "FR-DEPTH-ACC",
        "FR-RCM-ACC",
        "FR-CAL-ACC",
        "FR-LOC-ACC",
    ] {
        assert!(ids.contains(&sr), "{sr} missing from requirements.toml");
    }
    for t in [ControlType::Design, ControlType::Protective, ControlType::Information] {
        assert!(s.hazards.hazards.iter().flat_map(|h| &h.controls).any(|c| c.control_type == t), "no {t} control");
    }
    for h in &s.hazards.hazards {
        assert!(!h.uca.is_empty() && !h.controls.is_empty() && !h.sequence_of_events.is_empty(), "{}", h.id);
        assert!(h.probability_after <= h.probability_before);
    }
    for r in &s.requirements.requirements {
        assert!(r.acceptance.limit.is_finite() && !r.acceptance.unit.is_empty(), "{}", r.id);
    }
    // Every requirement is used by some hazard control.
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
}

#[test]
fn dangling_requirement_of_a_control_names_file_and_control() {
    let (res, hp, _) = load_edited("dangling", |h| h.replacen("requirements = [\"SR-MODE\"]", "requirements = [\"SR-NOPE\"]", 1), |r| r);
    let v = issues(res.expect_err("dangling id must fail"));
    assert!(v.iter().any(|(f, id, why)| f == &hp && id == "CTL-11a" && why.contains("SR-NOPE")), "{v:?}");
    // SR-MODE is now used by no control: a warning, not an error, so only one issue.
    assert_eq!(v.len(), 1, "{v:?}");
}

#[test]
fn hazard_without_control_is_an_error() {
    let cut = |h: String| {
        let start = h.find("[[hazard.control]]\nid = \"CTL-11a\"").expect("CTL-11a block");
        let end = start + h[start..].find("[[hazard]]").expect("next hazard");
        format!("{}{}", &h[..start], &h[end..])
    };
    let (res, hp, _) = load_edited("nocontrol", cut, |r| r);
    let v = issues(res.expect_err("must fail"));
    assert!(v.iter().any(|(f, id, why)| f == &hp && id == "H-11" && why.contains("no control")), "{v:?}");
}

#[test]
fn requirement_without_evidence_links_is_an_error() {
    let strip = |r: String| {
        r.replacen("tests = [\"monitors::mode_rules_*\", \"gate::gate_rejects_wrong_mode_*\", \"fault_injection::command_spike\", \"supervisor_model::*\"]\ncampaign = [\"command.spike*\"]", "", 1)
    };
    let (res, _, rp) = load_edited("noevidence", |h| h, strip);
    let v = issues(res.err().unwrap_or_else(|| panic!("a requirement without evidence links must fail")));
    assert!(v.iter().any(|(f, id, why)| f == &rp && id == "SR-MODE" && why.contains("no evidence link")), "{v:?}");
}

#[test]
fn unknown_hazard_and_uca_references_are_errors() {
    let (res, hp, rp) = load_edited(
        "unknown",
        |h| h.replacen("uca = [\"UCA-07\"]", "uca = [\"UCA-99\"]", 1),
        |r| r.replacen("derived_from = [\"H-11\",", "derived_from = [\"H-77\",", 1),
    );
    let v = issues(res.expect_err("must fail"));
    assert!(v.iter().any(|(f, id, why)| f == &hp && id == "H-06" && why.contains("UCA-99")), "{v:?}");
    assert!(v.iter().any(|(f, id, why)| f == &rp && id == "SR-MODE" && why.contains("H-77")), "{v:?}");
}

#[test]
fn unknown_metric_is_an_error() {
    let (res, _, rp) = load_edited("metric", |h| h, |r| r.replacen("metric = \"peak_depth_um\"", "metric = \"peak_depht_um\"", 1));
    let v = issues(res.expect_err("must fail"));
    assert!(v.iter().any(|(f, id, why)| f == &rp && id == "SR-DEPTH" && why.contains("peak_depht_um")), "{v:?}");
}

#[test]
fn bad_value_is_a_toml_error_naming_the_file() {
    let (res, hp, _) = load_edited("badvalue", |h| h.replacen("severity = \"serious\"", "severity = \"awful\"", 1), |r| r);
    match res {
        Err(ReportError::Toml { file, reason }) => {
            assert_eq!(file, hp);
            assert!(reason.contains("awful") && reason.contains("severity"), "{reason}");
        }
        other => panic!("expected a TOML error, got {other:?}"),
    }
}

#[test]
fn missing_file_names_the_path() {
    let e = load_specs(Path::new("specs/no-such-hazards.toml"), &real().1).expect_err("missing");
    assert!(e.to_string().contains("no-such-hazards.toml"), "{e}");
}
