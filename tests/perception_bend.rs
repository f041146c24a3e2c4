//! A flexible needle's bend under the retina from per-B-scan boxes (`perception::bend`, thesis
//! Ch. 6) against the simulator's bent needle (`devices::oct::bent_tip`): the 41G scenes of the
//! classical detector's set, bent 150–600 m⁻¹ 60–220 µm under the ILM, with the Eq. 4.1
//! distortion of the simulated OCT.
//!
//! With the simulator's own boxes (its bent centreline and bevel, `DeformedScene::truth`: code
//! independent of the estimator's CAD needle) the bend fit must recover the bent tip. The same
//! fit on the shipped learned detector's boxes is a measurement, the example
//! `bend_from_detector`.
//!
//! `cargo test --release --test perception_bend -- --nocapture`

use perception::deformed::{Detection, Roi};
use perception::{Distortion, Volume, VolumeMeta};
use subretinal::accuracy::{thesis_scene, DeformedScene};

/// An empty volume with the scene's geometry and distortion: all the fit reads of a volume.
fn geometry_only(scene: &DeformedScene) -> Volume {
    let dims = scene.scanner.dims;
    let range = devices::oct::SCAN_RANGE_3MM;
    let meta = VolumeMeta { distortion: Some(Distortion::THESIS), scan_range: range, acquired_at: 0.0, acquisition_time: 0.0, ground_truth: None };
    Volume::zeros(dims, [range[0] / dims[0] as f64, range[1] / dims[1] as f64, range[2] / dims[2] as f64], meta)
}

fn under_retina_scenes() -> Vec<DeformedScene> {
    (0..12).filter(|seed| seed % 4 != 3).map(|seed| thesis_scene(seed).expect("scene")).collect()
}

#[test]
fn the_simulators_own_boxes_give_the_bent_tip() {
    let mut fitted = 0;
    for scene in under_retina_scenes() {
        let volume = geometry_only(&scene);
        let detections: Vec<Detection> = scene
            .truth()
            .expect("truth")
            .iter()
            .enumerate()
            .filter_map(|(bscan, t)| Some(Detection { roi: Roi { bscan, x0: 0, z0: 0, w: 0, h: 0 }, class: t.class, score: 1.0, bbox: Some(t.bbox?) }))
            .collect();
        let (prediction, truth) = scene.straight_prediction_and_truth().expect("prediction");
        let bent = scene.fit_bend(&volume, &detections).unwrap_or_else(|e| panic!("scene {}: {e}", scene.seed));
        let straight_error = (prediction.tip - truth).norm();
        let error = (bent.tip - truth).norm();
        println!(
            "scene {}: bend {:.1} µm over {:.0} µm in tissue, straight prediction off by {:.1} µm, fitted {:.2} µm ({} boxes under, significance {:.0})",
            scene.seed,
            (truth - prediction.tip).norm() * 1e6,
            bent.length_in_tissue * 1e6,
            straight_error * 1e6,
            error * 1e6,
            bent.boxes_under,
            bent.significance
        );
        if bent.boxes_under >= 2 {
            fitted += 1;
            assert!(
                error < 1.5e-6 + 0.05 * straight_error,
                "scene {}: bent tip off by {:.2} µm (straight {:.2} µm)",
                scene.seed,
                error * 1e6,
                straight_error * 1e6
            );
        } else {
            // One box under the retina is no evidence of a bend: the prediction stands.
            assert_eq!(bent.tip, prediction.tip, "scene {}", scene.seed);
        }
    }
    assert!(fitted >= 6, "only {fitted} scenes with two boxes under the retina");
}
