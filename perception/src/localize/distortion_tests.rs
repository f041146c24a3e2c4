//! `localize` on a volume that carries the galvanometer distortion (Eq. 4.1).

use super::*;
use crate::synthetic::Scene;
use crate::volume::Distortion;

/// A volume rendered through the galvanometer distortion (Eq. 4.1) and carrying it in its
/// metadata is localized in true coordinates; ignoring the distortion costs tens of µm.
#[test]
fn distorted_volume_is_corrected() {
    let scene = Scene { distortion: Some(Distortion::THESIS), ..Scene::needle_above_retina([512, 96, 512], 17) };
    let (volume, truth) = scene.render();
    let truth = truth.unwrap();
    let model = NeedleModel::builtin("30g").unwrap();
    let l = localize(&volume, &model, None, &LocalizeOptions::default());
    let r = &l.result;
    assert!(r.rejected.is_none(), "{:?}", r.rejected);
    let tip_err = (r.tip.unwrap() - truth.tip).norm();
    let depth_err = (r.depth.unwrap() - truth.depth).abs();
    let mut raw = volume.clone();
    raw.meta.distortion = None;
    let uncorrected = localize(&raw, &model, None, &LocalizeOptions::default()).result;
    let raw_err = uncorrected.tip.map(|t| (t - truth.tip).norm()).unwrap_or(f64::INFINITY);
    println!("distorted: tip error {:.1} µm (uncorrected {:.1} µm), depth error {:.1} µm", tip_err * 1e6, raw_err * 1e6, depth_err * 1e6);
    assert!(tip_err < 10e-6 && depth_err < 10e-6);
    assert!(raw_err > tip_err);
}
