//! argument.gsn.yaml follows gsn2x's rules, checked here independently of the generator by
//! parsing the written YAML: element types from the id prefix (V01), goals and strategies
//! supported or undeveloped (V02) and undeveloped ones unsupported (V03), references of sensible
//! types (V04), unique (V05), not to self (V06), exactly one top-level element which is a goal
//! (C01, C02), every reference defined (C03), no supportedBy cycles (C04), all reachable (C08).

use serde_norway::{Mapping, Value};
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use subretinal::report::{build_report, ReportInputs};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Goal,
    Strategy,
    Solution,
    Context,
    Assumption,
    Justification,
}

fn kind(id: &str) -> Option<Kind> {
    // `Sn` must be tested before `S`.
    if id.starts_with("Sn") {
        Some(Kind::Solution)
    } else if id.starts_with('G') {
        Some(Kind::Goal)
    } else if id.starts_with('S') {
        Some(Kind::Strategy)
    } else if id.starts_with('C') {
        Some(Kind::Context)
    } else if id.starts_with('A') {
        Some(Kind::Assumption)
    } else if id.starts_with('J') {
        Some(Kind::Justification)
    } else {
        None
    }
}

fn refs(m: &Mapping, key: &str) -> Vec<String> {
    match m.get(key) {
        None => Vec::new(),
        Some(Value::Sequence(s)) => s.iter().map(|v| v.as_str().expect("reference is a string").to_owned()).collect(),
        Some(other) => panic!("{key} must be a list ([]), got {other:?}"),
    }
}

/// All gsn2x rule violations of a YAML document.
fn check(yaml: &str) -> Vec<String> {
    let doc: Mapping = serde_norway::from_str(yaml).expect("argument.gsn.yaml is a YAML mapping");
    let mut errs = Vec::new();
    let mut els: BTreeMap<String, (Kind, Mapping)> = BTreeMap::new();
    for (k, v) in &doc {
        let id = k.as_str().expect("ids are strings").to_owned();
        let Some(kd) = kind(&id) else {
            errs.push(format!("V01 {id}: unknown prefix"));
            continue;
        };
        let m = v.as_mapping().unwrap_or_else(|| panic!("{id} is not a mapping")).clone();
        if matches!(m.get("text").and_then(Value::as_str), None | Some("")) {
            errs.push(format!("{id}: no text"));
        }
        els.insert(id, (kd, m));
    }
    let mut referenced = BTreeSet::new();
    for (id, (kd, m)) in &els {
        let sup = refs(m, "supportedBy");
        let ctx = refs(m, "inContextOf");
        let undeveloped = m.get("undeveloped").and_then(Value::as_bool).unwrap_or(false);
        if matches!(kd, Kind::Goal | Kind::Strategy) {
            if sup.is_empty() && !undeveloped {
                errs.push(format!("V02 {id}: neither supported nor undeveloped"));
            }
            if !sup.is_empty() && undeveloped {
                errs.push(format!("V03 {id}: undeveloped but supported"));
            }
        } else if !sup.is_empty() || undeveloped {
            errs.push(format!("V04 {id}: {kd:?} cannot be supported or undeveloped"));
        }
        if matches!(kd, Kind::Solution | Kind::Context | Kind::Assumption | Kind::Justification) && !ctx.is_empty() {
            errs.push(format!("V04 {id}: {kd:?} cannot have a context"));
        }
        for (list, allowed, name) in [
            (&sup, &[Kind::Goal, Kind::Strategy, Kind::Solution][..], "supportedBy"),
            (&ctx, &[Kind::Context, Kind::Assumption, Kind::Justification][..], "inContextOf"),
        ] {
            let uniq: BTreeSet<&String> = list.iter().collect();
            if uniq.len() != list.len() {
                errs.push(format!("V05 {id}: duplicate in {name}"));
            }
            for r in list {
                referenced.insert(r.clone());
                if r == id {
                    errs.push(format!("V06 {id}: refers to itself"));
                }
                match els.get(r) {
                    None => errs.push(format!("C03 {id}: {name} {r} is not defined")),
                    Some((rk, _)) if !allowed.contains(rk) => errs.push(format!("V04 {id}: {name} {r} is a {rk:?}")),
                    _ => {}
                }
            }
        }
    }
    let tops: Vec<&String> = els.keys().filter(|id| !referenced.contains(*id)).collect();
    if tops.len() != 1 {
        errs.push(format!("C01 top-level elements: {tops:?}"));
    }
    if let Some(top) = tops.first() {
        if els[*top].0 != Kind::Goal {
            errs.push(format!("C02 top-level {top} is not a goal"));
        }
        // C04: depth-first search over supportedBy with colours; C08: reachability.
        let mut colour: BTreeMap<&str, u8> = BTreeMap::new();
        fn dfs<'a>(id: &'a str, els: &'a BTreeMap<String, (Kind, Mapping)>, colour: &mut BTreeMap<&'a str, u8>, errs: &mut Vec<String>) {
            colour.insert(id, 1);
            let Some((_, m)) = els.get(id) else { return };
            for key in ["supportedBy", "inContextOf"] {
                let Some(Value::Sequence(s)) = m.get(key) else { continue };
                for r in s.iter().filter_map(Value::as_str) {
                    let Some((rk, _)) = els.get_key_value(r) else { continue };
                    match colour.get(rk.as_str()) {
                        Some(1) if key == "supportedBy" => errs.push(format!("C04 cycle through {id} → {r}")),
                        None => dfs(rk.as_str(), els, colour, errs),
                        _ => {}
                    }
                }
            }
            colour.insert(id, 2);
        }
        dfs(top.as_str(), &els, &mut colour, &mut errs);
        for id in els.keys() {
            if !colour.contains_key(id.as_str()) {
                errs.push(format!("C08 {id} is not reachable from {top}"));
            }
        }
    }
    errs
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn yaml_for(campaign: &str, tests: &str) -> String {
    let mut i = ReportInputs::new(&root(), "fixture-commit-0001");
    let fx = root().join("tests/fixtures/report");
    i.campaign_results = vec![fx.join(campaign)];
    i.test_results = vec![fx.join(tests)];
    i.runs = vec![fx.join("pass/runs")];
    build_report(&i).expect("report builds").gsn.to_yaml().expect("yaml")
}

