//! A smoke training of the learned ROI detector (thesis §6.3.2) on simulator crops: a few
//! epochs over a few hundred labelled crops must lower the loss and tell needle from no needle
//! in held-out crops (test-split scenes) better than any answer that ignores the crop. The full training is
//! `subretinal train-detector`; the shipped weights are held to their AP in
//! `tests/perception_deformed.rs`.

use devices::oct::RandomizedRanges;
use perception::deformed::{DeformedOptions, RoiClass};
use perception::detector::train::{train, TrainOptions, TrainingSample};
use perception::geometry::SplitMix64;
use subretinal::accuracy::{randomized_scene, training_samples, CropPlan, TRAINING_SEED_BASE};

fn crops(seeds: impl Iterator<Item = u64>, rng: &mut SplitMix64) -> Vec<TrainingSample> {
    let ranges = RandomizedRanges::builtin();
    let opts = DeformedOptions::default();
    let mut out = Vec::new();
    for seed in seeds {
        let (scene, _) = randomized_scene(seed, &ranges).expect("scene");
        let volume = scene.render().expect("render");
        let truth = scene.truth().expect("truth");
        out.extend(training_samples(&scene, &volume, &truth, CropPlan::default(), &opts, rng).expect("crops"));
    }
    out
}

#[test]
fn smoke_training_lowers_the_loss_and_beats_chance() {
    let mut rng = SplitMix64::new(11);
    let training = crops(TRAINING_SEED_BASE + 900..TRAINING_SEED_BASE + 920, &mut rng);
    let held_out = crops(500..506, &mut rng);
    assert!(training.len() >= 300 && held_out.len() >= 80, "{} training, {} held-out crops", training.len(), held_out.len());
    let options = TrainOptions { epochs: 6, seed: 3, ..TrainOptions::default() };
    let run = train(&training, &options, None, &mut |_| {}).expect("training");
    let (first, last) = (run.losses[0], run.losses[run.losses.len() - 1]);
    println!("loss per epoch: {:?}", run.losses.iter().map(|l| l.class_loss + l.box_loss).collect::<Vec<_>>());
    assert!(last.class_loss + last.box_loss < 0.8 * (first.class_loss + first.box_loss), "loss {first:?} → {last:?}");

    let verdicts = run.detector.detect(&held_out.iter().map(|s| s.crop.clone()).collect::<Vec<_>>()).expect("inference");
    let has_needle = |c: RoiClass| c != RoiClass::Nn;
    // Balanced accuracy: the mean of the needle and the no-needle recall. Any answer that
    // ignores the crop (always one class, or a coin of any bias) scores 0.5 on it.
    let recall = |needle: bool| {
        let of_kind: Vec<_> = held_out.iter().zip(&verdicts).filter(|(s, _)| has_needle(s.class) == needle).collect();
        of_kind.iter().filter(|(_, v)| has_needle(v.class) == needle).count() as f64 / of_kind.len().max(1) as f64
    };
    let (needle_recall, empty_recall) = (recall(true), recall(false));
    let balanced = 0.5 * (needle_recall + empty_recall);
    println!("held-out needle / no needle: recall {needle_recall:.3} / {empty_recall:.3}, balanced accuracy {balanced:.3} (chance 0.5)");
    assert!(balanced > 0.55, "balanced accuracy {balanced:.3}: needle recall {needle_recall:.3}, no-needle recall {empty_recall:.3}");
}

/// Training is a pure function of the crops and the options: the same seed gives the same
/// weights (bit for bit), so `train-detector --seed 1` reproduces the shipped ones.
#[test]
fn training_is_reproducible_from_its_seed() {
    let mut rng = SplitMix64::new(12);
    let samples = crops(TRAINING_SEED_BASE + 950..TRAINING_SEED_BASE + 953, &mut rng);
    let options = TrainOptions { epochs: 1, seed: 8, ..TrainOptions::default() };
    let dir = std::env::temp_dir().join(format!("subretinal-detector-repro-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let weights: Vec<Vec<u8>> = (0..2)
        .map(|k| {
            let path = dir.join(format!("run{k}.safetensors"));
            train(&samples, &options, None, &mut |_| {}).expect("training").save(&path).expect("save");
            std::fs::read(&path).expect("read back")
        })
        .collect();
    let other = train(&samples, &TrainOptions { seed: 9, ..options.clone() }, None, &mut |_| {}).expect("training");
    let other_path = dir.join("other.safetensors");
    other.save(&other_path).expect("save");
    let other_weights = std::fs::read(&other_path).expect("read back");
    let _ = std::fs::remove_dir_all(&dir);
    assert!(weights[0] == weights[1], "same seed, different weights");
    assert!(weights[0] != other_weights, "another seed gave the same weights");
}
