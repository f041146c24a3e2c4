//! The pipeline on volumes it was not tuned to (`specs/randomized_volumes.toml`): what it refuses
//! there must mostly be what it would have got wrong.

use devices::oct::{RandomizedRanges, VolumeKind};
use perception::localize::{localize, LocalizeOptions};
use perception::Rejection;

/// The tip-end gate (`LocalizeOptions::max_tip_end_misfit_columns`) on the first 24 volumes of
/// the randomized set at full resolution: it is exercised (bevels turned sideways and bright
/// speckle at the tip end make misfits), at least three quarters of the fits it refuses had
/// placed the tip more than 10 µm from the truth, and more of them than of the fits it keeps.
/// (It is not a perfect classifier: on the whole set of 200 it also refuses 11 fits within
/// 10 µm for 55 beyond; BENCHMARKS.md.)
#[test]
fn the_tip_end_gate_refuses_mostly_fits_that_missed_the_tip() {
    let ranges = RandomizedRanges::builtin();
    let options = LocalizeOptions::default();
    let (mut refused, mut kept) = (Vec::new(), Vec::new());
    for index in 0..24 {
        let draw = ranges.draw(1, index, 1.0);
        if draw.kind != VolumeKind::Needle {
            continue;
        }
        let volume = draw.render().expect("randomized volume renders");
        let truth = volume.meta.ground_truth.clone().expect("the renderer's truth");
        let l = localize(&volume, &draw.needle, None, &options);
        let Some(fit) = l.tip_end.as_ref() else { continue };
        let error_um = (fit.pose.tip - truth.tip).norm() * 1e6;
        let rms_um = fit.rms * 1e6;
        match &l.result.rejected {
            Some(Rejection::TipEndMisfit { rms, limit }) => {
                assert!(rms > limit && (rms - fit.rms).abs() < 1e-12, "#{index}: {rms} over {limit}");
                refused.push((index, rms_um, error_um));
            }
            _ => kept.push((index, rms_um, error_um)),
        }
    }
    println!("refused (index, rms µm, tip error µm): {refused:.1?}\nkept: {kept:.1?}");
    assert!(refused.len() >= 3 && !kept.is_empty(), "the set exercises the gate: refused {refused:?}, kept {kept:?}");
    let share_off = |fits: &[(u64, f64, f64)]| fits.iter().filter(|f| f.2 > 10.0).count() as f64 / fits.len() as f64;
    let (refused_off, kept_off) = (share_off(&refused), share_off(&kept));
    println!("more than 10 µm off: {:.0} % of the refused fits, {:.0} % of the kept", 100.0 * refused_off, 100.0 * kept_off);
    assert!(refused_off >= 0.75 && refused_off > kept_off, "the gate refuses good fits: refused {refused:?}, kept {kept:?}");
}
