//! The per-stage timing median and `localize` under stronger noise.

use super::*;

#[test]
fn stage_median_is_taken_per_stage() {
    let run = |q: f64, t: f64| StageTimings { quality_ms: q, total_ms: t, ..StageTimings::default() };
    let m = StageTimings::median_of(&[run(3.0, 10.0), run(1.0, 30.0), run(2.0, 20.0)]);
    assert_eq!((m.quality_ms, m.total_ms), (2.0, 20.0));
    assert_eq!(StageTimings::median_of(&[]), StageTimings::default());
}

use crate::synthetic::Scene;

/// Accuracy holds under stronger additive noise (below the TooNoisy gate).
#[test]
fn accuracy_under_noise() {
    let model = NeedleModel::builtin("30g").unwrap();
    for sigma in [12.0, 16.0] {
        let scene = Scene { noise_sigma: sigma, ..Scene::needle_above_retina([512, 96, 512], 23) };
        let (volume, truth) = scene.render();
        let truth = truth.unwrap();
        let r = localize(&volume, &model, None, &LocalizeOptions::default()).result;
        assert!(r.rejected.is_none(), "σ {sigma}: {:?}", r.rejected);
        let tip_err = (r.tip.unwrap() - truth.tip).norm();
        let depth_err = (r.depth.unwrap() - truth.depth).abs();
        println!("noise σ {sigma}: tip error {:.1} µm, depth error {:.1} µm", tip_err * 1e6, depth_err * 1e6);
        assert!(tip_err < 10e-6 && depth_err < 10e-6);
    }
}
