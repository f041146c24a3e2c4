//! report.html (one self-contained file: inline CSS and SVG, no scripts, no external resources)
//! and report.md. Both show the same content: verdict, GSN argument, hazards, trace matrix,
//! coverage, evidence register, plots (HTML only) and warnings.

use super::evidence::EvidenceStatus;
use super::gsn::{GsnElement, GsnKind};
use super::{plots, Report, Verdict};
use std::collections::BTreeSet;
use std::fmt::Write;

/// Escape text for HTML element content and attribute values.
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

fn badge(s: EvidenceStatus) -> String {
    format!(r#"<span class="badge {s}">{}</span>"#, s.to_string().to_uppercase())
}

fn pct(n: usize, d: usize) -> String {
    if d == 0 {
        "–".into()
    } else {
        format!("{:.0} %", 100.0 * n as f64 / d as f64)
    }
}

const CSS: &str = r#"
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px;color:#222;max-width:1400px}
h1{margin-bottom:4px} h2{border-bottom:2px solid #ddd;padding-bottom:4px;margin-top:36px}
table{border-collapse:collapse;margin:8px 0;font-size:13px} th,td{border:1px solid #ccc;padding:4px 6px;vertical-align:top;text-align:left}
th{background:#f2f2f2} code{font-size:12px;background:#f6f6f6;padding:1px 3px}
.badge{display:inline-block;padding:1px 6px;border-radius:3px;font-size:11px;font-weight:bold;color:white}
.badge.pass{background:#2e7d32}.badge.fail{background:#c62828}.badge.missing{background:#6d4c41}.badge.stale{background:#ef6c00}
.verdict{font-size:22px;font-weight:bold;padding:10px 16px;border-radius:6px;display:inline-block;color:white}
.verdict.green{background:#2e7d32}.verdict.amber{background:#ef6c00}.verdict.red{background:#c62828}
.gsn ul{list-style:none;margin:0;padding-left:22px;border-left:1px dashed #bbb}
.gsn li{margin:4px 0}.gsn .el{display:inline-block;padding:3px 8px;border:1px solid #888;border-radius:3px;max-width:1100px}
.gsn .goal{background:#eef5ff}.gsn .strategy{background:#fff8e1;transform:skew(-8deg)}.gsn .solution{background:#e8f5e9;border-radius:14px}
.gsn .context{background:#f5f5f5;border-radius:10px;font-size:12px}.gsn .assumption,.gsn .justification{background:#f3e5f5;border-radius:10px;font-size:12px}
.gsn .undeveloped{border:2px dashed #c62828}.gsn .kind{font-size:10px;color:#555;text-transform:uppercase;margin-right:6px}
.plot{display:block;margin:12px 0;border:1px solid #ddd}
.small{font-size:12px;color:#555}
"#;

fn gsn_tree(report: &Report, id: &str, out: &mut String, seen: &mut BTreeSet<String>) {
    let Some(e) = report.gsn.get(id) else { return };
    let kind = match e.kind {
        GsnKind::Goal => "goal",
        GsnKind::Strategy => "strategy",
        GsnKind::Solution => "solution",
        GsnKind::Context => "context",
        GsnKind::Assumption => "assumption",
        GsnKind::Justification => "justification",
    };
    let status = e.classes.first().map(String::as_str).unwrap_or("");
    let und = if e.undeveloped { " undeveloped" } else { "" };
    let tag = if e.undeveloped { r#" <span class="badge fail">UNDEVELOPED</span>"# } else { "" };
    let st = match status {
        "pass" => badge(EvidenceStatus::Pass),
        "fail" => badge(EvidenceStatus::Fail),
        "missing" => badge(EvidenceStatus::Missing),
        "stale" => badge(EvidenceStatus::Stale),
        _ => String::new(),
    };
    let link = e.url.as_deref().and_then(|u| u.split('#').nth(1)).map(|a| format!(r##" <a href="#{}">→</a>"##, esc(a))).unwrap_or_default();
    let _ = write!(
        out,
        r#"<li><span class="el {kind}{und}" data-gsn="{id}"><span class="kind">{kind} {id}</span>{text}{link} {st}{tag}</span>"#,
        id = esc(&e.id),
        text = esc(&e.text)
    );
    let repeat = !seen.insert(e.id.clone());
    let children: Vec<&String> = e.in_context_of.iter().chain(&e.supported_by).collect();
    if !children.is_empty() && !repeat {
        out.push_str("<ul>");
        for c in children {
            gsn_tree(report, c, out, seen);
        }
        out.push_str("</ul>");
    }
    out.push_str("</li>");
}

/// The self-contained HTML page.
pub fn html(report: &Report) -> String {
    let mut s = String::new();
    html_header(report, &mut s);
    // Coverage first: the numbers a reviewer looks for.
    html_coverage(report, &mut s);
    html_argument(report, &mut s);
    html_hazards(report, &mut s);
    html_ucas(report, &mut s);
    html_trace(report, &mut s);
    html_requirements(report, &mut s);
    html_register(report, &mut s);
    html_unmapped(report, &mut s);
    html_plots(report, &mut s);
    html_warnings(report, &mut s);
    html_inputs(report, &mut s);
    s
}

/// Document head, title line, verdict with its reasons, how to reproduce, section links.
fn html_header(report: &Report, s: &mut String) {
    let v = report.verdict;
    let _ = write!(
        s,
        r#"<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>Safety-case evidence report — {c}</title><style>{CSS}</style></head><body>"#,
        c = esc(&report.commit)
    );
    let _ = write!(
        s,
        "<h1>Safety-case evidence report</h1><p class=\"small\">{} — commit <code>{}</code> — generated {}</p>",
        esc(&report.specs.hazards.meta.system),
        esc(&report.commit),
        esc(&report.generated_at)
    );
    let _ = write!(s, r#"<p><span class="verdict {v}" id="verdict">Verdict: {}</span></p><ul>"#, v.to_string().to_uppercase());
    for r in &report.verdict_reasons {
        let _ = write!(s, "<li>{}</li>", esc(r));
    }
    s.push_str("</ul>");
    let _ = write!(
        s,
        r#"<p class="small">Reproduce: <code>git checkout {} &amp;&amp; subretinal report</code> (runs the tests and the standard campaign itself); each register entry lists its own command.</p>"#,
        esc(report.commit.trim_end_matches("-dirty"))
    );
    s.push_str(r#"<p class="small">Only passing evidence recorded on this commit supports a goal. Failed, missing or stale (other-commit) evidence leaves its goal <b>undeveloped</b>.</p>"#);
    s.push_str(r##"<p class="small">Sections: <a href="#argument">GSN argument</a> · <a href="#hazards">hazards</a> · <a href="#trace">trace matrix</a> · <a href="#coverage">coverage</a> · <a href="#requirements">requirements</a> · <a href="#register">evidence register</a> · <a href="#plots">plots</a> · <a href="#inputs">inputs</a></p>"##);
}

/// Coverage table, one row per trace level.
fn html_coverage(report: &Report, s: &mut String) {
    s.push_str(r#"<h2 id="coverage">Coverage per level</h2><table><tr><th>level</th><th>total</th><th>linked</th><th>verified (pass, this commit)</th></tr>"#);
    for c in &report.coverage {
        let _ = write!(
            s,
            "<tr><td>{}</td><td>{}</td><td>{} ({})</td><td>{} ({})</td></tr>",
            esc(&c.level),
            c.total,
            c.linked,
            pct(c.linked, c.total),
            c.verified,
            pct(c.verified, c.total)
        );
    }
    s.push_str("</table>");
}

/// The GSN argument as a nested list from the top goal.
fn html_argument(report: &Report, s: &mut String) {
    s.push_str(r#"<h2 id="argument">GSN argument</h2><p class="small">Also written as <code>argument.gsn.yaml</code> for gsn2x.</p><div class="gsn"><ul>"#);
    let mut seen = BTreeSet::new();
    if let Some(top) = report.gsn.elements.first() {
        gsn_tree(report, &top.id, s, &mut seen);
    }
    s.push_str("</ul></div>");
}

/// Hazards table: the ISO 14971 chain, risk before and after, controls and claim statuses.
fn html_hazards(report: &Report, s: &mut String) {
    s.push_str(r#"<h2 id="hazards">Hazards (ISO 14971 chain, STPA references)</h2><table><tr><th>id</th><th>hazard</th><th>sequence of events</th><th>hazardous situation</th><th>harm</th><th>severity</th><th>P before → after</th><th>risk before → after</th><th>controls</th><th>UCAs</th><th>implemented</th><th>effective</th><th>residual</th></tr>"#);
    for (h, a) in report.specs.hazards.hazards.iter().zip(&report.hazards) {
        let seq: String = h.sequence_of_events.iter().map(|e| format!("<li>{}</li>", esc(e))).collect();
        let ctl: String = h
            .controls
            .iter()
            .map(|c| format!("<li><b>{}</b> ({}) {} → {}</li>", esc(&c.id), c.control_type, esc(&c.description), esc(&c.requirements.join(", "))))
            .collect();
        let _ = write!(
            s,
            r#"<tr id="{id}"><td><b>{id}</b><br>{st}</td><td><b>{title}</b><br>{hz}</td><td><ol>{seq}</ol></td><td>{hs}</td><td>{harm}</td><td>{sev}</td><td>{pb} → {pa}</td><td>{sb} ({rb}) → {sa} ({ra})</td><td><ul>{ctl}</ul></td><td>{uca}</td><td>{i}</td><td>{e}</td><td>{r}</td></tr>"#,
            id = esc(&h.id),
            st = badge(a.status),
            title = esc(&h.title),
            hz = esc(&h.hazard),
            hs = esc(&h.hazardous_situation),
            harm = esc(&h.harm),
            sev = h.severity,
            pb = h.probability_before,
            pa = h.probability_after,
            sb = a.score_before,
            rb = a.risk_before,
            sa = a.score_after,
            ra = a.risk_after,
            uca = esc(&h.uca.join(", ")),
            i = badge(a.implemented.status),
            e = badge(a.effective.status),
            r = badge(a.residual.status),
        );
    }
    s.push_str("</table>");
}

/// STPA unsafe-control-action table, when the hazard log defines any.
fn html_ucas(report: &Report, s: &mut String) {
    if !report.specs.hazards.uca.is_empty() {
        s.push_str("<h3>STPA unsafe control actions</h3><table><tr><th>id</th><th>controller</th><th>control action</th><th>type</th><th>context</th></tr>");
        for u in &report.specs.hazards.uca {
            let _ = write!(
                s,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                esc(&u.id),
                esc(&u.controller),
                esc(&u.control_action),
                esc(&u.uca_type),
                esc(&u.context)
            );
        }
        s.push_str("</table>");
    }
}

/// Trace matrix, one row per hazard, control and requirement, linked to the evidence.
fn html_trace(report: &Report, s: &mut String) {
    s.push_str(r#"<h2 id="trace">Trace matrix: hazard → control → requirement → evidence</h2><table><tr><th>hazard</th><th>control</th><th>type</th><th>requirement</th><th>evidence</th><th>status</th></tr>"#);
    for t in &report.trace {
        let ev: String = t.evidence.iter().map(|(id, st)| format!(r##"<a href="#{id}">{id}</a> {}"##, badge(*st))).collect::<Vec<_>>().join(" ");
        let _ = write!(
            s,
            r##"<tr><td><a href="#{h}">{h}</a></td><td>{c}</td><td>{ty}</td><td><a href="#{r}">{r}</a></td><td>{ev}</td><td>{st}</td></tr>"##,
            h = esc(&t.hazard),
            c = esc(&t.control),
            ty = t.control_type,
            r = esc(&t.requirement),
            st = badge(t.status)
        );
    }
    s.push_str("</table>");
}

/// Requirements table with acceptance criteria, evidence links and status.
fn html_requirements(report: &Report, s: &mut String) {
    s.push_str(r#"<h2 id="requirements">Requirements</h2><table><tr><th>id</th><th>kind</th><th>title / text</th><th>rationale</th><th>derived from</th><th>verification</th><th>acceptance</th><th>evidence</th><th>status</th></tr>"#);
    for (r, st) in report.specs.requirements.requirements.iter().zip(&report.requirements) {
        let ev: String = st.evidence.iter().map(|id| format!(r##"<a href="#{id}">{id}</a>"##)).collect::<Vec<_>>().join(", ");
        let ver: Vec<String> = r.verification.iter().map(|m| format!("{m:?}").to_lowercase()).collect();
        let metric = r
            .acceptance
            .metric
            .as_deref()
            .map(|m| format!("<br><code>{} ≤ {} {}</code>", esc(m), r.acceptance.limit, esc(&r.acceptance.unit)))
            .unwrap_or_default();
        let _ = write!(
            s,
            r#"<tr id="{id}"><td><b>{id}</b></td><td>{kind:?}</td><td><b>{title}</b><br>{text}</td><td>{rat}</td><td>{der}</td><td>{ver}</td><td>{crit}{metric}</td><td>{ev}</td><td>{st}</td></tr>"#,
            id = esc(&r.id),
            kind = r.kind,
            title = esc(&r.title),
            text = esc(&r.text),
            rat = esc(&r.rationale),
            der = esc(&r.derived_from.join(", ")),
            ver = ver.join(", "),
            crit = esc(&r.acceptance.criterion),
            st = badge(st.status),
        );
    }
    s.push_str("</table>");
}

/// Evidence register, one row per record with its provenance and reproduce command.
fn html_register(report: &Report, s: &mut String) {
    s.push_str(r#"<h2 id="register">Evidence register</h2><table><tr><th>id</th><th>kind</th><th>for</th><th>selector</th><th>status</th><th>counts (pass/fail/skip)</th><th>commit</th><th>seeds</th><th>artifacts (SHA-256)</th><th>reproduce</th><th>detail</th></tr>"#);
    for e in &report.evidence {
        let arts: String = e
            .artifacts
            .iter()
            .map(|a| format!("<code>{}</code><br><code class=\"small\">{}</code>", esc(&a.path.display().to_string()), a.sha256))
            .collect::<Vec<_>>()
            .join("<br>");
        let seeds = if e.seeds.len() > 8 {
            format!("{} seeds ({}…{})", e.seeds.len(), e.seeds[0], e.seeds[e.seeds.len() - 1])
        } else {
            e.seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", ")
        };
        let items = if e.items.is_empty() { String::new() } else { format!("<br><span class=\"small\">{}</span>", esc(&e.items.join(", "))) };
        let what = if e.requirement.is_empty() { e.hazard.clone().unwrap_or_default() } else { e.requirement.clone() };
        let _ = write!(
            s,
            r#"<tr id="{id}"><td><b>{id}</b></td><td>{k}</td><td>{w}</td><td><code>{sel}</code></td><td>{st}</td><td>{p}/{f}/{sk}</td><td><code>{c}</code></td><td>{seeds}</td><td>{arts}</td><td><code>{cmd}</code></td><td>{why}{items}</td></tr>"#,
            id = esc(&e.id),
            k = e.kind,
            w = esc(&what),
            sel = esc(&e.selector),
            st = badge(e.status),
            p = e.counts.passed,
            f = e.counts.failed,
            sk = e.counts.skipped,
            c = esc(e.commit.as_deref().unwrap_or("unrecorded")),
            cmd = esc(&e.command),
            why = esc(&e.reason),
        );
    }
    s.push_str("</table>");
}

/// Counts of the test and campaign results no requirement links to.
fn html_unmapped(report: &Report, s: &mut String) {
    let u = &report.unmapped;
    let _ = write!(
        s,
        "<p>Results not linked to any requirement: {} tests passed, {} failed{}; {} campaign runs passed, {} failed{}.</p>",
        u.tests_passed,
        u.tests_failed.len(),
        list_or_empty(&u.tests_failed),
        u.campaign_passed,
        u.campaign_failed.len(),
        list_or_empty(&u.campaign_failed)
    );
}

/// Inline SVG plots: tip depth, RCM deviation and detection latency.
fn html_plots(report: &Report, s: &mut String) {
    s.push_str(r#"<h2 id="plots">Plots</h2>"#);
    let p = &report.plots;
    s.push_str(&plots::line_chart("plot-depth", "Tip depth below the ILM vs time", "time (s)", "tip depth (µm, down = deeper)", &p.depth, &p.depth_refs, true));
    s.push_str(&plots::line_chart("plot-drcm", "RCM deviation d_rcm vs time", "time (s)", "d_rcm (µm)", &p.d_rcm, &p.d_rcm_refs, false));
    s.push_str(&plots::latency_chart("plot-latency", &p.latency));
}

/// Warnings list, when there are any.
fn html_warnings(report: &Report, s: &mut String) {
    if !report.warnings.is_empty() {
        s.push_str("<h2 id=\"warnings\">Warnings</h2><ul>");
        for w in &report.warnings {
            let _ = write!(s, "<li>{}</li>", esc(w));
        }
        s.push_str("</ul>");
    }
}

/// Table of every file read with its digest, and the end of the document.
fn html_inputs(report: &Report, s: &mut String) {
    s.push_str(r#"<h2 id="inputs">Inputs</h2><table><tr><th>file</th><th>SHA-256</th></tr>"#);
    for a in &report.inputs {
        let _ = write!(s, "<tr><td><code>{}</code></td><td><code>{}</code></td></tr>", esc(&a.path.display().to_string()), a.sha256);
    }
    s.push_str("</table></body></html>\n");
}

fn list_or_empty(v: &[String]) -> String {
    if v.is_empty() {
        String::new()
    } else {
        format!(" ({})", esc(&v.join(", ")))
    }
}

fn md_cell(s: &str) -> String {
    s.replace('|', "\\|").replace('\n', " ")
}

fn md_gsn(report: &Report, e: &GsnElement, depth: usize, out: &mut String, seen: &mut BTreeSet<String>) {
    let und = if e.undeveloped { " **[UNDEVELOPED]**" } else { "" };
    let st = e.classes.first().map(|c| format!(" `{}`", c.to_uppercase())).unwrap_or_default();
    let _ = writeln!(out, "{}- **{}** ({:?}): {}{st}{und}", "  ".repeat(depth), e.id, e.kind, md_cell(&e.text));
    if !seen.insert(e.id.clone()) {
        return;
    }
    for c in e.in_context_of.iter().chain(&e.supported_by) {
        if let Some(child) = report.gsn.get(c) {
            md_gsn(report, child, depth + 1, out, seen);
        }
    }
}

/// The Markdown version of the report.
pub fn markdown(report: &Report) -> String {
    let mut s = String::new();
    md_header(report, &mut s);
    md_coverage(report, &mut s);
    md_argument(report, &mut s);
    md_hazards(report, &mut s);
    md_trace(report, &mut s);
    md_requirements(report, &mut s);
    md_register(report, &mut s);
    md_unmapped(report, &mut s);
    md_latency(report, &mut s);
    md_warnings(report, &mut s);
    md_inputs(report, &mut s);
    s
}

/// Title line, verdict, how to reproduce and the verdict's reasons.
fn md_header(report: &Report, s: &mut String) {
    let _ =
        writeln!(s, "# Safety-case evidence report\n\n{} — commit `{}` — generated {}\n", report.specs.hazards.meta.system, report.commit, report.generated_at);
    let mark = match report.verdict {
        Verdict::Green => "🟢",
        Verdict::Amber => "🟠",
        Verdict::Red => "🔴",
    };
    let _ = writeln!(s, "**Verdict: {mark} {}**\n", report.verdict.to_string().to_uppercase());
    let _ = writeln!(s, "Reproduce: `git checkout {} && subretinal report`\n", report.commit.trim_end_matches("-dirty"));
    for r in &report.verdict_reasons {
        let _ = writeln!(s, "- {}", md_cell(r));
    }
}

/// Coverage table, one row per trace level.
fn md_coverage(report: &Report, s: &mut String) {
    s.push_str("\n## Coverage per level\n\n| level | total | linked | verified |\n|---|---|---|---|\n");
    for c in &report.coverage {
        let _ = writeln!(s, "| {} | {} | {} ({}) | {} ({}) |", c.level, c.total, c.linked, pct(c.linked, c.total), c.verified, pct(c.verified, c.total));
    }
}

/// The GSN argument as a nested list from the top goal.
fn md_argument(report: &Report, s: &mut String) {
    s.push_str("\n## GSN argument\n\n");
    if let Some(top) = report.gsn.elements.first() {
        md_gsn(report, top, 0, s, &mut BTreeSet::new());
    }
}

/// Hazards table with risk after control, controls and claim statuses.
fn md_hazards(report: &Report, s: &mut String) {
    s.push_str("\n## Hazards\n\n| id | title | hazardous situation | harm | severity | P before → after | risk after | controls | UCAs | implemented | effective | residual |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for (h, a) in report.specs.hazards.hazards.iter().zip(&report.hazards) {
        let ctl: Vec<String> = h.controls.iter().map(|c| format!("{} ({}) → {}", c.id, c.control_type, c.requirements.join(", "))).collect();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} → {} | {} ({}) | {} | {} | {} | {} | {} |",
            h.id,
            md_cell(&h.title),
            md_cell(&h.hazardous_situation),
            md_cell(&h.harm),
            h.severity,
            h.probability_before,
            h.probability_after,
            a.score_after,
            a.risk_after,
            md_cell(&ctl.join("; ")),
            h.uca.join(", "),
            a.implemented.status,
            a.effective.status,
            a.residual.status
        );
    }
}

/// Trace matrix, one row per hazard, control and requirement.
fn md_trace(report: &Report, s: &mut String) {
    s.push_str("\n## Trace matrix\n\n| hazard | control | type | requirement | evidence | status |\n|---|---|---|---|---|---|\n");
    for t in &report.trace {
        let ev: Vec<String> = t.evidence.iter().map(|(id, st)| format!("{id} {st}")).collect();
        let _ = writeln!(s, "| {} | {} | {} | {} | {} | {} |", t.hazard, t.control, t.control_type, t.requirement, ev.join(", "), t.status);
    }
}

/// Requirements table with acceptance criterion, evidence and status.
fn md_requirements(report: &Report, s: &mut String) {
    s.push_str("\n## Requirements\n\n| id | title | acceptance | evidence | status |\n|---|---|---|---|---|\n");
    for (r, st) in report.specs.requirements.requirements.iter().zip(&report.requirements) {
        let _ = writeln!(s, "| {} | {} | {} | {} | {} |", r.id, md_cell(&r.title), md_cell(&r.acceptance.criterion), st.evidence.join(", "), st.status);
    }
}

/// Evidence register, one row per record with its provenance and reproduce command.
fn md_register(report: &Report, s: &mut String) {
    s.push_str("\n## Evidence register\n\n| id | kind | for | selector | status | pass/fail/skip | commit | seeds | artifacts (SHA-256) | reproduce | detail |\n|---|---|---|---|---|---|---|---|---|---|---|\n");
    for e in &report.evidence {
        let arts: Vec<String> = e.artifacts.iter().map(|a| format!("`{}` `{}`", a.path.display(), a.sha256)).collect();
        let seeds: Vec<String> = e.seeds.iter().take(8).map(u64::to_string).collect();
        let what = if e.requirement.is_empty() { e.hazard.clone().unwrap_or_default() } else { e.requirement.clone() };
        let _ = writeln!(
            s,
            "| {} | {} | {} | `{}` | {} | {}/{}/{} | `{}` | {} | {} | `{}` | {} |",
            e.id,
            e.kind,
            what,
            md_cell(&e.selector),
            e.status,
            e.counts.passed,
            e.counts.failed,
            e.counts.skipped,
            e.commit.as_deref().unwrap_or("unrecorded"),
            seeds.join(", "),
            arts.join("<br>"),
            md_cell(&e.command),
            md_cell(&e.reason)
        );
    }
}

/// Counts of the test and campaign results no requirement links to.
fn md_unmapped(report: &Report, s: &mut String) {
    let u = &report.unmapped;
    let _ = writeln!(
        s,
        "\nNot linked to any requirement: {} tests passed, {} failed; {} campaign runs passed, {} failed.",
        u.tests_passed,
        u.tests_failed.len(),
        u.campaign_passed,
        u.campaign_failed.len()
    );
}

/// Detection latency per fault (the HTML shows it as a chart).
fn md_latency(report: &Report, s: &mut String) {
    s.push_str("\n## Detection latency per fault\n\n| fault | runs | detected | max ms | median ms | allowed ms |\n|---|---|---|---|---|---|\n");
    for b in &report.plots.latency {
        let f = |v: Option<f64>| v.map(|v| format!("{v:.2}")).unwrap_or_else(|| "–".into());
        let _ = writeln!(s, "| {} | {} | {} | {} | {} | {} |", b.fault, b.runs, b.detected, f(b.max_ms), f(b.median_ms), f(b.limit_ms));
    }
}

/// Warnings list, when there are any.
fn md_warnings(report: &Report, s: &mut String) {
    if !report.warnings.is_empty() {
        s.push_str("\n## Warnings\n\n");
        for w in &report.warnings {
            let _ = writeln!(s, "- {}", md_cell(w));
        }
    }
}

/// Table of every file read with its digest.
fn md_inputs(report: &Report, s: &mut String) {
    s.push_str("\n## Inputs\n\n| file | SHA-256 |\n|---|---|\n");
    for a in &report.inputs {
        let _ = writeln!(s, "| `{}` | `{}` |", a.path.display(), a.sha256);
    }
}
