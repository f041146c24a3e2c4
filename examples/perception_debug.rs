//! Per-stage dump of `perception::localize` on one volume file (a debugging aid):
//! the boxes per B-scan, the needle cluster, the visual tip, axis and pose against the sidecar's
//! ground truth.
//!
//! ```text
//! subretinal sim-volume --resolution half --out /tmp/v.nii.gz
//! cargo run --release --example perception_debug -- /tmp/v.nii.gz [30g | NAME.needle.toml]
//! ```

use anyhow::{Context, Result};
use perception::io::read_nifti;
use perception::segmentation::{bscan_stats, SegmentationOptions};
use perception::{localize, LocalizeOptions, NeedleModel};

/// `calib OUT [ROLL_DEG]`: the devices-renderer volume of the hand-eye calibration scene
/// (`cli::calibration::CalibrationSim`, `Renderer::Devices`) at its start pose.
fn write_calibration_volume(out: &str, roll_deg: f64) -> Result<()> {
    use subretinal::cli::calibration::{CalibrationSim, Renderer};
    let sim = CalibrationSim::new(1, CalibrationSim::DIMS, Renderer::Devices)?;
    let up = sim.scanner.up_w();
    let tip = sim.eye.target_on_ilm() + up * 200e-6 - sim.scanner.pose_wo.rotation * nalgebra::Vector3::new(100e-6, -100e-6, 0.0);
    let axis = (tip - sim.rcm_w).normalize();
    let state = devices::oct::NeedleState::new(tip, axis, roll_deg.to_radians());
    let volume = devices::oct::render(&sim.eye, &sim.needle, Some(&state), &sim.scanner, &devices::oct::RenderOptions::default(), 1)?;
    perception::io::write_nifti(std::path::Path::new(out), &volume)?;
    Ok(())
}

/// `time FILE [RUNS]`: median wall time per stage of `localize` over RUNS runs (ms).
fn time_localize(file: &str, runs: usize) -> Result<()> {
    let volume = read_nifti(std::path::Path::new(file))?;
    let model = NeedleModel::builtin("30g").context("30g")?;
    let options = LocalizeOptions::default();
    let mut all = Vec::new();
    let mut last = None;
    for _ in 0..runs.max(1) {
        let l = localize(&volume, &model, None, &options);
        all.push(l.timings);
        last = Some(l);
    }
    let m = perception::StageTimings::median_of(&all);
    let l = last.context("no run")?;
    println!(
        "{:?}, {} runs, {} threads: quality {:.2}, segmentation {:.2}, axis {:.3}, pose {:.2}, surface {:.2} (rpe {:.2}), total {:.2} ms; rejected {:?}",
        volume.dims,
        runs,
        std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into()),
        m.quality_ms,
        m.segmentation_ms,
        m.axis_ms,
        m.pose_ms,
        m.surface_ms,
        m.rpe_ms,
        m.total_ms,
        l.result.rejected
    );
    if let (Some(gt), Some(t)) = (&volume.meta.ground_truth, l.result.tip) {
        println!("tip error {:.1} um, depth error {:?} um", (t - gt.tip).norm() * 1e6, l.result.depth.map(|d| (d - gt.depth).abs() * 1e6));
    }
    Ok(())
}

/// The segmentation's boxes, the top contour near the true tip and the visual tip.
fn print_segmentation(volume: &perception::Volume, model: &NeedleModel, gt: Option<&perception::GroundTruth>) -> perception::segmentation::Segmentation {
    let opts = SegmentationOptions::for_needle(model.diameter, model.tip_diameter());
    let nz = volume.dims[2];
    let stats: Vec<_> = (0..volume.dims[1]).map(|y| bscan_stats(volume.bscan(y), nz, &opts)).collect();
    // As the front end segments it (the mirror ghosts mirrored back where the needle is mostly
    // above the range).
    let seg = perception::localize::segment_needle(volume, &stats, &opts, model, &LocalizeOptions::default());
    println!(
        "segmentation: voted boxes {}, needle boxes {}, needle pts {}, retina pts {}, votes {}, merged {}, tip_at_low_y {}, tip bscan {:?}",
        seg.voted_boxes,
        seg.boxes.len(),
        seg.needle.len(),
        seg.retina.len(),
        seg.needle_votes,
        seg.merged_with_retina,
        seg.tip_at_low_y,
        seg.tip_bscan
    );
    for b in &seg.boxes {
        println!(
            "  box bscan {:3} y {:7.1} x [{:7.1}, {:7.1}] z [{:6.1}, {:6.1}] ellipse minor {:.1} major {:.1} centre ({:.1}, {:.1}) um",
            b.bscan,
            b.y * 1e6,
            b.x_min * 1e6,
            b.x_max * 1e6,
            b.z_top * 1e6,
            b.z_bottom * 1e6,
            b.ellipse.semi_minor * 2e6,
            b.ellipse.semi_major * 2e6,
            b.ellipse.center[0] * 1e6,
            b.ellipse.center[1] * 1e6
        );
    }
    if let Some(gt) = gt {
        let tb = seg.tip_bscan.unwrap_or(((gt.tip.y / volume.voxel_size[1]) as usize).max(1));
        let [nx, _, nz] = volume.dims;
        let [sx, sy, sz] = volume.voxel_size;
        let mut top = Vec::new();
        let span: usize = std::env::var("SPAN").ok().and_then(|v| v.parse().ok()).unwrap_or(4);
        let from: usize = std::env::var("FROM").ok().and_then(|v| v.parse().ok()).unwrap_or(tb.saturating_sub(3));
        for y in from..(from + span + 3).min(volume.dims[1]) {
            perception::segmentation::topmost_contour(volume.bscan(y), nx, nz, stats[y].threshold, 20, &mut top);
            let x0 = ((gt.tip.x - 220e-6) / sx).max(0.0) as usize;
            let x1 = (((gt.tip.x + 220e-6) / sx) as usize).min(nx - 1);
            let row: Vec<String> = (x0..=x1).map(|x| top[x].map(|z| format!("{:.0}", z as f64 * sz * 1e6)).unwrap_or("-".into())).collect();
            println!("  top y {:3} ({:6.1} um, {:+6.1} from tip): {}", y, y as f64 * sy * 1e6, (y as f64 * sy - gt.tip.y) * 1e6, row.join(" "));
        }
    }
    if let Some(t) = seg.visual_tip {
        println!("visual tip {:.1?} um", (t * 1e6).as_slice());
    }
    seg
}

