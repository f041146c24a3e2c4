//! The segmentation's stages on synthetic volumes and its building blocks.

use super::contour::{any_byte_at_least, first_at_least};
use super::*;
use crate::synthetic::Scene;

fn stats_of(volume: &Volume, opts: &SegmentationOptions) -> Vec<BscanStats> {
    (0..volume.dims[1]).map(|y| bscan_stats(volume.bscan(y), volume.dims[2], opts)).collect()
}

#[test]
fn swar_byte_test_matches_scalar() {
    let mut rng = crate::geometry::SplitMix64::new(3);
    for _ in 0..20_000 {
        let word = rng.next_u64();
        let t = (rng.next_u64() & 0xFF) as u8;
        let scalar = word.to_le_bytes().iter().any(|&b| b >= t);
        assert_eq!(any_byte_at_least(word, t), scalar, "{word:x} {t}");
    }
    let col: Vec<u8> = (0..100).map(|i| if i == 77 { 200 } else { 10 }).collect();
    assert_eq!(first_at_least(&col, 0, 150), Some(77));
    assert_eq!(first_at_least(&col, 78, 150), None);
}

#[test]
fn voxel_grid_origin_is_fixed() {
    let p = |x: f64| SurfacePoint { position: Vector3::new(x, 0.0, 0.0), vote: false, bscan: 0 };
    let (v, of) = voxel_grid(&[p(1e-6), p(19e-6), p(21e-6), p(-1e-6)], 20e-6);
    assert_eq!(v.len(), 3);
    assert_eq!(of[0], of[1]);
    assert_ne!(of[1], of[2]);
    assert_ne!(of[0], of[3]);
}

#[test]
fn segments_needle_and_visual_tip_near_truth() {
    let scene = Scene::needle_above_retina([512, 96, 512], 5);
    let (volume, truth) = scene.render();
    let truth = truth.unwrap();
    let model = &scene.needle.as_ref().unwrap().0;
    let opts = SegmentationOptions::for_needle(model.diameter, model.tip_diameter());
    let seg = segment(&volume, &stats_of(&volume, &opts), &opts);
    assert!(seg.needle_votes > 50, "{}", seg.needle_votes);
    assert!(seg.tip_at_low_y);
    assert!(seg.retina.len() > 5 * seg.needle.len(), "{} {}", seg.retina.len(), seg.needle.len());
    // No retina point in the needle cluster: every needle point is above the ILM by > 50 µm.
    for p in &seg.needle {
        let ilm = scene.ilm_z(p.position.x, p.position.y).unwrap();
        assert!(p.position.z < ilm - 50e-6, "{:?}", p.position);
    }
    let tv = seg.visual_tip.unwrap();
    let err = (tv - truth.tip).norm();
    assert!(err < 250e-6, "visual tip {tv} vs {} ({} µm)", truth.tip, err * 1e6);
}

/// A volume of 4 identical B-scans showing one needle-like arc (half ellipse, semi-axes
/// 150 µm) whose top is `top` (m) below the top of the imaging range.
fn arc_volume(top: f64) -> Volume {
    arc_volume_with(|u| top + 150e-6 * (1.0 - (1.0 - u * u).sqrt()), Band::Below)
}

/// The same arc upside down, its lowest point `bottom` (m) below the top of the range: the
/// mirror ghost of a needle's top arc above the range.
fn ghost_arc_volume(bottom: f64) -> Volume {
    arc_volume_with(|u| bottom - 150e-6 * (1.0 - (1.0 - u * u).sqrt()), Band::Below)
}

/// Where a bright line's 8 voxels lie from its depth z(u): below it (a surface seen directly),
/// or above it (a mirror ghost, whose band is reflected with the A-scan).
#[derive(Clone, Copy)]
enum Band {
    Below,
    Above,
}

/// 4 identical B-scans with a bright 8-voxel line along z(u), u the lateral offset from the
/// centre in semi-axes (150 µm), |u| < 0.9.
fn arc_volume_with(z_of: impl Fn(f64) -> f64, band: Band) -> Volume {
    let dims = [256, 4, 256];
    let voxel = [5.86e-6, 23e-6, 1.95e-6];
    let meta = crate::volume::VolumeMeta {
        distortion: None,
        scan_range: [256.0 * voxel[0], 4.0 * voxel[1], 256.0 * voxel[2]],
        acquired_at: 0.0,
        acquisition_time: 0.0,
        ground_truth: None,
    };
    let mut v = Volume::zeros(dims, voxel, meta);
    v.data.iter_mut().for_each(|x| *x = 20);
    let (xc, a) = (128.0 * voxel[0], 150e-6);
    for y in 0..4 {
        for x in 0..256 {
            let u = (x as f64 * voxel[0] - xc) / a;
            if u.abs() < 0.9 {
                let z = z_of(u);
                let k = (z / voxel[2]).round() as usize;
                let rows = match band {
                    Band::Below => k..(k + 8).min(256),
                    Band::Above => k.saturating_sub(7)..k + 1,
                };
                for k in rows {
                    let i = v.index(x, y, k);
                    v.data[i] = 230;
                }
            }
        }
    }
    v
}

