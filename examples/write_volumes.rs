//! The Rust side of the peer benchmark (benches/peer/run.sh, SPEC §12 "≥ 20× the OpenCV/Open3D
//! chain"): writes seeded simulated volumes with ground truth for the Python chain to read, and
//! times `perception::localize` on the very same files.
//!
//! It lives in the root package because it needs both the simulator (`devices::oct`) and the
//! pipeline, and `perception` must not depend on `devices`.
//!
//! ```text
//! cargo run --release --example write_volumes -- write DIR N [30g|41g] [full|half]
//! cargo run --release --example write_volumes -- localize DIR [RUNS] [30g|41g]
//! ```
//! `write` renders N volumes (30G needle 100–400 µm above the ILM near the target, varied tilt,
//! yaw, roll, eye and speckle seeds) as `DIR/vol_NNN.nii` + sidecar JSON. They are rendered
//! without the galvanometer distortion so that the Python chain (which has no Eq. 4.1
//! correction) and the Rust one see the same geometry. `localize` reads them back, runs
//! `localize` RUNS times each (default 5), and prints the median per-stage times and the errors
//! against the sidecar's ground truth; its last line, `RESULT {json}`, is for run.sh.

use anyhow::{bail, Context, Result};
use devices::oct::{render, NeedleState, OctScanner, RenderOptions, SCAN_RANGE_3MM};
use devices::{EyeModel, EyeParams};
use nalgebra::Vector3;
use perception::io::{read_nifti, write_nifti};
use perception::{localize, LocalizeOptions, NeedleModel, StageTimings};
use std::path::{Path, PathBuf};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("write") => {
            let dir = PathBuf::from(args.get(1).context("write DIR N [needle] [full|half]")?);
            let n: usize = args.get(2).context("write DIR N")?.parse().context("N must be a count")?;
            let needle = args.get(3).map(String::as_str).unwrap_or("30g");
            let dims = match args.get(4).map(String::as_str).unwrap_or("full") {
                "full" => [512, 128, 1024],
                "half" => [256, 64, 512],
                other => bail!("resolution `{other}`: expected full or half"),
            };
            write_volumes(&dir, n, needle, dims)
        }
        Some("localize") => {
            let dir = PathBuf::from(args.get(1).context("localize DIR [RUNS] [needle]")?);
            let runs: usize = match args.get(2) {
                Some(r) => r.parse().context("RUNS must be a count")?,
                None => 5,
            };
            let needle = args.get(3).map(String::as_str).unwrap_or("30g");
            localize_dir(&dir, runs.max(1), needle)
        }
        _ => bail!("usage: write_volumes write DIR N [needle] [full|half] | localize DIR [RUNS] [needle]"),
    }
}

fn model(name: &str) -> Result<NeedleModel> {
    NeedleModel::builtin(name).with_context(|| format!("no built-in needle `{name}` (30g, microcannula, 41g)"))
}

/// Volume `i`'s scene: deterministic, spread over heights, tilts, yaws, rolls and eyes.
fn write_volumes(dir: &Path, n: usize, needle: &str, dims: [usize; 3]) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let model = model(needle)?;
    for i in 0..n {
        let f = |k: f64| ((i as f64 + 0.5) * k).fract();
        let eye = EyeModel::new(EyeParams::builtin(), 300 + i as u64);
        // ILM at 0.6 of the depth range so the needle's top surface stays in range (see
        // tests/perception_accuracy.rs).
        let up = Vector3::new(0.0, 0.0, (0.6 - 1.0 / 3.0) * SCAN_RANGE_3MM[2]);
        let scanner = OctScanner::centred_on(&(eye.target_on_ilm() + up), dims, SCAN_RANGE_3MM)?;
        let (x, y) = (1.5e-3 - 200e-6 + 400e-6 * f(0.302_776), 1.26e-3 - 150e-6 + 300e-6 * f(0.162_278));
        let ilm = ilm_z(&eye, &scanner, x, y);
        let tip_o = Vector3::new(x, y, ilm - (100e-6 + 300e-6 * f(0.618_034)));
        let (t, w) = ((8.0 + 8.0 * f(0.414_214)).to_radians(), (-8.0 + 16.0 * f(0.732_051)).to_radians());
        let axis_o = Vector3::new(w.sin() * t.cos(), -w.cos() * t.cos(), t.sin());
        let state = NeedleState::new(scanner.w_from_o(&tip_o), scanner.pose_wo.rotation * axis_o, -0.6 + 1.2 * f(0.236_068));
        let options = RenderOptions { distortion: None, ..RenderOptions::default() };
        let volume = render(&eye, &model, Some(&state), &scanner, &options, 2000 + i as u64)?;
        let path = dir.join(format!("vol_{i:03}.nii"));
        write_nifti(&path, &volume).with_context(|| format!("writing {}", path.display()))?;
    }
    println!("wrote {n} volumes ({needle}, {dims:?}) to {}", dir.display());
    Ok(())
}

