//! The OCT pictures of a recording, read back by the official MCAP reader (Python `mcap`) and
//! decoded by Pillow: an image run records, for every acquisition, the B-scan through the tip
//! and the en-face view as PNG with their annotations at the same timestamp, and with
//! `--record-volumes` the whole volume. The ILM drawn on each B-scan must lie on the image's own
//! edge from the dark vitreous to the bright retina, so the drawing and the picture agree.
//!
//! `reperceive` runs the pipeline again on the recorded volumes: on this commit every estimate
//! comes out identical; with another needle model the changes are tabled and plotted.
//!
//! Python with `mcap`, `zstandard` and `pillow` is set up by `scripts/test.sh` (CI) in
//! `target/python`; `SUBRETINAL_PYTHON` names another interpreter. Without one the test fails when
//! `CI` is set and is skipped with a note otherwise.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

mod common;

/// One nominal image run with its volumes, shared by the tests here.
fn recording() -> &'static Path {
    static RECORDING: OnceLock<PathBuf> = OnceLock::new();
    RECORDING.get_or_init(|| {
        let dir = common::scratch("oct-images", "run");
        let out = Command::new(env!("CARGO_BIN_EXE_subretinal"))
            .args(["run", "--scenario", "nominal_image", "--seed", "3", "--record-volumes", "--out"])
            .arg(&dir)
            .output()
            .expect("run the binary");
        assert!(out.status.success(), "run failed: {}", String::from_utf8_lossy(&out.stderr));
        dir.join("run.mcap")
    })
}

fn python() -> Option<PathBuf> {
    let candidates = [
        std::env::var_os("SUBRETINAL_PYTHON").map(PathBuf::from),
        Some(Path::new(env!("CARGO_MANIFEST_DIR")).join("target/python/bin/python3")),
        Some(PathBuf::from("python3")),
    ];
    candidates.into_iter().flatten().find(|p| Command::new(p).args(["-c", "import mcap, zstandard, PIL"]).output().is_ok_and(|o| o.status.success()))
}

#[test]
fn a_recording_holds_every_acquisitions_pictures_and_volume() {
    let Some(python) = python() else {
        assert!(std::env::var_os("CI").is_none(), "no Python with mcap, zstandard and pillow (scripts/test.sh sets one up in target/python)");
        eprintln!("skipped: no Python with mcap, zstandard and pillow; run scripts/test.sh");
        return;
    };
    let recording = recording();
    let contents = subretinal::recording::reader::read_recording(recording).expect("read the recording");
    let acquisitions = contents.estimates.len();
    assert!(acquisitions > 20, "{acquisitions} estimates");

    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/read_oct_images.py");
    let read = Command::new(&python).arg(&script).arg(recording).output().expect("run the Python reader");
    assert!(read.status.success(), "the Python reader failed: {}", String::from_utf8_lossy(&read.stderr));
    let report: Value = serde_json::from_slice(&read.stdout).expect("the reader's JSON");
    println!("{}", serde_json::to_string(&report["counts"]).unwrap_or_default());

    // Every acquisition's two pictures, their annotations and its volume, paired by timestamp.
    for topic in ["/oct/bscan", "/oct/bscan/annotations", "/oct/enface", "/oct/enface/annotations", "/oct/volume"] {
        assert_eq!(report["counts"][topic].as_u64(), Some(acquisitions as u64), "{topic}");
    }
    assert_eq!(report["unpaired_annotations"].as_u64(), Some(0));
    // nominal_image's volumes are 256 A-scans × 64 B-scans × 512 pixels.
    let sizes = |key: &str| report[key].as_array().map(|a| a.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap_or_default();
    assert!(sizes("bscan_sizes").iter().all(|s| s == "[256,512]"), "{:?}", sizes("bscan_sizes"));
    assert!(sizes("enface_sizes").iter().all(|s| s == "[256,64]"), "{:?}", sizes("enface_sizes"));
    let volumes = report["volumes"].as_array().expect("volumes");
    assert!(volumes.iter().all(|v| v["complete"].as_bool() == Some(true) && v["dims"] == serde_json::json!([256, 64, 512])), "{volumes:?}");

    // The ILM line sits on the dark-to-bright edge: the retina under it is brighter than the
    // vitreous over it on every B-scan that shows the ILM.
    let contrast: Vec<f64> = report["ilm_contrast"].as_array().expect("contrast").iter().filter_map(Value::as_f64).collect();
    assert!(contrast.len() * 10 >= acquisitions * 9, "{} of {acquisitions} B-scans with an ILM", contrast.len());
    let worst = contrast.iter().copied().fold(f64::INFINITY, f64::min);
    println!("ILM contrast on {} B-scans: worst {worst:.2}", contrast.len());
    assert!(worst > 1.5, "an ILM line off the retina's edge: contrast {worst}");
}

#[test]
fn reperceiving_the_recorded_volumes_gives_the_recorded_estimates() {
    let recording = recording();
    let same = subretinal::cli::reperceive::reperceive(recording, None).expect("reperceive");
    let contents = subretinal::recording::reader::read_recording(recording).expect("read the recording");
    assert_eq!(same.rows.len(), contents.estimates.len(), "one row per recorded volume and estimate");
    assert!(same.rows.iter().all(|r| r.recorded.is_some()), "every volume has its recorded estimate");
    let changed: Vec<u64> = same.rows.iter().filter(|r| !r.identical()).map(|r| r.volume_seq).collect();
    assert!(changed.is_empty(), "volumes {changed:?} changed on the same commit");
    assert!(same.rows.iter().filter(|r| r.replayed.depth.is_some()).count() * 2 > same.rows.len(), "most volumes have a depth");

    // Another needle model changes what the pipeline finds; the table lists exactly those rows.
    let other = subretinal::cli::reperceive::reperceive(recording, Some("41g")).expect("reperceive with 41g");
    let changed = other.rows.iter().filter(|r| !r.identical()).count();
    assert!(changed > 0, "a 41G model found the same 30G needle in every volume");
    let table = subretinal::cli::reperceive::difference_table(&other, false);
    assert_eq!(table.lines().count(), 2 + changed, "{table}");
    let plot = subretinal::cli::reperceive::depth_plot(&same);
    assert_eq!(plot.matches("<polyline").count(), 2, "recorded and re-perceived depth");

    // The CLI on a recording without volumes says how to make one.
    let dir = common::scratch("oct-images", "no-volumes");
    let run = Command::new(env!("CARGO_BIN_EXE_subretinal")).args(["run", "--perception", "surrogate", "--out"]).arg(&dir).output().expect("run");
    assert!(run.status.success());
    let out = Command::new(env!("CARGO_BIN_EXE_subretinal")).arg("reperceive").arg(dir.join("run.mcap")).output().expect("reperceive");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--record-volumes"), "{}", String::from_utf8_lossy(&out.stderr));
}
