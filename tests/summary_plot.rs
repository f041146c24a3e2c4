//! `run` writes summary.svg beside summary.json, `replay --svg` draws the same picture from the
//! recording, and the picture renders in headless Chromium with its curves on it: a screenshot is
//! decoded and the series' colours counted inside each chart.
//!
//! Chromium is not installed by this test; `scripts/test.sh` (CI) installs it. Without it the
//! test fails when `CI` is set and is skipped with a note otherwise.

use std::path::PathBuf;
use std::process::Command;

#[path = "common/browser.rs"]
mod browser;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_subretinal")
}

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/summary-plot-tests").join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

/// Points of the `<polyline>` titled `name` inside the chart `id`.
fn polyline_points(svg: &str, id: &str, name: &str) -> usize {
    let chart = &svg[svg.find(&format!("id=\"{id}\"")).unwrap_or_else(|| panic!("chart {id} missing"))..];
    let chart = &chart[..chart.find("</svg>").expect("chart closed")];
    chart
        .split("<polyline")
        .skip(1)
        .find(|p| p.contains(&format!("<title>{name}</title>")))
        .and_then(|p| p.split("points=\"").nth(1))
        .and_then(|p| p.split('"').next())
        .map_or(0, |points| points.split_whitespace().count())
}

#[test]
fn a_run_draws_its_summary_and_replay_draws_the_same() {
    let dir = scratch("run");
    let out = dir.join("run");
    let status = Command::new(bin()).args(["run", "--scenario", "nominal", "--seed", "2", "--json", "--out"]).arg(&out).output().expect("subretinal runs");
    assert!(status.status.success(), "run failed: {}", String::from_utf8_lossy(&status.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&status.stdout).expect("summary JSON");
    assert_eq!(summary["outcome"], "done");
    let svg = std::fs::read_to_string(out.join("summary.svg")).expect("summary.svg beside summary.json");
    // Both charts carry their curves, the phases are shaded, and the target is drawn.
    assert!(polyline_points(&svg, "summary-depth", "true depth") > 200, "depth curve");
    assert!(polyline_points(&svg, "summary-depth", "predicted depth (watchdog)") > 200, "predicted depth curve");
    assert!(polyline_points(&svg, "summary-drcm", "true d_rcm") > 200, "d_rcm curve");
    for phase in ["calibration", "insertion", "retract"] {
        assert!(svg.contains(&format!("<title>{phase}</title>")), "phase {phase} not shaded");
    }
    let target = summary["target_depth_um"].as_f64().expect("target");
    assert!(svg.contains(&format!("target {target:.0} µm")), "target line");

    let replayed = dir.join("replay.svg");
    let replay = Command::new(bin()).arg("replay").arg(out.join("run.mcap")).arg("--svg").arg(&replayed).output().expect("replay runs");
    assert!(replay.status.success(), "replay failed: {}", String::from_utf8_lossy(&replay.stderr));
    assert_eq!(std::fs::read_to_string(&replayed).expect("replay.svg"), svg, "replay --svg draws the run's picture");

    let Some(browser) = browser::chromium() else {
        if std::env::var_os("CI").is_some() {
            panic!("chromium is not installed: scripts/test.sh must install it for the rendering check");
        }
        eprintln!("note: chromium not installed; skipping the headless rendering check");
        return;
    };
    let image = browser::screenshot(&browser, &out.join("summary.svg"), (720, 730), &dir.join("profile"), &dir.join("summary.png"));
    assert_eq!((image.width, image.height), (720, 730));
    // The series' colours (blue, orange: true and the watchdog's, which overlap where they agree)
    // inside the plot areas of the top (depth) and bottom (d_rcm) chart.
    let (blue, orange) = (browser::near([0x1f, 0x77, 0xb4]), browser::near([0xff, 0x7f, 0x0e]));
    let curves = |rows: std::ops::Range<u32>| image.count(rows, |p| blue(p) || orange(p));
    let (top, bottom) = (curves(36..314), curves(406..684));
    println!("curve pixels: depth chart {top}, d_rcm chart {bottom}");
    assert!(top > 200 && bottom > 200, "curves not rendered: {top} and {bottom} pixels");
    // And the target's dashed red line in the depth chart.
    let red = image.count(36..314, |[r, g, b]| r > 150 && g < 110 && b < 110);
    assert!(red > 100, "target lines not rendered: {red} red pixels");
    let _ = std::fs::remove_dir_all(&dir);
}
