//! Perception accuracy on volumes of the product's OCT simulator (SPEC §5,
//! §12): the thesis's Table 3.1 (tip above the retina by LM SR-ICP, grid SR-ICP, plain
//! 6-DOF ICP and the visual tip), Table 5.1 (needle calibration vs truth), the tip/depth under the
//! retina by Eq. 5.7, the error-vs-noise curve (Fig. 4.11) and the rejection of unusable volumes.
//! The sweeps live in `subretinal::accuracy` (also `subretinal bench perception`); this file
//! asserts on them.
//!
//! Every volume is seeded; every figure printed here is reproducible with
//! `cargo test --release --test perception_accuracy -- --nocapture`. The SPEC §12 goals are
//! asserted where they hold; where one does not, the gap is printed (and listed in the report),
//! never hidden by a weaker bound. The extended sweep is `#[ignore]`d.

use perception::NeedleModel;
use subretinal::accuracy::{
    above_cases, accuracy_report, cannula_under_retina, noise_curve, noise_markdown, noise_svgs, short_cannula, summary, table_3_1, table_3_1_markdown,
    unusable_volume_rejections, AccuracyConfig, BENCH_BUILTIN, BENCH_SHORT, HALF,
};

/// `PERCEPTION_ACCURACY_DIMS=full` renders the sweep at full resolution (512 × 128 × 1024; for
/// the `#[ignore]`d extended run — the default suite stays within its time budget at half).
fn dims() -> [usize; 3] {
    match std::env::var("PERCEPTION_ACCURACY_DIMS").as_deref() {
        Ok("full") => subretinal::accuracy::FULL,
        _ => HALF,
    }
}

fn out_dir() -> std::path::PathBuf {
    let d = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target").join("perception_accuracy");
    let _ = std::fs::create_dir_all(&d);
    d
}

/// Tip above the retina (Table 3.1) over 32 full-resolution volumes, 8 per needle (the thesis's
/// and SPEC §3's 512 × 128 × 1024), with the SPEC §12 goals asserted for the needles the pipeline
/// localizes above the retina. The 60-volume table is `subretinal bench perception`'s. (At the runs' half resolution the 30G/41G means are 3.2/4.2 µm: printed by
/// `subretinal bench perception --resolution half`.)
#[test]
fn table_3_1_tip_above_the_retina() {
    let t = table_3_1(&above_cases(32), subretinal::accuracy::FULL, &mut || {}).unwrap();
    println!("{}", table_3_1_markdown(&t));
    for n in &t.notes {
        println!("  {n}");
    }
    // Asserted: what holds (see the report for the gaps). 30G and 41G: every volume localized,
    // tip and depth mean ≤ 3 µm and max ≤ 10 µm; the roll within 10° (the bevel).
    for name in ["30g", "41g"] {
        let e = t.needle(name).unwrap();
        let (tt, d, r) = (summary(&e.tip), summary(&e.depth), summary(&e.roll_deg));
        assert!(tt.n >= 8, "{name}: {} volumes", tt.n);
        assert!(e.goal_met(), "{name}: rejected {}, tip mean {:.2} max {:.2}, depth mean {:.2} max {:.2} µm", e.rejected, tt.ae, tt.me, d.ae, d.me);
        assert_eq!(r.n, tt.n, "{name}: every estimate carries a roll");
        assert!(r.me <= 10.0, "{name}: max roll error {:.2}°", r.me);
    }
    // SR-ICP beats the visual tip by far (the reason it exists).
    assert!(summary(&t.default.tip).ae * 3.0 < summary(&t.visual.tip).ae);
}

/// Table 5.1 and Eq. 5.7 for both microcannulas: the built-in one (3 mm thin part) on the
/// 6 × 6 × 2 mm, 10° bench of [`BENCH_BUILTIN`] (its body cannot be in a 4 mm field with the
/// tip), the 1.5 mm variant in the thesis's 4 × 4 × 2 mm field. Asserted: the calibration made,
/// d1 and d2 within 10 µm and l within 15 µm of the truth; every volume under the retina
/// localized, tip and depth mean ≤ 3 / max ≤ 10 µm; no tip in the tissue without the calibration.
#[test]
fn microcannula_calibration_and_depth_under_the_retina() {
    for (model, label, bench) in [
        (NeedleModel::builtin("microcannula").unwrap(), "built-in microcannula (3 mm thin part)", &BENCH_BUILTIN),
        (short_cannula().unwrap(), "microcannula with 1.5 mm thin part", &BENCH_SHORT),
    ] {
        let u = cannula_under_retina(&model, label, bench).unwrap();
        println!("{}", u.text);
        // Without the calibration the tip in tissue is declined, never guessed.
        assert!(u.undetermined_without_calibration, "{label}: a tip in the tissue was estimated without a calibration");
        let t51 = u.table_5_1.unwrap_or_else(|| panic!("{label}: calibration failed"));
        assert!((t51.d1.1 - t51.d1.0).abs() <= 10.0, "{label}: d1 {:.1} µm", t51.d1.1);
        assert!((t51.d2.1 - t51.d2.0).abs() <= 10.0, "{label}: d2 {:.1} µm", t51.d2.1);
        assert!((t51.l.1 - t51.l.0).abs() <= 15.0, "{label}: l {:.1} µm", t51.l.1);
        let (t, d) = (summary(&u.errors.tip), summary(&u.errors.depth));
        assert_eq!(u.errors.rejected, 0, "{label}: volumes under the retina declined");
        assert!(t.ae <= 3.0 && t.me <= 10.0, "{label}: tip mean {:.2} max {:.2} µm", t.ae, t.me);
        assert!(d.ae <= 3.0 && d.me <= 10.0, "{label}: depth mean {:.2} max {:.2} µm", d.ae, d.me);
    }
}