/// z (frame O) of the undeformed ILM on the O column (x, y), by bisection of the eye model.
fn ilm_z(eye: &EyeModel, scanner: &OctScanner, x: f64, y: f64) -> f64 {
    let above = |z: f64| eye.depth_below_ilm(&scanner.w_from_o(&Vector3::new(x, y, z))) < 0.0;
    let (mut lo, mut hi) = (-2e-3, 4e-3);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if above(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

fn localize_dir(dir: &Path, runs: usize, needle: &str) -> Result<()> {
    let model = model(needle)?;
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "nii"))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("no .nii volumes in {}", dir.display());
    }
    let options = LocalizeOptions::default();
    let mut timings: Vec<StageTimings> = Vec::new();
    let (mut tip_err, mut depth_err, mut rejected) = (Vec::new(), Vec::new(), 0usize);
    for path in &files {
        let volume = read_nifti(path).with_context(|| format!("reading {}", path.display()))?;
        let truth = volume.meta.ground_truth.clone().with_context(|| format!("{}: no ground truth in the sidecar", path.display()))?;
        // A randomized volume carries its own needle (its drawn bevel) beside it.
        let own = path.with_extension("needle.toml");
        let model = if own.exists() { NeedleModel::load(&own).with_context(|| format!("needle model {}", own.display()))? } else { model.clone() };
        let mut last = None;
        let mut per_file = Vec::new();
        for _ in 0..runs {
            let l = localize(&volume, &model, None, &options);
            per_file.push(l.timings);
            last = Some(l);
        }
        // The median run per file (by total) stands for that file.
        per_file.sort_by(|a, b| a.total_ms.total_cmp(&b.total_ms));
        timings.push(per_file[per_file.len() / 2]);
        let Some(l) = last else { continue };
        match (l.result.tip, l.result.depth) {
            (Some(tip), Some(depth)) if l.result.rejected.is_none() => {
                tip_err.push((tip - truth.tip).norm() * 1e6);
                depth_err.push((depth - (truth.tip.z - truth.ilm_z_at_tip)).abs() * 1e6);
            }
            _ => {
                rejected += 1;
                println!("{}: rejected: {:?}", path.display(), l.result.rejected);
            }
        }
    }
    let m = StageTimings::median_of(&timings);
    let stats = |v: &[f64]| -> (f64, f64) {
        if v.is_empty() {
            (f64::NAN, f64::NAN)
        } else {
            (v.iter().sum::<f64>() / v.len() as f64, v.iter().copied().fold(0.0, f64::max))
        }
    };
    let (tm, tx) = stats(&tip_err);
    let (dm, dx) = stats(&depth_err);
    let stages = [
        ("quality", m.quality_ms),
        ("segmentation", m.segmentation_ms),
        ("axis", m.axis_ms),
        ("pose", m.pose_ms),
        ("surface", m.surface_ms),
        ("total", m.total_ms),
    ];
    println!("Rust localize: {} volumes × {runs} runs, threads {}", files.len(), std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    for (name, ms) in &stages {
        println!("  {name:<13} {ms:8.2} ms (median over volumes)");
    }
    println!("  accuracy: tip mean {tm:.2} µm, max {tx:.2} µm; depth mean {dm:.2} µm, max {dx:.2} µm; rejected {rejected}/{}", files.len());
    let json = serde_json::json!({
        "volumes": files.len(),
        "runs": runs,
        "stages_ms": stages.iter().map(|(n, v)| (n.to_string(), serde_json::json!(v))).collect::<serde_json::Map<String, serde_json::Value>>(),
        "tip_mean_um": tm, "tip_max_um": tx, "depth_mean_um": dm, "depth_max_um": dx, "rejected": rejected,
    });
    println!("RESULT {json}");
    Ok(())
}
