//! report.html opens in headless Chromium: the page renders without errors, shows every hazard
//! and requirement id, and the three SVG plots are present in the rendered DOM.
//!
//! Chromium is not installed by this test. Without it the test fails with a clear message when
//! `CI` is set (`.ci/run` installs Debian's `chromium`) and is skipped with a note otherwise.

use std::path::{Path, PathBuf};
use std::process::Command;
use subretinal::report::{build_report, write_report, ReportInputs};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn chromium() -> Option<PathBuf> {
    ["chromium", "chromium-browser", "google-chrome"].iter().find_map(|b| {
        let out = Command::new("sh").arg("-c").arg(format!("command -v {b}")).output().ok()?;
        let p = String::from_utf8_lossy(&out.stdout).trim().to_owned();
        (out.status.success() && !p.is_empty()).then(|| PathBuf::from(p))
    })
}

fn dump_dom(browser: &Path, page: &Path, profile: &Path) -> (String, String) {
    // coreutils' timeout keeps a wedged browser from hanging the suite.
    let out = Command::new("timeout")
        .arg("120")
        .arg(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--disable-dev-shm-usage",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(["--enable-logging=stderr", "--v=0", "--dump-dom"])
        .arg(format!("file://{}", page.display()))
        .output()
        .expect("chromium starts");
    assert!(out.status.success(), "chromium failed: {}", String::from_utf8_lossy(&out.stderr));
    (String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn report_html_renders_in_headless_chromium() {
    let Some(browser) = chromium() else {
        if std::env::var_os("CI").is_some() {
            panic!("chromium is not installed: .ci/run must `apt-get install -y chromium` for the report rendering test");
        }
        eprintln!("note: chromium not installed; skipping the headless rendering test (apt-get install -y chromium)");
        return;
    };
    let fx = root().join("tests/fixtures/report");
    let mut i = ReportInputs::new(&root(), "fixture-commit-0001");
    i.campaign_results = vec![fx.join("fail/results.json")];
    i.test_results = vec![fx.join("pass/junit.xml")];
    i.runs = vec![fx.join("pass/runs")];
    let report = build_report(&i).expect("report builds");
    let dir = root().join("target/report-tests").join(format!("html-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    write_report(&report, &dir.join("out")).expect("written");
    let profile = dir.join("profile");
    std::fs::create_dir_all(&profile).expect("profile dir");
    let page = dir.join("out/report.html").canonicalize().expect("page path");
    let (dom, log) = dump_dom(&browser, &page, &profile);

    assert!(dom.contains("Safety-case evidence report"), "page did not render: {}", &dom[..dom.len().min(500)]);
    assert!(dom.trim_end().ends_with("</html>"), "DOM incomplete");
    for h in &report.specs.hazards.hazards {
        assert!(dom.contains(&format!("id=\"{}\"", h.id)), "hazard {} not in the rendered page", h.id);
    }
    for r in &report.specs.requirements.requirements {
        assert!(dom.contains(&format!("id=\"{}\"", r.id)), "requirement {} not in the rendered page", r.id);
    }
    for plot in ["plot-depth", "plot-drcm", "plot-latency"] {
        let at = dom.find(&format!("id=\"{plot}\"")).unwrap_or_else(|| panic!("{plot} missing"));
        let svg_start = dom[..at].rfind('<').expect("tag");
        assert!(dom[svg_start..].starts_with("<svg"), "{plot} is not an <svg>");
    }
    assert!(dom.matches("<polyline").count() >= 4, "depth and d_rcm series drawn");
    assert!(dom.contains("class=\"bar\""), "latency bars drawn");
    assert!(dom.contains("Verdict: RED"), "the failing fixture shows a red verdict");
    // Page errors (parse errors, blocked resources) appear on Chromium's console log.
    for bad in ["Uncaught", "ERR_FILE_NOT_FOUND", "Failed to load resource", "XML Parsing Error"] {
        assert!(!log.contains(bad), "browser reported `{bad}`: {log}");
    }
    let _ = std::fs::remove_dir_all(&profile);
}
