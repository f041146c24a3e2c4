//! The pipeline on volumes it was not tuned to (`specs/randomized_volumes.toml`): what it refuses
//! there must mostly be what it would have got wrong, and a refusal must not say that a needle
//! in view is absent.

use devices::oct::{RandomizedRanges, VolumeKind};
use perception::localize::{localize, Localization, LocalizeOptions};
use perception::volume::GroundTruth;
use perception::Rejection;
use std::sync::OnceLock;

/// One localized volume of the randomized set.
struct Localized {
    index: u64,
    kind: VolumeKind,
    truth: Option<GroundTruth>,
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
                Localized { index, kind: draw.kind, truth: volume.meta.ground_truth.clone(), localization }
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

/// A needle in view is never refused as absent, the retina alone always is: among the first 25
/// volumes are needles whose shaft leaves the top of the range (only its mirror ghost and the
/// bevel face show), which must be refused for what they are, and the set's first needle-free
/// volume (index 24).
#[test]
fn a_needle_in_view_is_never_refused_as_absent() {
    let mut above_range = 0;
    let mut needle_free = 0;
    for v in first_volumes() {
        let rejected = v.localization.result.rejected.as_ref();
        let in_view = v.kind == VolumeKind::Needle && v.truth.as_ref().is_some_and(|t| t.needle_visible);
        if in_view {
            assert!(rejected != Some(&Rejection::NeedleAbsent), "#{}: a needle in view refused as absent", v.index);
            above_range += usize::from(matches!(rejected, Some(Rejection::NeedleAboveRange { .. })));
        } else if v.kind == VolumeKind::NeedleFree {
            assert_eq!(rejected, Some(&Rejection::NeedleAbsent), "#{}: the retina alone", v.index);
            needle_free += 1;
        }
    }
    println!("{above_range} needles refused as above the range, {needle_free} needle-free volumes refused as absent");
    assert!(above_range >= 1 && needle_free >= 1, "the set exercises both: {above_range} above the range, {needle_free} needle-free");
}
