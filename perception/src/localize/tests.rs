//! `localize` end to end on synthetic volumes: accuracy above the retina, determinism, the
//! rejections, a straight needle in the tissue.

use super::*;
use crate::shape::NeedlePose;
use crate::synthetic::{Background, Scene};

fn model() -> NeedleModel {
    NeedleModel::builtin("30g").unwrap()
}

#[test]
fn end_to_end_tip_and_depth_above_retina() {
    let mut errs = Vec::new();
    for seed in [1u64, 2, 3] {
        let scene = Scene::needle_above_retina([512, 96, 512], seed);
        let (volume, truth) = scene.render();
        let truth = truth.unwrap();
        let l = localize(&volume, &model(), None, &LocalizeOptions::default());
        let r = &l.result;
        assert!(r.rejected.is_none(), "{:?}", r.rejected);
        let tip_err = (r.tip.unwrap() - truth.tip).norm();
        let depth_err = (r.depth.unwrap() - truth.depth).abs();
        let rpe_err = (r.rpe_margin.unwrap() - truth.rpe_margin).abs();
        let angle = r.axis.unwrap().dot(&truth.axis).clamp(-1.0, 1.0).acos().to_degrees();
        println!(
            "seed {seed}: tip {:.1} µm, depth {:.1} µm, rpe {:.1} µm, axis {:.3}°, conf {:.2}, {:?}",
            tip_err * 1e6,
            depth_err * 1e6,
            rpe_err * 1e6,
            angle,
            r.confidence,
            l.timings
        );
        assert!(tip_err < 10e-6 && depth_err < 10e-6 && rpe_err < 10e-6 && angle < 0.5);
        assert!(r.confidence > 0.3);
        errs.push(tip_err);
    }
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    assert!(mean < 5e-6, "mean tip error {} µm", mean * 1e6);
}

#[test]
fn deterministic() {
    let scene = Scene::needle_above_retina([512, 48, 512], 4);
    let (volume, _) = scene.render();
    let a = localize(&volume, &model(), None, &LocalizeOptions::default()).result;
    let b = localize(&volume, &model(), None, &LocalizeOptions::default()).result;
    assert_eq!(a, b);
}

#[test]
fn rejections() {
    let base = Scene::needle_above_retina([512, 32, 512], 9);
    let opts = LocalizeOptions::default();
    let blank = Scene { background: Background::Empty, needle: None, ..base.clone() }.render().0;
    assert_eq!(localize(&blank, &model(), None, &opts).result.rejected, Some(Rejection::Blank));
    let mut saturated = base.render().0;
    saturated.data.iter_mut().for_each(|v| *v = 255);
    assert_eq!(localize(&saturated, &model(), None, &opts).result.rejected, Some(Rejection::Saturated));
    // The threshold follows the noise up, so the gate refuses only well past the thesis's σ 24.
    let noisy = Scene { noise_sigma: 60.0, ..base.clone() }.render().0;
    assert_eq!(localize(&noisy, &model(), None, &opts).result.rejected, Some(Rejection::TooNoisy));
    let absent = Scene { needle: None, ..base.clone() }.render().0;
    let l = localize(&absent, &model(), None, &opts);
    assert_eq!(l.result.rejected, Some(Rejection::NeedleAbsent));
    assert_eq!(l.result.confidence, 0.0);
    assert!(l.result.tip.is_none() && l.result.depth.is_none());
    let mut truncated = base.render().0;
    truncated.data.truncate(100);
    assert!(matches!(localize(&truncated, &model(), None, &opts).result.rejected, Some(Rejection::MalformedVolume { .. })));
}

#[test]
fn straight_needle_in_tissue_is_undetermined() {
    let mut scene = Scene::needle_above_retina([512, 96, 512], 12);
    let (m, pose) = scene.needle.clone().unwrap();
    let ilm = scene.ilm_z(pose.tip.x, pose.tip.y).unwrap();
    scene.needle = Some((m, NeedlePose { tip: Vector3::new(pose.tip.x, pose.tip.y, ilm + 100e-6), ..pose }));
    let (volume, _) = scene.render();
    let l = localize(&volume, &model(), None, &LocalizeOptions::default());
    assert_eq!(l.result.rejected, Some(Rejection::TipUndetermined), "{:?}", l.result);
    assert!(l.result.tip.is_none() && l.result.depth.is_none() && l.result.confidence == 0.0);
}

/// The scene's needle with its tip `height` (m) above the ILM under it (negative: in the tissue).
fn needle_at_height(seed: u64, height: f64) -> (Volume, crate::volume::GroundTruth) {
    let mut scene = Scene::needle_above_retina([512, 96, 512], seed);
    let (m, pose) = scene.needle.clone().unwrap();
    let ilm = scene.ilm_z(pose.tip.x, pose.tip.y).unwrap();
    scene.needle = Some((m, NeedlePose { tip: Vector3::new(pose.tip.x, pose.tip.y, ilm - height), ..pose }));
    let (volume, truth) = scene.render();
    (volume, truth.unwrap())
}

/// A needle a few tens of µm above the ILM comes within the clustering tolerance of the retina
/// and its cluster joins the retina's; split again, it is localized, not declined as in the
/// tissue, while a needle touching the ILM or in the tissue still is.
#[test]
fn a_needle_just_above_the_ilm_is_localized_and_one_touching_it_is_not() {
    let seg_opts = SegmentationOptions::for_needle(model().diameter, model().tip_diameter());
    for (seed, height) in [(21u64, 32e-6), (22, 34e-6), (23, 36e-6)] {
        let (volume, truth) = needle_at_height(seed, height);
        let stats: Vec<_> = (0..volume.dims[1]).map(|y| crate::segmentation::bscan_stats(volume.bscan(y), volume.dims[2], &seg_opts)).collect();
        assert!(crate::segmentation::segment(&volume, &stats, &seg_opts).merged_with_retina, "{} µm above: the clusters stayed apart", height * 1e6);
        let l = localize(&volume, &model(), None, &LocalizeOptions::default());
        let r = &l.result;
        assert!(r.rejected.is_none(), "{} µm above: {:?}", height * 1e6, r.rejected);
        let tip_err = (r.tip.unwrap() - truth.tip).norm();
        let depth_err = (r.depth.unwrap() - truth.depth).abs();
        println!("{} µm above: tip {:.1} µm, depth {:.1} µm off", height * 1e6, tip_err * 1e6, depth_err * 1e6);
        assert!(tip_err < 10e-6 && depth_err < 10e-6, "{} µm above: tip {:.1} µm, depth {:.1} µm off", height * 1e6, tip_err * 1e6, depth_err * 1e6);
    }
    for (seed, height) in [(24u64, 0.0), (25, -20e-6), (26, -60e-6)] {
        let (volume, _) = needle_at_height(seed, height);
        let l = localize(&volume, &model(), None, &LocalizeOptions::default());
        assert_eq!(l.result.rejected, Some(Rejection::TipUndetermined), "{} µm above: {:?}", height * 1e6, l.result);
    }
}
