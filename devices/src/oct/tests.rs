//! Tests of the OCT simulator against the eye model's geometry (SPEC §3).

use super::*;
use crate::eye::{EyeModel, EyeParams};
use nalgebra::Vector3;
use perception::{NeedleModel, Volume};

fn eye() -> EyeModel {
    EyeModel::new(EyeParams::builtin(), 3)
}

fn scanner(eye: &EyeModel, dims: [usize; 3]) -> OctScanner {
    OctScanner::centred_on_retina(eye, dims, SCAN_RANGE_3MM).unwrap()
}

fn needle(name: &str) -> NeedleModel {
    NeedleModel::builtin(name).unwrap()
}

/// A needle state given in frame O.
fn state_in_o(scanner: &OctScanner, tip_o: Vector3<f64>, axis_o: Vector3<f64>, roll: f64) -> NeedleState {
    NeedleState::new(scanner.w_from_o(&tip_o), scanner.pose_wo.rotation * axis_o.normalize(), roll)
}

/// Depth (O z) at which `f` along the O column (x, y) changes sign from positive to ≤ 0, by
/// bisection — independent of the renderer's ray code.
fn crossing(scanner: &OctScanner, x: f64, y: f64, f: impl Fn(&Vector3<f64>) -> f64) -> f64 {
    let at = |z: f64| f(&scanner.w_from_o(&Vector3::new(x, y, z)));
    let (mut lo, mut hi) = (-1e-3, 4e-3);
    assert!(at(lo) > 0.0 && at(hi) <= 0.0);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if at(mid) > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

fn ilm_z(eye: &EyeModel, scanner: &OctScanner, x: f64, y: f64) -> f64 {
    crossing(scanner, x, y, |p| -eye.depth_below_ilm(p))
}

fn rpe_z(eye: &EyeModel, scanner: &OctScanner, x: f64, y: f64) -> f64 {
    crossing(scanner, x, y, |p| eye.margin_to_rpe(p))
}

fn column(volume: &Volume, x: usize, y: usize) -> &[u8] {
    let nz = volume.dims[2];
    let start = volume.index(x, y, 0);
    &volume.data[start..start + nz]
}

/// Index of the strongest rising edge (the first pixel after the step) within `[from, to)`.
fn strongest_rising_edge(profile: &[f64], from: usize, to: usize) -> usize {
    (from.max(1)..to.min(profile.len())).max_by(|&a, &b| (profile[a] - profile[a - 1]).total_cmp(&(profile[b] - profile[b - 1]))).unwrap()
}

fn as_f64(c: &[u8]) -> Vec<f64> {
    c.iter().map(|&v| v as f64).collect()
}

#[test]
fn acquisition_time_follows_a_scan_rate() {
    let eye = eye();
    let full = scanner(&eye, OctResolution::Full.dims());
    assert!((full.acquisition_time() - 2.4272592592592593).abs() < 1e-12);
    assert!((full.acquisition_time() - 512.0 * 128.0 / 27_000.0).abs() < 1e-12);
    let quarter = scanner(&eye, OctResolution::Quarter.dims());
    assert!((quarter.acquisition_time() - 128.0 * 32.0 / A_SCAN_RATE_HZ).abs() < 1e-12);
    let volume = render(&eye, &needle("30g"), None, &quarter, &RenderOptions::geometric(), 1).unwrap();
    assert_eq!(volume.meta.acquisition_time, quarter.acquisition_time());
    assert_eq!(volume.meta.scan_range, SCAN_RANGE_3MM);
    assert_eq!(volume.dims, [128, 32, 256]);
    assert!(volume.meta.ground_truth.is_none());
    assert_eq!(volume.meta.distortion, None);
    let with = render(&eye, &needle("30g"), None, &quarter, &RenderOptions { noise: NoiseSettings::none(), ..RenderOptions::default() }, 1).unwrap();
    assert_eq!(with.meta.distortion, Some(perception::Distortion::THESIS));
}

#[test]
fn centred_scanner_puts_target_mid_field_at_a_third_of_the_depth() {
    let eye = eye();
    for range in [SCAN_RANGE_3MM, SCAN_RANGE_4MM] {
        let s = OctScanner::centred_on_retina(&eye, [512, 128, 1024], range).unwrap();
        let [dx, dy, dz] = s.voxel_size();
        let t = s.o_from_w(&eye.target_on_ilm());
        assert!((t.x - 255.5 * dx).abs() < 1e-12 && (t.y - 63.5 * dy).abs() < 1e-12, "{t:?}");
        assert!((t.z - 1024.0 / 3.0 * dz).abs() < 1e-12);
        // O.z points away from the microscope (−W.z).
        assert!((s.pose_wo.rotation * Vector3::z() - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
    }
}

#[test]
fn invalid_configuration_is_rejected() {
    let eye = eye();
    assert!(matches!(OctScanner::centred_on_retina(&eye, [2, 1, 8], SCAN_RANGE_3MM), Err(OctError::InvalidDims { .. })));
    let s = scanner(&eye, [32, 4, 64]);
    let bad_axis = NeedleState::new(eye.target_on_ilm(), Vector3::zeros(), 0.0);
    assert_eq!(render(&eye, &needle("30g"), Some(&bad_axis), &s, &RenderOptions::geometric(), 0).unwrap_err(), OctError::ZeroNeedleAxis);
    let nan_tip = NeedleState::new(Vector3::new(f64::NAN, 0.0, 0.0), Vector3::x(), 0.0);
    assert!(matches!(render(&eye, &needle("30g"), Some(&nan_tip), &s, &RenderOptions::geometric(), 0), Err(OctError::NonFinite { .. })));
    let burst = RenderOptions { fault: OctFault::NoiseBurst { sigma: 10.0, first_bscan: 4, bscan_count: 1 }, ..RenderOptions::geometric() };
    assert!(matches!(render(&eye, &needle("30g"), None, &s, &burst, 0), Err(OctError::InvalidParameter { .. })));
}

#[test]
fn galvo_mapping_round_trips_and_rays_are_straight() {
    let g = GalvoDistortion::THESIS;
    for raw in [Vector3::new(0.0, 0.0, 0.0), Vector3::new(3e-3, 0.2e-3, 1.9e-3), Vector3::new(1.2e-3, 2.9e-3, 0.7e-3)] {
        let t = g.true_from_raw(&raw);
        assert!((g.raw_from_true(&t) - raw).norm() < 1e-12, "{raw:?}");
        let ray = g.ray(raw.x, raw.y);
        assert!((ray.at(raw.z) - t).norm() < 1e-12);
        assert!((ray.direction.norm() - 1.0).abs() < 1e-12);
    }
    // On the pivot column nothing moves.
    let p = Vector3::new(1.489e-3, 1.068e-3, 1e-3);
    assert!((g.true_from_raw(&p) - p).norm() < 1e-12);
}

#[test]
fn ilm_and_rpe_appear_where_the_eye_model_says_noise_free() {
    let eye = eye();
    let s = scanner(&eye, [32, 5, 1024]);
    let volume = render(&eye, &needle("30g"), None, &s, &RenderOptions::geometric(), 1).unwrap();
    let [dx, dy, dz] = s.voxel_size();
    for iy in 0..5 {
        for ix in (0..32).step_by(5) {
            let profile = as_f64(column(&volume, ix, iy));
            let ilm = ilm_z(&eye, &s, ix as f64 * dx, iy as f64 * dy) / dz;
            let edge = strongest_rising_edge(&profile, 0, 1024);
            assert!((edge as f64 - ilm).abs() <= 1.0, "ILM at ({ix},{iy}): edge {edge} vs model {ilm:.2}");
            let rpe = rpe_z(&eye, &s, ix as f64 * dx, iy as f64 * dy) / dz;
            // Below the photoreceptor lines, the RPE's rising edge.
            let rpe_edge = strongest_rising_edge(&profile, (rpe - 8.0) as usize, (rpe + 8.0) as usize);
            assert!((rpe_edge as f64 - rpe).abs() <= 1.0, "RPE at ({ix},{iy}): edge {rpe_edge} vs model {rpe:.2}");
            // The RPE band is the brightest tissue below the ILM line.
            let band = profile[rpe.ceil() as usize..rpe.ceil() as usize + 8].iter().copied().fold(0.0, f64::max);
            let inner = profile[ilm.ceil() as usize + 8..rpe as usize - 25].iter().copied().fold(0.0, f64::max);
            assert!(band > inner, "RPE band {band} vs inner retina {inner}");
            // Vitreous dark.
            assert!(profile[..(ilm as usize).saturating_sub(5)].iter().all(|&v| v < 20.0));
        }
    }
}

#[test]
fn ilm_edge_survives_speckle_and_noise() {
    let eye = eye();
    // Fine lateral sampling: the retina is tilted by 8° in this field (target at polar 172°).
    let s = scanner(&eye, [512, 2, 1024]);
    let options = RenderOptions { distortion: None, ..RenderOptions::default() };
    let volume = render(&eye, &needle("30g"), None, &s, &options, 11).unwrap();
    let [dx, dy, dz] = s.voxel_size();
    let (mut good, mut total) = (0, 0);
    for iy in 0..2 {
        for ix in (8..504).step_by(16) {
            // Average five neighbouring A-scans and three pixels in depth (speckle is exponential).
            let mut profile = vec![0.0f64; 1024];
            for x in ix - 2..=ix + 2 {
                for (p, v) in profile.iter_mut().zip(column(&volume, x, iy)) {
                    *p += *v as f64;
                }
            }
            let smooth: Vec<f64> = (0..1024usize).map(|z| profile[z.saturating_sub(1)..(z + 2).min(1024)].iter().sum::<f64>()).collect();
            let ilm = ilm_z(&eye, &s, ix as f64 * dx, iy as f64 * dy) / dz;
            let edge = strongest_rising_edge(&smooth, 0, 1024) as f64;
            total += 1;
            if (edge - ilm).abs() <= 2.0 {
                good += 1;
            }
        }
    }
    assert!(good * 10 >= total * 9, "{good}/{total} A-scans within 2 px of the ILM");
}

/// 30G needle above the retina in the B-scan `iy`, tip `height` above the ILM, descending at
/// `angle_deg` along +x.
fn needle_scene(eye: &EyeModel, s: &OctScanner, ix: f64, iy: usize, height: f64, angle_deg: f64) -> NeedleState {
    let [dx, dy, _] = s.voxel_size();
    let (x, y) = (ix * dx, iy as f64 * dy);
    let tip = Vector3::new(x, y, ilm_z(eye, s, x, y) - height);
    let a = angle_deg.to_radians();
    state_in_o(s, tip, Vector3::new(a.cos(), 0.0, a.sin()), 0.0)
}

#[test]
fn needle_top_surface_ends_at_the_ground_truth_tip_and_casts_a_shadow() {
    let eye = eye();
    let s = scanner(&eye, [128, 9, 1024]);
    let [dx, _, dz] = s.voxel_size();
    let state = needle_scene(&eye, &s, 80.3, 4, 250e-6, 20.0);
    let volume = render(&eye, &needle("30g"), Some(&state), &s, &RenderOptions::geometric(), 5).unwrap();
    let gt = volume.meta.ground_truth.clone().unwrap();
    assert!(gt.needle_visible);
    assert_eq!(gt.needle, "30g");
    assert!((gt.tip - s.o_from_w(&state.tip)).norm() < 1e-12);
    assert!((gt.depth + 250e-6).abs() < 5e-6, "depth {}", gt.depth);
    assert!((gt.ilm_z_at_tip - ilm_z(&eye, &s, gt.tip.x, gt.tip.y)).abs() < 0.2e-6);
    assert!((gt.rpe_margin - (250e-6 + eye.margin_to_rpe(&eye.target_on_ilm()))).abs() < 30e-6);
    let ilm_px = (gt.ilm_z_at_tip / dz) as usize;
    // Last column (toward the tip) with metal above the retina.
    let bright = |x: usize| column(&volume, x, 4)[..ilm_px - 10].iter().any(|&v| v >= 200);
    let last = (0..128).filter(|&x| bright(x)).max().unwrap();
    let tip_px = gt.tip.x / dx;
    assert!((last as f64 - tip_px).abs() <= 1.5, "needle ends at column {last}, tip at {tip_px:.2}");
    assert!((s.voxel_of_w(&state.tip, None) - gt.tip.component_div(&Vector3::from(s.voxel_size()))).norm() < 1e-9);
    assert!(!bright(last + 2) && !bright(last + 5));
    // Top surface of the needle a few columns behind the tip: a bright band, shadow under it.
    let behind = last - 8;
    let c = column(&volume, behind, 4);
    let top = c.iter().position(|&v| v >= 200).unwrap();
    assert!(top < ilm_px - 20);
    let retina_under = c[ilm_px..ilm_px + 100].iter().map(|&v| v as f64).sum::<f64>() / 100.0;
    let free = column(&volume, 120, 4);
    let retina_free = free[ilm_px..ilm_px + 100].iter().map(|&v| v as f64).sum::<f64>() / 100.0;
    assert!(retina_free - retina_under > 100.0, "shadow {retina_under} vs free {retina_free}");
    // With the galvanometer distortion on, the tip shows where the inverse of Eq. 4.1 puts it.
    let g = GalvoDistortion::THESIS;
    let distorted = render(&eye, &needle("30g"), Some(&state), &s, &RenderOptions { distortion: Some(g), ..RenderOptions::geometric() }, 5).unwrap();
    assert_eq!(distorted.meta.ground_truth.as_ref().unwrap().tip, gt.tip);
    let predicted = s.voxel_of_w(&state.tip, Some(&g));
    assert!((predicted.y - 4.0).abs() < 0.05);
    let bright_distorted = |x: usize| column(&distorted, x, 4)[..ilm_px - 20].iter().any(|&v| v >= 200);
    let last_distorted = (0..128).filter(|&x| bright_distorted(x)).max().unwrap();
    assert!((last_distorted as f64 - predicted.x).abs() <= 1.5, "distorted: needle ends at {last_distorted}, predicted {:.2}", predicted.x);
    // No needle in a B-scan far to the side.
    let side_ilm = (ilm_z(&eye, &s, behind as f64 * dx, 0.0) / dz) as usize;
    assert!(column(&volume, behind, 0)[..side_ilm - 10].iter().all(|&v| v < 50));
}

#[test]
fn mirror_ghost_appears_where_the_needle_leaves_the_range() {
    let eye = eye();
    let s = scanner(&eye, [128, 9, 1024]);
    let [dx, dy, dz] = s.voxel_size();
    let state = needle_scene(&eye, &s, 80.3, 4, 250e-6, 20.0);
    let volume = render(&eye, &needle("30g"), Some(&state), &s, &RenderOptions::geometric(), 5).unwrap();
    let contact = needle_contact(&eye, &state).unwrap();
    let geometry = NeedleGeometry::build(&needle("30g"), &state, &s.up_w(), contact.length_in_tissue).unwrap();
    let x = 10;
    let origin = s.w_from_o(&Vector3::new(x as f64 * dx, 4.0 * dy, 0.0));
    let dir = s.pose_wo.rotation * Vector3::z();
    let hit = geometry.first_hit(&origin, &dir, -0.03, 0.002).unwrap();
    assert!(hit.t < 0.0 && -hit.t < 2e-3, "needle top at {} m", hit.t);
    let ghost_px = -hit.t / dz;
    let c = column(&volume, x, 4);
    let peak = (0..1024).max_by_key(|&z| c[z]).unwrap();
    assert!(c[peak] >= 200 && (peak as f64 - ghost_px).abs() <= 8.0, "ghost at {peak}, expected just above {ghost_px:.1}");
    // The ghost extends toward the top of the image, not below its conjugate depth.
    assert!(c[(ghost_px + 3.0) as usize] < 50);
    // The needle above the range still shadows the retina.
    let ilm_px = (ilm_z(&eye, &s, x as f64 * dx, 4.0 * dy) / dz) as usize;
    let ghost = ghost_px as usize - 24..ghost_px as usize + 2;
    assert!((ilm_px..ilm_px + 100).filter(|z| !ghost.contains(z)).all(|z| c[z] < 100), "{:?} ilm {ilm_px} ghost {ghost_px}", &c[ilm_px - 5..ilm_px + 100]);
}

#[test]
fn ilm_indents_before_puncture_and_closes_after() {
    let eye = eye();
    let s = scanner(&eye, [128, 9, 1024]);
    let [dx, dy, dz] = s.voxel_size();
    let ahead = 84;
    let undeformed = ilm_z(&eye, &s, ahead as f64 * dx, 4.0 * dy) / dz;
    let edge_at = |depth: f64| {
        let state = needle_scene(&eye, &s, 80.3, 4, -depth, 45.0);
        let volume = render(&eye, &needle("30g"), Some(&state), &s, &RenderOptions::geometric(), 5).unwrap();
        let profile = as_f64(column(&volume, ahead, 4));
        (strongest_rising_edge(&profile, 0, 1024) as f64, volume.meta.ground_truth.unwrap())
    };
    // 30 µm below the undeformed ILM, less than max_indentation (60 µm): the ILM gives way.
    let (pressed, gt) = edge_at(30e-6);
    assert!((gt.depth - 30e-6).abs() < 1e-6, "{}", gt.depth);
    let push = (pressed - undeformed) * dz;
    assert!(push > 20e-6 && push < 33e-6, "ILM pushed {:.1} µm", push * 1e6);
    // 100 µm: punctured, the membrane closes back around the needle.
    let (closed, _) = edge_at(100e-6);
    assert!((closed - undeformed).abs() <= 1.0, "ILM at {closed} vs {undeformed:.2}");
    let contact = needle_contact(&eye, &needle_scene(&eye, &s, 80.3, 4, -30e-6, 45.0)).unwrap();
    assert!(!contact.punctured && (contact.indentation - 30e-6).abs() < 1e-6, "{contact:?}");
}

#[test]
fn needle_inside_the_retina_has_low_contrast() {
    let eye = eye();
    let s = scanner(&eye, [128, 9, 1024]);
    let [dx, dy, dz] = s.voxel_size();
    let state = needle_scene(&eye, &s, 80.3, 4, -150e-6, 20.0);
    let volume = render(&eye, &needle("30g"), Some(&state), &s, &RenderOptions::geometric(), 5).unwrap();
    let gt = volume.meta.ground_truth.clone().unwrap();
    assert!(gt.depth > 149e-6 && gt.rpe_margin > 0.0);
    let tip_px = (gt.tip.x / dx) as usize;
    for x in tip_px - 3..=tip_px {
        let c = column(&volume, x, 4);
        let ilm = ilm_z(&eye, &s, x as f64 * dx, 4.0 * dy) / dz;
        let rpe = rpe_z(&eye, &s, x as f64 * dx, 4.0 * dy) / dz;
        // Nothing above the ILM, nothing metal-bright inside the retina.
        assert!(c[..ilm as usize - 3].iter().all(|&v| v < 50), "column {x}");
        let inside = c[ilm as usize..rpe as usize - 10].iter().copied().max().unwrap();
        assert!(inside < 245, "column {x}: {inside}");
    }
    // Farther back the shaft is still above the ILM: metal-bright.
    let c = column(&volume, tip_px - 30, 4);
    assert!(c.iter().any(|&v| v >= 250));
}

#[test]
fn same_seed_same_bytes_different_seed_differs_and_thread_count_does_not_matter() {
    let eye = eye();
    let s = scanner(&eye, [64, 6, 256]);
    let state = needle_scene(&eye, &s, 40.0, 3, 100e-6, 25.0);
    let options = RenderOptions::default();
    let a = render(&eye, &needle("30g"), Some(&state), &s, &options, 42).unwrap();
    let b = render(&eye, &needle("30g"), Some(&state), &s, &options, 42).unwrap();
    let c = render(&eye, &needle("30g"), Some(&state), &s, &options, 43).unwrap();
    let single =
        rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| render(&eye, &needle("30g"), Some(&state), &s, &options, 42).unwrap());
    assert_eq!(a.data, b.data);
    assert_eq!(a.data, single.data);
    assert_eq!(a.meta, b.meta);
    let differing = a.data.iter().zip(&c.data).filter(|(x, y)| x != y).count();
    assert!(differing > a.data.len() / 2, "{differing} of {} voxels differ", a.data.len());
}

#[test]
fn speckle_is_exponential_and_correlated() {
    let mut g = speckle::BscanSpeckle::new(7, 0, 4096, 1, speckle::SpeckleGrain::default());
    g.push_column();
    g.push_column();
    let mut samples = Vec::new();
    let mut out = vec![0f32; 4096];
    for _ in 0..20 {
        g.push_column();
        g.speckle(&mut out);
        samples.extend(out.iter().map(|&v| v as f64));
    }
    let n = samples.len() as f64;
    let mean = samples.iter().sum::<f64>() / n;
    let var = samples.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    assert!((mean - 1.0).abs() < 0.05, "mean {mean}");
    // Exponential: standard deviation equals the mean (speckle contrast 1).
    assert!((var.sqrt() - 1.0).abs() < 0.1, "sd {}", var.sqrt());
    // Neighbouring pixels correlate, pixels 8 apart do not.
    let corr = |lag: usize| {
        let pairs: Vec<(f64, f64)> = (0..4096 - lag).map(|z| (samples[z], samples[z + lag])).collect();
        pairs.iter().map(|(a, b)| (a - mean) * (b - mean)).sum::<f64>() / pairs.len() as f64 / var
    };
    assert!(corr(1) > 0.5, "lag-1 correlation {}", corr(1));
    assert!(corr(8).abs() < 0.1, "lag-8 correlation {}", corr(8));
    // Four compounded looks: Gamma(4), contrast 1/2.
    let mut g = speckle::BscanSpeckle::new(7, 1, 4096, 4, speckle::SpeckleGrain::default());
    g.push_column();
    g.push_column();
    let mut samples = Vec::new();
    for _ in 0..10 {
        g.push_column();
        g.speckle(&mut out);
        samples.extend(out.iter().map(|&v| v as f64));
    }
    let n = samples.len() as f64;
    let mean = samples.iter().sum::<f64>() / n;
    let sd = (samples.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    assert!((mean - 1.0).abs() < 0.05 && (sd - 0.5).abs() < 0.06, "mean {mean} sd {sd}");
}

#[test]
fn distortion_curves_a_flat_slide_and_eq_4_1_flattens_it() {
    let eye = eye();
    let s = scanner(&eye, [64, 9, 1024]);
    let [dx, dy, dz] = s.voxel_size();
    let slide = GlassSlide { flatness: 0.0, ..GlassSlide::default() };
    let top_edge = |volume: &Volume, x: usize| column(volume, x, 4).iter().position(|&v| v >= 128).unwrap() as f64;
    let flat = render_glass_slide(&slide, &s, &RenderOptions::geometric(), 0).unwrap();
    let options = RenderOptions { distortion: Some(GalvoDistortion::THESIS), ..RenderOptions::geometric() };
    let curved = render_glass_slide(&slide, &s, &options, 0).unwrap();
    assert_eq!(curved.meta.distortion, Some(perception::Distortion::THESIS));
    let expected_top = slide.top_depth / dz;
    for x in 0..64 {
        assert!((top_edge(&flat, x) - expected_top).abs() <= 1.0);
    }
    // Centre column (near x_c) vs the edges: the edges appear deeper by ≈ Δx²/(2 z_xc).
    let centre = (1.489e-3 / dx).round() as usize;
    for x in [0usize, 63] {
        let dxm = x as f64 * dx - 1.489e-3;
        let predicted = dxm * dxm / (2.0 * 151.563e-3) / dz;
        let sag = top_edge(&curved, x) - top_edge(&curved, centre);
        assert!(sag > 0.0, "distortion must push the edges deeper (sag {sag})");
        assert!((sag - predicted).abs() <= 1.5, "sag {sag} px vs predicted {predicted:.2} px");
        assert!((top_edge(&flat, x) - top_edge(&flat, centre)).abs() <= 1.0);
    }
    // Eq. 4.1 applied to the raw surface points recovers the flat surface.
    let g = GalvoDistortion::THESIS;
    for x in 0..64 {
        let raw = Vector3::new(x as f64 * dx, 4.0 * dy, top_edge(&curved, x) * dz);
        let corrected = g.true_from_raw(&raw);
        assert!((corrected.z - slide.top_depth).abs() <= dz, "column {x}: {:.2} µm off", (corrected.z - slide.top_depth) * 1e6);
    }
    // The default slide (±3 µm) stays within its flatness.
    let rough = render_glass_slide(&GlassSlide::default(), &s, &RenderOptions::geometric(), 0).unwrap();
    for x in 0..64 {
        assert!((top_edge(&rough, x) - expected_top).abs() <= 3e-6 / dz + 1.0);
    }
}

#[test]
fn faults_blank_saturated_noise_burst_and_needle_absent() {
    let eye = eye();
    let s = scanner(&eye, [64, 6, 256]);
    let state = needle_scene(&eye, &s, 40.0, 3, 150e-6, 20.0);
    let with = |fault: OctFault| render(&eye, &needle("30g"), Some(&state), &s, &RenderOptions { fault, ..RenderOptions::geometric() }, 9).unwrap();
    let blank = with(OctFault::Blank);
    assert!(blank.data.iter().all(|&v| v <= 2));
    assert!(!blank.meta.ground_truth.as_ref().unwrap().needle_visible);
    let saturated = with(OctFault::Saturated);
    assert!(saturated.data.iter().all(|&v| v >= 253));
    let clean = with(OctFault::None);
    assert!(clean.meta.ground_truth.as_ref().unwrap().needle_visible);
    let burst = with(OctFault::NoiseBurst { sigma: 40.0, first_bscan: 2, bscan_count: 2 });
    let bscan = 64 * 256;
    assert_eq!(clean.data[..2 * bscan], burst.data[..2 * bscan]);
    assert_eq!(clean.data[4 * bscan..], burst.data[4 * bscan..]);
    // σ measured where clipping cannot bite (mid-grey voxels).
    let diffs: Vec<f64> = clean.data[2 * bscan..4 * bscan]
        .iter()
        .zip(&burst.data[2 * bscan..4 * bscan])
        .filter(|(c, _)| (**c as i32 - 128).abs() < 40)
        .map(|(c, b)| *b as f64 - *c as f64)
        .collect();
    assert!(diffs.len() > 1000);
    let sd = (diffs.iter().map(|d| d * d).sum::<f64>() / diffs.len() as f64).sqrt();
    assert!((sd - 40.0).abs() < 8.0, "burst σ {sd}");
    let absent = with(OctFault::NeedleAbsent);
    let gt = absent.meta.ground_truth.clone().unwrap();
    assert!(!gt.needle_visible);
    assert_eq!(gt.tip, clean.meta.ground_truth.unwrap().tip);
    let nothing = render(&eye, &needle("30g"), None, &s, &RenderOptions::geometric(), 9).unwrap();
    assert_eq!(absent.data, nothing.data);
}

#[test]
fn flexible_needle_bends_in_tissue_and_microcannula_renders_its_taper() {
    let eye = eye();
    let s = scanner(&eye, [128, 9, 512]);
    let straight = needle_scene(&eye, &s, 80.3, 4, -150e-6, 30.0);
    let contact = needle_contact(&eye, &straight).unwrap();
    assert!(contact.punctured && contact.length_in_tissue > 250e-6);
    let bend = NeedleBend { curvature: 400.0, direction: std::f64::consts::FRAC_PI_2 };
    let bent = straight.with_bend(bend);
    let model = needle("41g");
    let a = render(&eye, &model, Some(&straight), &s, &RenderOptions::geometric(), 1).unwrap();
    let b = render(&eye, &model, Some(&bent), &s, &RenderOptions::geometric(), 1).unwrap();
    let (ta, tb) = (a.meta.ground_truth.unwrap().tip, b.meta.ground_truth.unwrap().tip);
    let expected = 0.5 * 400.0 * contact.length_in_tissue.powi(2);
    assert!(((tb - ta).norm() - expected).abs() < 1e-9, "tip moved {} vs {}", (tb - ta).norm(), expected);
    // The simulated world's truth takes the same bent tip without building the geometry.
    let truth_o = s.o_from_w(&bent_tip(&eye, &model, &bent, &s.up_w()).unwrap());
    assert!((truth_o - tb).norm() < 1e-12, "bent_tip {truth_o:?} vs rendered {tb:?}");
    assert_eq!(bent_tip(&eye, &model, &straight, &s.up_w()).unwrap(), straight.tip);
    assert_ne!(a.data, b.data);
    // A bend toward the side (roll frame: π/2) moves the tip perpendicular to the shaft and the
    // microscope direction, i.e. along ±O.y here.
    assert!((tb - ta).y.abs() > 0.99 * (tb - ta).norm());
    // Microcannula: the shadow of the 20G body is wider (in y) than that of the 32G thin part.
    let mc = needle("microcannula");
    let big = OctScanner::centred_on_retina(&eye, [128, 64, 256], SCAN_RANGE_4MM).unwrap();
    let state = needle_scene(&eye, &big, 125.0, 32, 200e-6, 10.0);
    let v = render(&eye, &mc, Some(&state), &big, &RenderOptions::geometric(), 1).unwrap();
    let [dx, dy, dz] = big.voxel_size();
    let shadowed_bscans = |x: usize| {
        (0..64)
            .filter(|&y| {
                let ilm_px = (ilm_z(&eye, &big, x as f64 * dx, y as f64 * dy) / dz) as usize;
                column(&v, x, y)[ilm_px + 2..ilm_px + 20].iter().all(|&g| g < 60)
            })
            .count()
    };
    let tip_px = 125usize;
    let thin = shadowed_bscans(tip_px - (1.0e-3 / dx) as usize);
    let body = shadowed_bscans(tip_px - (3.6e-3 / dx) as usize);
    assert!(thin >= 3 && body > 2 * thin, "shadow width thin {thin} vs body {body} B-scans");
}

/// Process CPU time (user + system) from /proc, to report render cost on a shared machine.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
    Some((fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?) / 100.0)
}

/// `cargo test -p devices --release --lib -- --ignored --nocapture full_volume_render_time`
#[test]
#[ignore]
fn full_volume_render_time() {
    let eye = eye();
    let s = scanner(&eye, OctResolution::Full.dims());
    let state = needle_scene(&eye, &s, 300.0, 64, 200e-6, 25.0);
    let model = needle("30g");
    for (name, options) in
        [("geometric (no speckle, no noise, no distortion)", RenderOptions::geometric()), ("default (speckle, noise, distortion)", RenderOptions::default())]
    {
        let _ = render(&eye, &model, Some(&state), &s, &options, 0).unwrap();
        let mut times = Vec::new();
        let cpu0 = cpu_seconds();
        for seed in 1..=5 {
            let start = std::time::Instant::now();
            let v = render(&eye, &model, Some(&state), &s, &options, seed).unwrap();
            times.push(start.elapsed().as_secs_f64());
            assert!(v.meta.ground_truth.unwrap().needle_visible);
        }
        let cpu = cpu0.zip(cpu_seconds()).map(|(a, b)| (b - a) / 5.0).unwrap_or(f64::NAN);
        times.sort_by(f64::total_cmp);
        println!(
            "{name}: 512x128x1024 on {} threads: wall min {:.3} s, median {:.3} s; CPU {:.3} s per volume",
            rayon::current_num_threads(),
            times[0],
            times[2],
            cpu
        );
    }
    for resolution in [OctResolution::Half, OctResolution::Quarter] {
        let s = scanner(&eye, resolution.dims());
        let state = needle_scene(&eye, &s, resolution.dims()[0] as f64 * 0.6, resolution.dims()[1] / 2, 200e-6, 25.0);
        let start = std::time::Instant::now();
        for seed in 0..10 {
            let _ = render(&eye, &model, Some(&state), &s, &RenderOptions::default(), seed).unwrap();
        }
        println!("default {:?}: wall {:.4} s per volume", resolution.dims(), start.elapsed().as_secs_f64() / 10.0);
    }
}

/// Writes a few B-scans as PGM files under $OCT_DUMP for eyeballing.
#[test]
#[ignore]
fn dump_bscans() {
    let Ok(dir) = std::env::var("OCT_DUMP") else { return };
    let eye = eye();
    let s = scanner(&eye, [512, 16, 1024]);
    let write = |name: &str, v: &Volume, y: usize| {
        let [nx, _, nz] = v.dims;
        let mut out = format!("P5\n{nx} {nz}\n255\n").into_bytes();
        for z in 0..nz {
            for x in 0..nx {
                out.push(v.get(x, y, z));
            }
        }
        std::fs::write(format!("{dir}/{name}.pgm"), out).unwrap();
    };
    let above = needle_scene(&eye, &s, 350.0, 8, 150e-6, 20.0);
    let v = render(&eye, &needle("30g"), Some(&above), &s, &RenderOptions::default(), 1).unwrap();
    write("above", &v, 8);
    let inside = needle_scene(&eye, &s, 350.0, 8, -120e-6, 20.0);
    let v = render(&eye, &needle("30g"), Some(&inside), &s, &RenderOptions::default(), 1).unwrap();
    write("inside", &v, 8);
    let dimple = needle_scene(&eye, &s, 350.0, 8, -40e-6, 45.0);
    let v = render(&eye, &needle("30g"), Some(&dimple), &s, &RenderOptions::default(), 1).unwrap();
    write("dimple", &v, 8);
    let v = render_glass_slide(&GlassSlide::default(), &s, &RenderOptions::default(), 1).unwrap();
    write("slide", &v, 8);
    // Needle across the B-scans (along +y): half-ellipse top surface and shadow per B-scan.
    let [dx, dy, _] = s.voxel_size();
    let tip = Vector3::new(256.0 * dx, 12.0 * dy, ilm_z(&eye, &s, 256.0 * dx, 12.0 * dy) - 150e-6);
    let across = state_in_o(&s, tip, Vector3::new(0.0, 20f64.to_radians().cos(), 20f64.to_radians().sin()), 0.0);
    let v = render(&eye, &needle("30g"), Some(&across), &s, &RenderOptions::default(), 1).unwrap();
    write("across", &v, 10);
    write("across_body", &v, 3);
}

#[test]
fn rotated_scanner_keeps_ground_truth_in_its_own_frame() {
    let eye = eye();
    // B-scans along W.y, looking along the retina's inward normal at the target (tilted 8°).
    let target = eye.target_on_ilm();
    let s = OctScanner::centred_on_looking(&target, &target.normalize(), &Vector3::y(), [128, 9, 1024], SCAN_RANGE_3MM).unwrap();
    let [dx, _, dz] = s.voxel_size();
    assert!((s.pose_wo.rotation * Vector3::x() - Vector3::y()).norm() < 0.02);
    let state = needle_scene(&eye, &s, 70.6, 4, 200e-6, 25.0);
    let volume = render(&eye, &needle("30g"), Some(&state), &s, &RenderOptions::geometric(), 2).unwrap();
    let gt = volume.meta.ground_truth.clone().unwrap();
    assert!((gt.tip - Vector3::new(70.6 * dx, gt.tip.y, gt.tip.z)).norm() < 1e-12);
    assert!((gt.axis - Vector3::new(25f64.to_radians().cos(), 0.0, 25f64.to_radians().sin())).norm() < 1e-12);
    let dy = s.voxel_size()[1];
    let bright = |x: usize| {
        let ilm_px = (ilm_z(&eye, &s, x as f64 * dx, 4.0 * dy) / dz) as usize;
        column(&volume, x, 4)[..ilm_px - 10].iter().any(|&v| v >= 200)
    };
    let last = (0..128).filter(|&x| bright(x)).max().unwrap();
    assert!((last as f64 - 70.6).abs() <= 1.5, "needle ends at {last}");
}
