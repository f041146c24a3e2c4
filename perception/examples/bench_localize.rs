//! Times `localize` on a synthetic full-size volume (512 × 128 × 1024 over 3 × 3 × 2 mm) and
//! prints the per-stage wall times and the errors against the fixture's ground truth.
//!
//! cargo run --release -p perception --example bench_localize [-- RUNS]
//! (RAYON_NUM_THREADS=2 to pin the 2-core target.)

use perception::synthetic::Scene;
use perception::{localize, LocalizeOptions, NeedleModel, StageTimings};

fn main() {
    let runs: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(7);
    let scene = Scene::needle_above_retina([512, 128, 1024], 42);
    let t = std::time::Instant::now();
    let (volume, truth) = scene.render();
    let truth = truth.expect("scene has a needle");
    println!("rendered {:?} in {:.0} ms (fixture, not timed below)", volume.dims, t.elapsed().as_secs_f64() * 1e3);
    let Some(model) = NeedleModel::builtin("30g") else {
        return;
    };
    let options = LocalizeOptions::default();
    let mut all: Vec<StageTimings> = Vec::new();
    let mut last = None;
    let cpu_start = process_cpu_seconds();
    for _ in 0..runs {
        let l = localize(&volume, &model, None, &options);
        all.push(l.timings);
        last = Some(l);
    }
    let cpu_per_run_ms = process_cpu_seconds().zip(cpu_start).map(|(b, a)| (b - a) / runs as f64 * 1e3);
    let Some(l) = last else { return };
    let m = StageTimings::median_of(&all);
    println!(
        "threads: {}; CPU time per localize (all threads): {} ms",
        rayon::current_num_threads(),
        cpu_per_run_ms.map(|c| format!("{c:.1}")).unwrap_or_else(|| "n/a".into())
    );
    println!(
        "median of {runs} runs (ms): quality {:.2}  segmentation {:.2}  axis {:.2}  pose {:.2}  surface {:.2}  rpe {:.2}  total {:.2}",
        m.quality_ms, m.segmentation_ms, m.axis_ms, m.pose_ms, m.surface_ms, m.rpe_ms, m.total_ms
    );
    let r = &l.result;
    match (r.tip, r.depth) {
        (Some(tip), Some(depth)) => println!(
            "tip error {:.2} µm, depth error {:.2} µm, rpe margin error {:.2} µm, axis error {:.3}°, confidence {:.2}, needle points {}, retina points {}",
            (tip - truth.tip).norm() * 1e6,
            (depth - truth.depth).abs() * 1e6,
            r.rpe_margin.map(|m| (m - truth.rpe_margin).abs() * 1e6).unwrap_or(f64::NAN),
            r.axis.map(|a| a.dot(&truth.axis).clamp(-1.0, 1.0).acos().to_degrees()).unwrap_or(f64::NAN),
            r.confidence,
            l.needle_points,
            l.retina_points
        ),
        _ => println!("rejected: {:?}", r.rejected),
    }
}

/// User + system CPU time of this process (all threads) from /proc/self/stat (Linux; clock ticks
/// of 1/100 s), so a loaded machine's wall-clock noise can be told apart from the work done.
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let after = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = after.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}
