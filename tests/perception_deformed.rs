//! Deformed needles under the retina (SPEC §5 step 8, thesis Ch. 6) on seeded simulated volumes
//! (`devices::oct::render`, speckle, noise and Eq. 4.1 distortion): the MSAC curve of Eq. 6.1
//! against the simulator's true (bent) centreline, and the ROI detectors' per-class AP / recall
//! and box IoU at the thesis's IoU threshold 0.55 (Tables 6.2 / 6.3):
//! - the classical rule on the 41G set it was first measured on;
//! - the shipped learned detector on a fixed part of the randomized test split (scenes by seed,
//!   never trained on), beside the classical rule on the same ROIs.
//!
//! `cargo test --release --test perception_deformed -- --nocapture`

use devices::oct::RandomizedRanges;
use perception::deformed::{DeformedOptions, RoiClass, RoiDetector};
use perception::detector::LearnedDetector;
use perception::stats;
use subretinal::accuracy::{deformed_markdown, randomized_scene, score_scenes, thesis_scene, DetectionTally, DetectorMetrics};

const THESIS_VOLUMES: u64 = 32;
/// The fixed test volumes the shipped weights are held to.
const TEST_VOLUMES: u64 = 24;

fn curve_median(tally: &DetectionTally, class: RoiClass) -> f64 {
    let e = tally.curve_err_um.get(&class).cloned().unwrap_or_default();
    assert!(e.len() >= 50, "too few {class:?} B-scans with a true needle: {}", e.len());
    stats::median(&e).unwrap_or(f64::NAN)
}

fn recall(m: &DetectorMetrics, class: RoiClass) -> f64 {
    m.class(class).recall
}

#[test]
fn classical_rule_on_the_41g_set_curve_and_roi_detection() {
    let opts = DeformedOptions::default();
    let mut tally = DetectionTally::default();
    for seed in 0..THESIS_VOLUMES {
        let scene = thesis_scene(seed).expect("scene");
        let volume = scene.render().expect("render");
        let truth = scene.truth().expect("truth");
        match perception::deformed::detect_deformed(&volume, &scene.model, &opts, RoiDetector::Classical) {
            Ok(result) => tally.add(&truth, &result, scene.scanner.voxel_size(), scene.model.radius_at(0.0)),
            Err(e) => {
                println!("volume {seed}: {e}");
                tally.failures += 1;
            }
        }
    }
    let m = tally.metrics("classical");
    println!("{}", deformed_markdown(std::slice::from_ref(&m)));
    let (above, under) = (curve_median(&tally, RoiClass::Nar), curve_median(&tally, RoiClass::Nur));
    println!("curve median vs true centreline: above {above:.1} µm, under (extrapolated) {under:.1} µm; confusion {:?}", m.confusion);
    // Minimums from the measured run (BENCHMARKS.md): curve median 11.9 µm above and 7.8 µm
    // under the retina; AP/recall NN 0.958/0.999, NAR 0.662/0.701 (mean IoU 0.861); NUR
    // classified 0.71 but AP at IoU 0.55 only 0.085 — the small bevel spots under the ILM.
    assert!(tally.failures <= 1, "{} volumes without a curve", tally.failures);
    assert!(above <= 20.0 && under <= 20.0, "curve medians {above:.1} / {under:.1} µm");
    assert!(m.ap(RoiClass::Nn) >= 0.85 && recall(&m, RoiClass::Nn) >= 0.95, "NN {:?}", m.classes[0]);
    assert!(m.ap(RoiClass::Nar) >= 0.5 && recall(&m, RoiClass::Nar) >= 0.6, "NAR {:?}", m.classes[1]);
    assert!(m.classes[1].mean_iou.unwrap_or(0.0) >= 0.6, "NAR mean IoU {:?}", m.classes[1].mean_iou);
    let nur_classified = m.confusion[2][2] as f64 / m.classes[2].rois as f64;
    assert!(nur_classified >= 0.4, "NUR classified {nur_classified:.3}");
}

#[test]
fn shipped_learned_detector_on_the_test_split() {
    let learned = LearnedDetector::builtin().expect("shipped weights load");
    let ranges = RandomizedRanges::builtin();
    let scenes = (0..TEST_VOLUMES).map(|seed| randomized_scene(seed, &ranges).map(|(s, _)| s));
    let detectors = [("learned", RoiDetector::Learned(&learned)), ("classical", RoiDetector::Classical)];
    let metrics = score_scenes(scenes, &detectors, &DeformedOptions::default(), &mut || {}).expect("scoring");
    println!("{TEST_VOLUMES} test volumes:\n{}", deformed_markdown(&metrics));
    let (learned, classical) = (&metrics[0], &metrics[1]);
    assert!(learned.rois >= 500, "only {} ROIs scored", learned.rois);
    // The shipped weights on these volumes (BENCHMARKS.md): AP NN 0.960, NAR 0.345, NUR 0.084,
    // needle present found 0.418 at IoU 0.55; classical 0.948, 0.170, 0.005, 0.358. The bounds
    // sit a little below the learned figures and require it to beat the rule on every class.
    for (class, floor) in [(RoiClass::Nn, 0.93), (RoiClass::Nar, 0.30), (RoiClass::Nur, 0.06)] {
        assert!(learned.ap(class) >= floor, "{class:?} AP {:.3} < {floor}", learned.ap(class));
        assert!(learned.ap(class) > classical.ap(class), "{class:?}: learned {:.3} not above classical {:.3}", learned.ap(class), classical.ap(class));
    }
    assert!(
        learned.needle_present_found >= 0.38 && learned.needle_present_found > classical.needle_present_found,
        "needle present found {:.4} (classical {:.4})",
        learned.needle_present_found,
        classical.needle_present_found
    );
}
