//! The GSN argument in gsn2x's YAML format (element type from the id prefix: `G` goal, `S`
//! strategy, `Sn` solution, `C` context, `A` assumption, `J` justification).
//!
//! Shape: top goal (in the context of intended use, operating limits and commit) → strategy over
//! the hazards of the hazard log → per hazard a goal with three claims: controls implemented,
//! controls effective, residual risk acceptable → solutions (passing evidence records). A claim
//! with any non-passing evidence is `undeveloped: true` and carries a context listing the gaps,
//! so gsn2x draws it as open instead of as a pass.

use super::evidence::{EvidenceRecord, EvidenceStatus};
use super::specs::Specs;
use super::{ClaimStatus, HazardAssessment, ReportError};
use serde::Serialize;
use serde_norway::{Mapping, Value};

/// Kind of GSN element.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GsnKind {
    Goal,
    Strategy,
    Solution,
    Context,
    Assumption,
    Justification,
}

/// One element of the argument.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GsnElement {
    pub id: String,
    pub kind: GsnKind,
    pub text: String,
    pub supported_by: Vec<String>,
    pub in_context_of: Vec<String>,
    pub undeveloped: bool,
    /// gsn2x CSS classes (`pass`, `fail`, `missing`, `stale`).
    pub classes: Vec<String>,
    pub url: Option<String>,
}

/// The whole argument, elements in document order (top goal first).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Gsn {
    pub elements: Vec<GsnElement>,
}

/// Goal id of a hazard claim (`impl`, `eff`, `res`) or of the hazard itself (`""`).
pub fn goal_id(hazard: &str, claim: &str) -> String {
    if claim.is_empty() {
        format!("G-{hazard}")
    } else {
        format!("G-{hazard}-{claim}")
    }
}

/// Solution id of an evidence record.
pub fn solution_id(evidence: &str) -> String {
    format!("Sn-{evidence}")
}

fn el(id: impl Into<String>, kind: GsnKind, text: impl Into<String>) -> GsnElement {
    GsnElement {
        id: id.into(),
        kind,
        text: text.into(),
        supported_by: Vec::new(),
        in_context_of: Vec::new(),
        undeveloped: false,
        classes: Vec::new(),
        url: None,
    }
}

fn class(s: EvidenceStatus) -> String {
    s.to_string()
}

/// Build the argument from the assessed hazards and the evidence register.
pub fn build(specs: &Specs, hazards: &[HazardAssessment], records: &[EvidenceRecord], commit: &str, generated_at: &str, hazards_sha: &str) -> Gsn {
    let meta = &specs.hazards.meta;
    let mut els = Vec::new();
    let mut top = el("G-top", GsnKind::Goal, format!("{} at commit {commit} is acceptably safe for its intended use within its operating limits", meta.system));
    top.in_context_of = vec!["C-use".into(), "C-limits".into(), "C-commit".into()];
    top.supported_by = vec!["S-hazards".into()];
    let mut contexts = vec![
        el("C-use", GsnKind::Context, format!("Intended use: {}", meta.intended_use)),
        el("C-limits", GsnKind::Context, format!("Operating limits: {}", meta.operating_limits)),
        el("C-commit", GsnKind::Context, format!("Evidence generated at {generated_at} from the tests and campaigns of commit {commit}")),
    ];
    for (i, a) in meta.assumptions.iter().enumerate() {
        let id = format!("A-{}", i + 1);
        top.in_context_of.push(id.clone());
        contexts.push(el(id, GsnKind::Assumption, a.clone()));
    }
    let pass = hazards.iter().all(|h| h.covered);
    top.classes.push(if pass { "pass".into() } else { "fail".into() });
    els.push(top);
    els.extend(contexts);

    let mut strat = el(
        "S-hazards",
        GsnKind::Strategy,
        "Argument over each hazard of the hazard log (ISO 14971): its controls are implemented, they are effective, and the residual risk is acceptable",
    );
    strat.in_context_of = vec!["C-hazard-log".into(), "J-risk-policy".into()];
    strat.supported_by = hazards.iter().map(|h| goal_id(&h.id, "")).collect();
    els.push(strat);
    els.push(el("C-hazard-log", GsnKind::Context, format!("Hazard log {} (SHA-256 {hazards_sha}), {} hazards", specs.hazards_path.display(), hazards.len())));
    let p = &specs.hazards.risk_policy;
    els.push(el(
        "J-risk-policy",
        GsnKind::Justification,
        format!(
            "Risk = severity × probability (1–5 each); ≤ {} acceptable, ≤ {} ALARP with written justification, above unacceptable",
            p.acceptable_max, p.alarp_max
        ),
    ));

    let mut solutions: Vec<String> = Vec::new();
    for (h, spec) in hazards.iter().zip(&specs.hazards.hazards) {
        let mut g = el(goal_id(&h.id, ""), GsnKind::Goal, format!("{} ({}) is controlled", h.id, h.title));
        let ctx = format!("C-{}", h.id);
        g.in_context_of.push(ctx.clone());
        g.supported_by = vec![h.implemented.goal.clone(), h.effective.goal.clone(), h.residual.goal.clone()];
        g.classes.push(if h.covered { "pass".into() } else { class(h.status) });
        g.url = Some(format!("report.html#{}", h.id));
        els.push(g);
        els.push(el(
            ctx,
            GsnKind::Context,
            format!(
                "Hazardous situation: {} — Harm: {} — Severity {}, probability {} before / {} after control — STPA: {}",
                spec.hazardous_situation,
                spec.harm,
                spec.severity,
                spec.probability_before,
                spec.probability_after,
                spec.uca.join(", ")
            ),
        ));
        let controls: Vec<String> = spec.controls.iter().map(|c| format!("{} ({}: {})", c.id, c.control_type, c.requirements.join(", "))).collect();
        let claims = [
            (&h.implemented, format!("The controls of {} are implemented: {}", h.id, controls.join("; "))),
            (&h.effective, format!("The controls of {} are effective: injected faults are detected within their latency and a safe state is reached", h.id)),
            (
                &h.residual,
                format!(
                    "The residual risk of {} (severity {} × probability {} after control = {}, {}) is acceptable",
                    h.id, spec.severity, spec.probability_after, h.score_after, h.risk_after
                ),
            ),
        ];
        for (c, text) in claims {
            push_claim(&mut els, &mut solutions, c, text);
        }
    }
    for id in &solutions {
        let ev = id.strip_prefix("Sn-").unwrap_or(id);
        if let Some(r) = records.iter().find(|r| r.id == ev) {
            let c = r.commit.as_deref().unwrap_or("unrecorded");
            let what = if r.requirement.is_empty() { r.hazard.clone().unwrap_or_default() } else { r.requirement.clone() };
            let mut s = el(
                id.clone(),
                GsnKind::Solution,
                format!("{} {} `{}` for {what}: {} passed, {} failed (commit {c})", r.id, r.kind, r.selector, r.counts.passed, r.counts.failed),
            );
            s.classes.push(class(r.status));
            s.url = Some(format!("report.html#{}", r.id));
            els.push(s);
        }
    }
    Gsn { elements: els }
}