/// Fig. 4.11 style. Asserted: every volume is localized within the goal up to σ 24 (where the
/// thesis's needle-tip method is still stable); no accepted estimate at any σ is off by more
/// than 10 µm (a volume too noisy to support one is refused, not guessed); σ 40 is refused.
#[test]
fn noise_robustness_curve() {
    let curve = noise_curve(3, dims(), &mut || {}).unwrap();
    println!("{}", noise_markdown(&curve));
    for (name, svg) in noise_svgs(&curve) {
        let path = out_dir().join(name);
        if std::fs::write(&path, svg).is_ok() {
            println!("noise curve: {}", path.display());
        }
    }
    for c in curve.gated.iter().filter(|c| c.0 <= 24.0) {
        assert_eq!(c.3, c.4, "σ {}: rejected volumes", c.0);
    }
    for c in curve.gated.iter().filter(|c| c.3 > 0) {
        assert!(c.2 <= 10.0, "σ {}: an accepted tip {:.2} µm off", c.0, c.2);
    }
    let last = curve.gated.last().unwrap();
    assert_eq!(last.3, 0, "σ 40 must be rejected");
}

#[test]
fn unusable_volumes_are_rejected() {
    for (name, expected, got, empty) in unusable_volume_rejections(dims()).unwrap() {
        println!("{name}: {got:?}");
        assert_eq!(got, Some(expected), "{name}");
        assert!(empty, "{name}: a rejected volume must carry no estimate and confidence 0");
    }
}

/// A noise burst on some B-scans (SPEC §9 `oct.noise` on part of a volume) never yields a
/// confident wrong answer: on the needle's B-scans, at the tip or just ahead of it the volume is
/// refused (TooNoisy); ahead of the tip with a clean gap, or too weak to matter, the estimate
/// stays within the goal. Before the per-B-scan gate a σ 60 burst on two B-scans behind the tip
/// put a 30G tip 801 µm off with confidence 0.76.
#[test]
fn partial_noise_bursts_are_refused_or_harmless() {
    use devices::oct::OctFault;
    use perception::{localize, LocalizeOptions, Rejection};
    use subretinal::accuracy::{is_cannula, model_of, vertical_depth, Case, Scene};
    let (mut accepted, mut refused) = (0, 0);
    for c in above_cases(12).into_iter().filter(|c| !is_cannula(c.needle)).take(4) {
        let scene = Scene::new(&c, HALF).unwrap();
        let tip = scene.tip_o(&c);
        let tip_b = (tip.y / scene.scanner.voxel_size()[1]) as usize;
        let model = model_of(c.needle).unwrap();
        for (first, count, sigma) in [(45, 2, 60.0), (tip_b + 4, 6, 100.0), (tip_b.saturating_sub(1), 3, 80.0), (0, 4, 80.0), (60, 4, 80.0), (45, 2, 20.0)] {
            let case = Case { fault: OctFault::NoiseBurst { sigma, first_bscan: first, bscan_count: count }, ..c.clone() };
            let v = scene.render_at(&case, &tip, true).unwrap();
            let gt = v.meta.ground_truth.clone().unwrap();
            let r = localize(&v, &model, None, &LocalizeOptions::default()).result;
            match (r.tip, r.depth, &r.rejected) {
                (Some(t), Some(d), None) => {
                    let (te, de) = ((t - gt.tip).norm() * 1e6, (d - vertical_depth(&gt)).abs() * 1e6);
                    println!("{} burst B-scans {first}+{count} σ {sigma}: tip {te:.1} µm, depth {de:.1} µm off, confidence {:.2}", c.needle, r.confidence);
                    assert!(te <= 10.0 && de <= 10.0, "{}: burst {first}+{count} σ {sigma}: a confident wrong answer ({te:.1} µm)", c.needle);
                    accepted += 1;
                }
                (_, _, reason) => {
                    println!("{} burst B-scans {first}+{count} σ {sigma}: refused {reason:?}", c.needle);
                    assert!(reason.is_some());
                    refused += 1;
                }
            }
            // A strong burst on the needle's B-scans behind the tip is refused for its noise.
            if first == 45 && sigma >= 60.0 {
                assert_eq!(r.rejected, Some(Rejection::TooNoisy), "{}: burst on the needle", c.needle);
            }
        }
    }
    println!("partial bursts: {accepted} accepted within the goal, {refused} refused");
    assert!(accepted >= 8, "bursts ahead of the tip or weak ones should not cost the estimate");
}

/// Extended sweep: 150 volumes, noise curve over 9 volumes per σ. For full resolution:
/// `PERCEPTION_ACCURACY_DIMS=full cargo test --release --test perception_accuracy -- --ignored --nocapture`
/// (`subretinal bench perception` writes the same as a report).
#[test]
#[ignore]
fn extended_sweep() {
    let r = accuracy_report(AccuracyConfig { dims: dims(), volumes: 150, noise_volumes: 9 }, &mut || {}).unwrap();
    println!("{}", r.markdown());
}