#[test]
fn passing_argument_follows_gsn2x_rules() {
    let y = yaml_for("pass/campaign", "pass/junit.xml");
    let errs = check(&y);
    assert!(errs.is_empty(), "{errs:#?}");
    assert!(!y.contains("undeveloped: true"), "a fully passing argument has no open goals");
}

#[test]
fn failing_and_stale_arguments_follow_gsn2x_rules_with_undeveloped_goals() {
    for (camp, tests) in [("fail/results.json", "pass/junit.xml"), ("stale/results.json", "junit_failing.xml"), ("stale/results.json", "junit_no_commit.xml")] {
        let y = yaml_for(camp, tests);
        let errs = check(&y);
        assert!(errs.is_empty(), "{camp} {tests}: {errs:#?}");
        assert!(y.contains("undeveloped: true"), "{camp} {tests}");
    }
}

#[test]
fn no_evidence_argument_is_still_well_formed() {
    let i = ReportInputs::new(&root(), "fixture-commit-0001");
    let y = build_report(&i).expect("report").gsn.to_yaml().expect("yaml");
    assert!(check(&y).is_empty(), "{:#?}", check(&y));
    assert!(!y.contains("\nSn-"), "no solution without passing evidence");
}

#[test]
fn checker_catches_rule_violations() {
    let bad = "G1:\n  text: top\n  supportedBy: [S1, S1]\nS1:\n  text: s\n  supportedBy: [G2]\nG2:\n  text: g\n  supportedBy: [S1]\nG3:\n  text: orphan\nC1:\n  text: c\n  supportedBy: [G1]\nX1:\n  text: x\n";
    let errs = check(bad);
    for code in ["V01", "V02", "V04", "V05", "C01", "C04"] {
        assert!(errs.iter().any(|e| e.starts_with(code)), "{code} not caught: {errs:#?}");
    }
}