fn push_claim(els: &mut Vec<GsnElement>, solutions: &mut Vec<String>, c: &ClaimStatus, text: String) {
    let mut g = el(c.goal.clone(), GsnKind::Goal, text);
    if c.supported {
        g.supported_by = c.evidence.iter().map(|e| solution_id(e)).collect();
        for s in &g.supported_by {
            if !solutions.contains(s) {
                solutions.push(s.clone());
            }
        }
        g.classes.push("pass".into());
        els.push(g);
    } else {
        let ctx = format!("C-{}-gaps", c.goal.trim_start_matches("G-"));
        g.undeveloped = true;
        g.in_context_of.push(ctx.clone());
        g.classes.push(class(c.status));
        els.push(g);
        let mut gap = el(ctx, GsnKind::Context, format!("Not shown ({}): {}", c.status, c.gaps.join(" | ")));
        gap.classes.push(class(c.status));
        els.push(gap);
    }
}

impl Gsn {
    /// Look up an element by id.
    pub fn get(&self, id: &str) -> Option<&GsnElement> {
        self.elements.iter().find(|e| e.id == id)
    }

    /// gsn2x YAML: a mapping from element id to `text`, `supportedBy`, `inContextOf`,
    /// `undeveloped`, `classes`, `url`.
    pub fn to_yaml(&self) -> Result<String, ReportError> {
        let mut root = Mapping::new();
        for e in &self.elements {
            let mut m = Mapping::new();
            m.insert("text".into(), Value::String(e.text.clone()));
            let list = |v: &[String]| Value::Sequence(v.iter().map(|s| Value::String(s.clone())).collect());
            if !e.supported_by.is_empty() {
                m.insert("supportedBy".into(), list(&e.supported_by));
            }
            if !e.in_context_of.is_empty() {
                m.insert("inContextOf".into(), list(&e.in_context_of));
            }
            if e.undeveloped {
                m.insert("undeveloped".into(), Value::Bool(true));
            }
            if !e.classes.is_empty() {
                m.insert("classes".into(), list(&e.classes));
            }
            if let Some(u) = &e.url {
                m.insert("url".into(), Value::String(u.clone()));
            }
            root.insert(Value::String(e.id.clone()), Value::Mapping(m));
        }
        let body = serde_norway::to_string(&root).map_err(|e| ReportError::Render(format!("argument.gsn.yaml: {e}")))?;
        Ok(format!("# GSN argument in gsn2x YAML, generated by `subretinal report`.\n# Render: gsn2x argument.gsn.yaml\n{body}"))
    }
}