/// Eq. 3.1: the arc of a needle reaching the top of the imaging range (where the mirror
/// artefact appears) is not voted; the same arc lower down is. The minor-axis filter
/// m_e < m_t drops arcs wider than the needle.
#[test]
fn reflection_and_minor_axis_filters() {
    let opts = SegmentationOptions::for_needle(0.31e-3, 0.31e-3);
    let mut no_filter = opts.clone();
    no_filter.reflection_margin = -1.0;
    let at_top = arc_volume(0.0);
    assert_eq!(segment(&at_top, &stats_of(&at_top, &opts), &opts).voted_boxes, 0);
    assert_eq!(segment(&at_top, &stats_of(&at_top, &no_filter), &no_filter).voted_boxes, 4);
    let lower = arc_volume(100e-6);
    let seg = segment(&lower, &stats_of(&lower, &opts), &opts);
    assert_eq!(seg.voted_boxes, 4);
    let m_e = 2.0 * seg.boxes[0].ellipse.semi_minor;
    assert!((m_e - 0.3e-3).abs() < 20e-6, "m_e {m_e}");
    let mut narrow = opts.clone();
    narrow.minor_axis_max = 0.2e-3;
    assert_eq!(segment(&lower, &stats_of(&lower, &narrow), &narrow).voted_boxes, 0);
}

/// A needle-sized arc that opens upward is the mirror ghost of a needle above the range: not
/// voted, not in the cloud, but counted as the needle's evidence; a needle arc is not.
#[test]
fn a_mirror_ghost_is_counted_not_voted() {
    let opts = SegmentationOptions::for_needle(0.31e-3, 0.31e-3);
    let ghost = ghost_arc_volume(300e-6);
    let seg = segment(&ghost, &stats_of(&ghost, &opts), &opts);
    assert_eq!((seg.voted_boxes, seg.mirror_ghosts, seg.needle.len() + seg.retina.len()), (0, 4, 0));
    let needle = arc_volume(100e-6);
    assert_eq!(segment(&needle, &stats_of(&needle, &opts), &opts).mirror_ghosts, 0);
}

/// Mirrored back, a mirror ghost is the needle above the range: its boxes are voted and its
/// points lie on the needle's top arc, at minus the depth of the ghost band's lower edge.
#[test]
fn a_mirror_ghost_mirrored_back_lies_on_the_needle_above_the_range() {
    let opts = SegmentationOptions::for_needle(0.31e-3, 0.31e-3);
    let needle_top = |u: f64| -300e-6 + 150e-6 * (1.0 - (1.0 - u * u).sqrt());
    let ghost = arc_volume_with(|u| -needle_top(u), Band::Above);
    let stats = stats_of(&ghost, &opts);
    let bscans = segment_bscans(&ghost, &stats, &opts);
    let dropped = bscans.assemble(&ghost, &opts, Ghosts::Dropped);
    assert_eq!((dropped.voted_boxes, dropped.mirror_ghosts, dropped.needle.len()), (0, 4, 0));
    let mirrored = bscans.assemble(&ghost, &opts, Ghosts::MirroredBack);
    assert_eq!((mirrored.voted_boxes, mirrored.boxes.len()), (4, 4));
    assert!(mirrored.needle.len() > 40 && mirrored.visual_tip.is_some_and(|t| t.z < -200e-6), "{:?}", mirrored.visual_tip);
    let (xc, a, sz) = (128.0 * ghost.voxel_size[0], 150e-6, ghost.voxel_size[2]);
    for b in &mirrored.boxes {
        assert!((b.z_top - needle_top(0.0)).abs() <= 2.0 * sz, "box top {} µm", b.z_top * 1e6);
    }
    // The voxelised cloud averages points within a leaf, so its points are compared to the arc
    // within that leaf's depth span.
    for p in &mirrored.needle {
        let u = ((p.position.x - xc) / a).clamp(-0.9, 0.9);
        assert!((p.position.z - needle_top(u)).abs() <= opts.leaf, "point {:?} vs {}", p.position * 1e6, needle_top(u) * 1e6);
    }
}