/// The localization's result, axis, pose and tip-end fit.
fn print_localization(volume: &perception::Volume, model: &NeedleModel, gt: Option<&perception::GroundTruth>) -> perception::Localization {
    let l = localize(volume, model, None, &LocalizeOptions::default());
    println!("result: rejected {:?}, in_tissue {}, tip {:?}", l.result.rejected, l.in_tissue, l.result.tip.map(|t| t * 1e6));
    if let Some(a) = &l.axis {
        println!(
            "axis dir {:.4?}, point {:.1?}, rms {:.1} um, centres {}",
            a.line.direction.as_slice(),
            (a.line.point * 1e6).as_slice(),
            a.rms * 1e6,
            a.centres.len()
        );
    }
    if let Some(p) = &l.pose {
        println!(
            "pose tip {:.1?} um, axis {:.4?}, roll {:.1} deg, rms {:.1} um",
            (p.pose.tip * 1e6).as_slice(),
            p.pose.axis.as_slice(),
            p.pose.roll.to_degrees(),
            p.rms * 1e6
        );
    }
    if let Some(f) = &l.tip_end {
        println!(
            "tip-end fit: tip {:.1?} um, shift {:.1} um, roll {:.1} deg, rms {:.1} um over {} sections",
            (f.pose.tip * 1e6).as_slice(),
            f.shift * 1e6,
            f.roll.to_degrees(),
            f.rms * 1e6,
            f.sections
        );
        if let Some(gt) = gt {
            println!("tip-end error {:.1} um (along axis {:.1} um)", (f.pose.tip - gt.tip).norm() * 1e6, (f.pose.tip - gt.tip).dot(&gt.axis) * 1e6);
        }
    }
    l
}

/// The tip-end fit in detail: its observations, timings and silhouette cost at the truth.
fn print_tip_end_detail(
    volume: &perception::Volume,
    model: &NeedleModel,
    seg: &perception::segmentation::Segmentation,
    l: &perception::Localization,
    gt: &perception::GroundTruth,
    p: &perception::pose::PoseEstimate,
) {
    use perception::shape::{tip_direction, NeedlePose, PosedNeedle};
    let r = model.tip_diameter() / 2.0;
    let line = perception::geometry::Line3 { point: p.pose.tip - tip_direction(&p.pose.axis, p.pose.roll) * r, direction: p.pose.axis };
    let retina: Vec<_> = seg.retina.iter().map(|p| p.position).collect();
    let extent = [volume.dims[0] as f64 * volume.voxel_size[0], volume.dims[1] as f64 * volume.voxel_size[1]];
    let so = perception::surface::SurfaceOptions::default();
    let ilm = perception::surface::SurfaceGrid::reconstruct(&retina, extent, &so);
    let t0 = std::time::Instant::now();
    let (obs, hws) = perception::localize::tip_end_observations(volume, seg, &line, model, &ilm, so.tangent_k, volume.meta.distortion.as_ref());
    let t1 = std::time::Instant::now();
    println!("visible half-width candidates {:.1?} um", hws.iter().map(|h| h * 1e6).collect::<Vec<_>>());
    let hw = hws.first().copied().unwrap_or(f64::INFINITY);
    let vt = seg.visual_tip.unwrap_or_default();
    let per = volume.voxel_size[1] / line.direction.y.abs();
    let range = (per + model.tip_diameter() / 2.0, 2.0 * per + model.tip_diameter());
    let _ = perception::pose::fit_tip_end(&obs, &line, &vt, model, p.pose.roll, range, 3.5 * volume.voxel_size[0], hw);
    let t2 = std::time::Instant::now();
    let pts: Vec<_> = seg.needle.iter().map(|p| p.position).collect();
    let _ = perception::pose::estimate_pose(&pts, &line, &vt, model, &perception::pose::PoseOptions::default());
    println!(
        "observations {:.2} ms, fit {:.2} ms, sr-icp {:.2} ms",
        (t1 - t0).as_secs_f64() * 1e3,
        (t2 - t1).as_secs_f64() * 1e3,
        t2.elapsed().as_secs_f64() * 1e3
    );
    let truth = PosedNeedle::new(model, NeedlePose { tip: gt.tip, axis: gt.axis, roll: gt.roll });
    let fit = l.tip_end.as_ref().map(|f| PosedNeedle::new(model, f.pose));
    let mw = 3.5 * volume.voxel_size[0];
    let vis = perception::pose::Visibility::from_half_width(&line.direction, r, hw);
    println!(
        "visible half width {:.1} um (least facing {:.3}); cost at truth {:.1}, at fit {:?}",
        hw * 1e6,
        vis.min_facing,
        perception::pose::silhouette_cost(&obs, &truth, mw, vis) * 1e12,
        fit.as_ref().map(|f| perception::pose::silhouette_cost(&obs, f, mw, vis) * 1e12)
    );
    for o in &obs {
        let t = perception::pose::visible_section_extent(&truth, o.y, vis);
        let f = fit.as_ref().and_then(|f| perception::pose::visible_section_extent(f, o.y, vis));
        let fmt = |e: Option<(f64, f64)>| e.map(|(a, b)| format!("[{:.1}, {:.1}]", a * 1e6, b * 1e6)).unwrap_or("-".into());
        println!("  y {:7.1}: obs {:20} truth {:20} fit {:20}", o.y * 1e6, fmt(o.extent), fmt(t.map(|t| (t.0, t.1))), fmt(f.map(|t| (t.0, t.1))));
    }
}

