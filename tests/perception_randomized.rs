//! The pipeline on volumes it was not tuned to (`specs/randomized_volumes.toml`): what it refuses
//! there must mostly be what it would have got wrong, and a refusal must not say that a needle
//! in view is absent.

use devices::oct::{RandomizedRanges, VolumeKind};
use perception::localize::{localize, Localization, LocalizeOptions};
use perception::volume::GroundTruth;
use perception::{NeedleModel, Rejection};
use std::sync::OnceLock;

/// One localized volume of the randomized set.
struct Localized {
    index: u64,
    kind: VolumeKind,
    truth: Option<GroundTruth>,
    needle: NeedleModel,
    localization: Localization,
}

/// The first 25 volumes of the randomized set (seed 1, full resolution) with the default
/// options, rendered and localized once for the tests of this file.
fn first_volumes() -> &'static [Localized] {
    static VOLUMES: OnceLock<Vec<Localized>> = OnceLock::new();
    VOLUMES.get_or_init(|| {
        let ranges = RandomizedRanges::builtin();
        let options = LocalizeOptions::default();
        (0..25)
            .map(|index| {
                let draw = ranges.draw(1, index, 1.0);
                let volume = draw.render().expect("randomized volume renders");
                let localization = localize(&volume, &draw.needle, None, &options);
                Localized { index, kind: draw.kind, truth: volume.meta.ground_truth.clone(), needle: draw.needle.clone(), localization }
            })
            .collect()
    })
}

/// The tip-end fit and its gate (`LocalizeOptions::max_tip_end_misfit_columns`) on the needle
/// volumes among the first 24, whose bevels turn every way: most fits the gate keeps place the
/// tip within 10 µm of the truth, every fit it refuses had placed it farther, and a larger share
/// of the refused fits than of the kept ones is that far off. (The whole set of 200 is in
/// BENCHMARKS.md.)
#[test]
fn the_tip_end_fit_mostly_places_the_tip_and_its_gate_refuses_misses() {
    let (mut refused, mut kept) = (Vec::new(), Vec::new());
    for v in first_volumes().iter().filter(|v| v.index < 24 && v.kind == VolumeKind::Needle) {
        let truth = v.truth.as_ref().expect("the renderer's truth");
        let Some(fit) = v.localization.tip_end.as_ref() else { continue };
        let error_um = (fit.pose.tip - truth.tip).norm() * 1e6;
        let rms_um = fit.rms * 1e6;
        match &v.localization.result.rejected {
            Some(Rejection::TipEndMisfit { rms, limit }) => {
                assert!(rms > limit && (rms - fit.rms).abs() < 1e-12, "#{}: {rms} over {limit}", v.index);
                refused.push((v.index, rms_um, error_um));
            }
            _ => kept.push((v.index, rms_um, error_um)),
        }
    }
    println!("refused (index, rms µm, tip error µm): {refused:.1?}\nkept: {kept:.1?}");
    assert!(!refused.is_empty() && !kept.is_empty(), "the set exercises the gate: refused {refused:?}, kept {kept:?}");
    let share_off = |fits: &[(u64, f64, f64)]| fits.iter().filter(|f| f.2 > 10.0).count() as f64 / fits.len() as f64;
    let (refused_off, kept_off) = (share_off(&refused), share_off(&kept));
    println!("more than 10 µm off: {:.0} % of the refused fits, {:.0} % of the kept", 100.0 * refused_off, 100.0 * kept_off);
    assert!(kept_off <= 0.5, "most kept fits miss the tip: {kept:?}");
    assert!(refused_off == 1.0 && refused_off > kept_off, "the gate refuses good fits: refused {refused:?}, kept {kept:?}");
}

/// Whether the true needle's mantle behind its bevel is above the top of the imaging range: the
/// range shows the bevel face alone, the shaft only as its mirror ghost.
fn only_bevel_face_in_range(truth: &GroundTruth, needle: &NeedleModel) -> bool {
    let r = needle.tip_diameter() / 2.0;
    let behind_bevel = truth.tip - truth.axis * (needle.bevel_length() + r);
    let top_of_tube = behind_bevel.z - r / (1.0 - truth.axis.z * truth.axis.z).sqrt();
    top_of_tube < 0.0
}

/// A needle in view is never refused as absent, the retina alone always is; a needle of which
/// the range shows the bevel face alone (its shaft only as its mirror ghost) is localized from the
/// ghost mirrored back and the bevel face, mostly within 10 µm. Among the first 25 volumes are such needles and the set's first
/// needle-free volume (index 24).
#[test]
fn a_needle_in_view_is_never_refused_as_absent() {
    let mut above_range = Vec::new();
    let mut needle_free = 0;
    for v in first_volumes() {
        let rejected = v.localization.result.rejected.as_ref();
        let truth = v.truth.as_ref().filter(|t| v.kind == VolumeKind::Needle && t.needle_visible);
        if let Some(truth) = truth {
            assert!(rejected != Some(&Rejection::NeedleAbsent), "#{}: a needle in view refused as absent", v.index);
            if only_bevel_face_in_range(truth, &v.needle) {
                let error_um = v.localization.result.tip.map(|t| (t - truth.tip).norm() * 1e6);
                above_range.push((v.index, rejected.cloned(), error_um));
            }
        } else if v.kind == VolumeKind::NeedleFree {
            assert_eq!(rejected, Some(&Rejection::NeedleAbsent), "#{}: the retina alone", v.index);
            needle_free += 1;
        }
    }
    println!("bevel face alone in range (index, rejection, tip error µm): {above_range:.1?}; {needle_free} needle-free volumes refused as absent");
    assert!(above_range.len() >= 4 && needle_free >= 1, "the set exercises both: {above_range:?} above the range, {needle_free} needle-free");
    let localized: Vec<f64> = above_range.iter().filter_map(|a| a.2).collect();
    let within_10 = localized.iter().filter(|e| **e <= 10.0).count();
    assert!(4 * localized.len() >= 3 * above_range.len(), "most needles above the range are localized: {above_range:?}");
    assert!(2 * within_10 > localized.len(), "most of them within 10 µm: {above_range:?}");
}

/// A needle whose tip is in the retina is never reported above it. Split from the retina, the
/// needle's part above the ILM would give a pose whose tip lies where that part ends, hundreds
/// of µm from the tip in the tissue, and on four of these eighteen volumes (the in-tissue set,
/// seed 1, #24–#41) the downstream checks would pass it. A needle that enters the retina
/// continues from the ILM through every height, and the split holds only for one that stays
/// clear of it: each of them is refused, or (its in-tissue part seen) placed within the thesis's
/// 16.5 µm.
#[test]
fn a_needle_in_the_tissue_is_not_reported_above_it() {
    let ranges = RandomizedRanges::builtin();
    let options = LocalizeOptions::default();
    let mut refused = 0;
    for index in 24..42 {
        let draw = ranges.draw(1, index, 1.0).in_tissue();
        if draw.kind != VolumeKind::Needle {
            continue;
        }
        let volume = draw.render().expect("randomized volume renders");
        let truth = volume.meta.ground_truth.clone().expect("the renderer's truth");
        let l = localize(&volume, &draw.needle, None, &options);
        match l.result.tip {
            Some(tip) => {
                let error_um = (tip - truth.tip).norm() * 1e6;
                assert!(error_um <= 16.5, "#{index}: a tip {error_um:.1} µm off, {:.0} µm deep", truth.depth * 1e6);
            }
            None => refused += 1,
        }
    }
    assert!(refused >= 10, "the set holds needles in the tissue: {refused} refused");
}