#[test]
fn retina_alone_gives_no_votes() {
    let scene = Scene { needle: None, ..Scene::needle_above_retina([512, 32, 512], 9) };
    let (volume, _) = scene.render();
    let opts = SegmentationOptions::for_needle(0.31e-3, 0.31e-3);
    let seg = segment(&volume, &stats_of(&volume, &opts), &opts);
    assert_eq!((seg.needle_votes, seg.mirror_ghosts), (0, 0));
    assert!(seg.visual_tip.is_none());
    assert!(seg.retina.len() > 1000);
}

/// A point `t` (m) along the line through `origin` with direction `n`, pushed `off` across it.
fn along_line(origin: Vector3<f64>, n: Vector3<f64>, t: f64, off: f64, bscan_spacing: f64) -> SurfacePoint {
    let across = n.cross(&Vector3::x()).normalize();
    let position = origin + n * t + across * off;
    SurfacePoint { position, vote: false, bscan: (position.y / bscan_spacing).round() as u32 }
}

/// Grown along the axis, the needle takes the part of its tube that the range shows directly
/// past an unseen stretch (and its visual tip moves there), but neither a surface outside the
/// tube nor one inside it deeper than where the tube crosses zero delay.
#[test]
fn the_needle_grows_along_its_axis_into_its_own_tube_only() {
    let n = Vector3::new(0.0, -0.6, 0.8);
    let origin = Vector3::new(1.5e-3, 1.5e-3, 300e-6);
    let (radius, tolerance, sy) = (165e-6, 50e-6, 20e-6);
    let line = crate::geometry::Line3 { point: origin, direction: n };
    let steps = |from: f64, to: f64| (0..).map(move |k| from + k as f64 * 10e-6).take_while(move |t| *t <= to);
    let ghost: Vec<SurfacePoint> = steps(-900e-6, -600e-6).map(|t| SurfacePoint { vote: true, ..along_line(origin, n, t, 100e-6, sy) }).collect();
    // Seen directly: the bevel face, 300 µm of the axis ahead of the ghost's end, in range.
    let direct: Vec<SurfacePoint> = steps(-300e-6, 0.0).map(|t| along_line(origin, n, t, -50e-6, sy)).collect();
    // Beside the tube, and in it far ahead and deep (the retina where the axis meets it).
    let beside: Vec<SurfacePoint> = steps(-300e-6, 0.0).map(|t| along_line(origin, n, t, 400e-6, sy)).collect();
    let deep: Vec<SurfacePoint> = steps(900e-6, 1000e-6).map(|t| along_line(origin, n, t, 0.0, sy)).collect();
    let mut seg = Segmentation { needle: ghost.clone(), retina: [direct.clone(), beside.clone(), deep.clone()].concat(), ..Default::default() };
    let ny = 200;
    seg.locate_visual_tip(ny);
    let before = seg.visual_tip.expect("visual tip");
    assert!((before - (origin + n * -600e-6)).norm() < 120e-6, "{before:?}");
    seg.extend_along_axis(&line, radius, tolerance, ny);
    assert_eq!(seg.needle.len(), ghost.len() + direct.len());
    assert_eq!(seg.retina.len(), beside.len() + deep.len());
    let tip = seg.visual_tip.expect("visual tip");
    assert!((tip - (origin - line.direction.cross(&Vector3::x()).normalize() * 50e-6)).norm() < 30e-6, "visual tip {:?}", tip * 1e6);
    // A tube seen directly down to the tip: the retina just past the unseen length but deep is
    // left alone.
    let shallow_origin = Vector3::new(1.5e-3, 1.5e-3, 600e-6);
    let cluster: Vec<SurfacePoint> = steps(-900e-6, 0.0).map(|t| SurfacePoint { vote: true, ..along_line(shallow_origin, n, t, 0.0, sy) }).collect();
    let retina: Vec<SurfacePoint> = steps(200e-6, 300e-6).map(|t| along_line(shallow_origin, n, t, 0.0, sy)).collect();
    assert!(retina.iter().all(|p| p.position.z > 2.0 * radius / 0.6));
    let mut seg = Segmentation { needle: cluster.clone(), retina: retina.clone(), ..Default::default() };
    seg.locate_visual_tip(ny);
    seg.extend_along_axis(&crate::geometry::Line3 { point: shallow_origin, direction: n }, radius, tolerance, ny);
    assert_eq!((seg.needle.len(), seg.retina.len()), (cluster.len(), retina.len()));
}
