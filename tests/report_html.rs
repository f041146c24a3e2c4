//! report.html opens in headless Chromium: the page renders without errors, shows every hazard
//! and requirement id, and the three SVG plots are present in the rendered DOM; screenshots of
//! the plots show their curves and bars.
//!
//! Chromium is not installed by this test. Without it the test fails with a clear message when
//! `CI` is set (`.ci/run` installs Debian's `chromium`) and is skipped with a note otherwise.

use std::path::{Path, PathBuf};
use std::process::Command;

#[path = "common/browser.rs"]
mod browser;
use browser::chromium;
use subretinal::report::{build_report, write_report, ReportInputs};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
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

/// The browser; without one a failure under `CI` (scripts/test.sh installs it), else a note.
fn browser_or_skip() -> Option<PathBuf> {
    let browser = chromium();
    if browser.is_none() {
        if std::env::var_os("CI").is_some() {
            panic!("chromium is not installed: .ci/run must `apt-get install -y chromium` for the report rendering tests");
        }
        eprintln!("note: chromium not installed; skipping the headless rendering test (apt-get install -y chromium)");
    }
    browser
}

/// The report of the fixtures (a failing campaign, passing tests and runs), written into a fresh
/// `target/report-tests/NAME-PID/out`; returns it and that folder.
fn fixture_report(name: &str) -> (subretinal::report::Report, PathBuf) {
    let fx = root().join("tests/fixtures/report");
    let mut i = ReportInputs::new(&root(), "fixture-commit-0001");
    i.campaign_results = vec![fx.join("fail/results.json")];
    i.test_results = vec![fx.join("pass/junit.xml")];
    i.runs = vec![fx.join("pass/runs")];
    let report = build_report(&i).expect("report builds");
    let dir = root().join("target/report-tests").join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    write_report(&report, &dir.join("out")).expect("written");
    (report, dir)
}

#[test]
fn report_html_renders_in_headless_chromium() {
    let Some(browser) = browser_or_skip() else { return };
    let (report, dir) = fixture_report("html");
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

/// The report's plots render with their data: each inline `<svg>` of report.html is cut out into
/// a page of its own, screenshot in headless Chromium, and the series' colours counted.
#[test]
fn report_plots_render_with_their_curves_in_a_screenshot() {
    let Some(browser) = browser_or_skip() else { return };
    let (_, dir) = fixture_report("shots");
    let html = std::fs::read_to_string(dir.join("out/report.html")).expect("report.html");
    // The line charts' first two series colours (blue, orange: the fixture's runs overlap), and
    // any saturated colour for the latency bars.
    let (blue, orange) = (browser::near([0x1f, 0x77, 0xb4]), browser::near([0xff, 0x7f, 0x0e]));
    let series = |p: [u8; 3]| blue(p) || orange(p);
    let coloured = |p: [u8; 3]| p.iter().max().copied().unwrap_or(0) - p.iter().min().copied().unwrap_or(0) > 60;
    for (plot, matches, least) in [("plot-depth", &series as &dyn Fn([u8; 3]) -> bool, 200), ("plot-drcm", &series, 200), ("plot-latency", &coloured, 500)] {
        let start = html.find(&format!("<svg id=\"{plot}\"")).unwrap_or_else(|| panic!("{plot} missing"));
        let end = start + html[start..].find("</svg>").expect("svg closed") + "</svg>".len();
        let page = dir.join(format!("{plot}.svg"));
        std::fs::write(&page, &html[start..end]).expect("plot page");
        let image = browser::screenshot(&browser, &page, (720, 400), &dir.join("profile"), &dir.join(format!("{plot}.png")));
        let count = image.count(0..image.height, matches);
        println!("{plot}: {count} data pixels");
        assert!(count >= least, "{plot}: {count} data pixels in the screenshot (expected ≥ {least})");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
