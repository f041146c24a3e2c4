//! A measurement (figures in BENCHMARKS.md): `perception::bend` on the shipped learned
//! detector's boxes of the 9 bent 41G thesis scenes under the retina, against the straight
//! prediction; the same fit on the simulator's own boxes is `tests/perception_bend.rs`.
//!
//! cargo run --release --example bend_from_detector

use anyhow::{Context, Result};
use nalgebra::Vector3;
use perception::deformed::{detect_deformed, DeformedOptions, RoiDetector};
use perception::detector::LearnedDetector;
use subretinal::accuracy::thesis_scene;

fn main() -> Result<()> {
    let detector = LearnedDetector::builtin().context("the shipped detector weights")?;
    let (mut straight, mut fitted, mut measured) = (Vec::new(), Vec::new(), 0);
    for seed in (0..12).filter(|seed| seed % 4 != 3) {
        let scene = thesis_scene(seed).with_context(|| format!("thesis scene {seed}"))?;
        let volume = scene.render().with_context(|| format!("rendering scene {seed}"))?;
        let result = match detect_deformed(&volume, &scene.model, &DeformedOptions::default(), RoiDetector::Learned(&detector)) {
            Ok(result) => result,
            Err(e) => {
                println!("scene {seed}: no detections: {e}");
                continue;
            }
        };
        let (prediction, truth) = scene.straight_prediction_and_truth()?;
        match scene.fit_bend(&volume, &result.detections) {
            Ok(bent) => {
                measured += usize::from(bent.bend != Vector3::zeros());
                straight.push((prediction.tip - truth).norm() * 1e6);
                fitted.push((bent.tip - truth).norm() * 1e6);
                println!("scene {seed}: straight {:.1} µm, with the detector's bend {:.1} µm", straight[straight.len() - 1], fitted[fitted.len() - 1]);
            }
            Err(e) => println!("scene {seed}: {e}"),
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    println!(
        "{} scenes fitted, {measured} with a significant bend: straight mean {:.1} µm, fitted mean {:.1} µm",
        fitted.len(),
        mean(&straight),
        mean(&fitted)
    );
    Ok(())
}