/// The needle points above the range (its mirror ghost mirrored back) against the true needle's
/// top surface in the same A-scan: their mean and spread of depth offset.
fn print_ghost_offsets(model: &NeedleModel, seg: &perception::segmentation::Segmentation, gt: &perception::GroundTruth) {
    use perception::shape::{NeedlePose, PosedNeedle};
    let truth = PosedNeedle::new(model, NeedlePose { tip: gt.tip, axis: gt.axis, roll: gt.roll });
    let offsets: Vec<f64> = seg
        .needle
        .iter()
        .filter(|p| p.position.z < 0.0)
        .filter_map(|p| {
            let origin = nalgebra::Vector3::new(p.position.x, p.position.y, -3e-3);
            let t = truth.first_hit(&origin, &nalgebra::Vector3::z(), 4e-3, 0.2e-6)?;
            Some(p.position.z - (origin.z + t))
        })
        .collect();
    if offsets.is_empty() {
        return;
    }
    let n = offsets.len() as f64;
    let mean = offsets.iter().sum::<f64>() / n;
    let sd = (offsets.iter().map(|o| (o - mean).powi(2)).sum::<f64>() / n).sqrt();
    println!("ghost points vs the true top surface: {} of them, offset mean {:+.1} sd {:.1} um", offsets.len(), mean * 1e6, sd * 1e6);
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("time") {
        return time_localize(args.get(1).context("time FILE [RUNS]")?, args.get(2).map(|r| r.parse()).transpose()?.unwrap_or(40));
    }
    if args.first().map(String::as_str) == Some("calib") {
        return write_calibration_volume(args.get(1).context("calib OUT")?, args.get(2).map(|r| r.parse()).transpose()?.unwrap_or(0.0));
    }
    let path = args.first().context("usage: perception_debug FILE [needle]")?;
    let name = args.get(1).map(String::as_str).unwrap_or("30g");
    let model = match NeedleModel::builtin(name) {
        Some(m) => m,
        None => NeedleModel::load(std::path::Path::new(name)).with_context(|| format!("needle {name}: neither built in nor a needle TOML"))?,
    };
    let volume = read_nifti(std::path::Path::new(path))?;
    let gt = volume.meta.ground_truth.clone();
    println!("dims {:?}, voxel {:?} um", volume.dims, volume.voxel_size.map(|v| v * 1e6));
    if let Some(gt) = &gt {
        println!("truth: tip {:.1?} um, axis {:.4?}, depth {:.1} um", (gt.tip * 1e6).as_slice(), gt.axis.as_slice(), gt.depth * 1e6);
    }
    let seg = print_segmentation(&volume, &model, gt.as_ref());
    if let Some(gt) = &gt {
        print_ghost_offsets(&model, &seg, gt);
    }
    let l = print_localization(&volume, &model, gt.as_ref());
    if let (Some(gt), Some(p)) = (&gt, &l.pose) {
        print_tip_end_detail(&volume, &model, &seg, &l, gt, p);
    }
    if let (Some(gt), Some(t)) = (&gt, l.result.tip) {
        println!("tip error {:.1} um, depth error {:?} um", (t - gt.tip).norm() * 1e6, l.result.depth.map(|d| (d - gt.depth) * 1e6));
    }
    println!("timings {:?}", l.timings);
    Ok(())
}
