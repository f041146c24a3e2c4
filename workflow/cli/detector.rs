//! `subretinal train-detector` and `subretinal bench deformed`: the learned ROI detector of
//! thesis §6.3.2, trained on the simulator's labelled crops and scored against the classical
//! rule on the test split (scenes by seed, never trained on).

use crate::accuracy::{deformed_markdown, randomized_scene, score_scenes, training_samples, CropPlan, DetectorMetrics, TRAINING_SEED_BASE};
use crate::bail_input;
use crate::report::plots::{line_chart, Series};
use anyhow::{Context, Result};
use clap::Args;
use devices::oct::RandomizedRanges;
use perception::deformed::{DeformedOptions, RoiDetector};
use perception::detector::train::{train, TrainOptions};
use perception::detector::LearnedDetector;
use perception::geometry::SplitMix64;
use std::path::{Path, PathBuf};

#[derive(Debug, Args)]
pub struct TrainDetectorArgs {
    /// Folder for roi_detector.safetensors, loss.svg, losses.json and test.md / test.json.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = TrainOptions::default().epochs)]
    pub epochs: usize,
    /// Seeds the scenes, the crops, the initialization and the shuffling.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Simulated training volumes (each gives up to 24 crops).
    #[arg(long, default_value_t = 300)]
    pub volumes: u64,
    /// Test-split volumes scored after training (0: none).
    #[arg(long, default_value_t = 40)]
    pub test_volumes: u64,
    /// Appearance ranges (default: the built-in specs/randomized_volumes.toml).
    #[arg(long, value_name = "FILE")]
    pub ranges: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct BenchDeformedArgs {
    /// Test-split volumes (seeds 0..N of the randomized deformed-needle set).
    #[arg(long, default_value_t = 40)]
    pub volumes: u64,
    /// Learned weights (default: the shipped ones).
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    #[arg(long, value_name = "FILE")]
    pub ranges: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

fn ranges(path: Option<&Path>) -> Result<RandomizedRanges> {
    match path {
        Some(p) => RandomizedRanges::load(p).with_context(|| format!("appearance ranges {}", p.display())),
        None => Ok(RandomizedRanges::builtin()),
    }
}

fn bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    let template = format!("{{bar:40}} {{pos}}/{{len}} {what} {{elapsed_precise}} (eta {{eta}}) {{msg}}");
    bar.set_style(indicatif::ProgressStyle::with_template(&template).unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    bar
}

/// Load the weights to score: a file, or the shipped ones.
pub fn learned_detector(weights: Option<&Path>) -> Result<LearnedDetector> {
    match weights {
        Some(p) => Ok(LearnedDetector::from_file(p)?),
        None => LearnedDetector::builtin().context("loading the shipped detector weights"),
    }
}

/// Score the learned and the classical detector on test scenes 0..volumes.
pub fn score_test_split(learned: &LearnedDetector, volumes: u64, ranges: &RandomizedRanges) -> Result<Vec<DetectorMetrics>> {
    let opts = DeformedOptions::default();
    let progress = bar(volumes, "test volumes");
    let scenes = (0..volumes).map(|seed| randomized_scene(seed, ranges).map(|(scene, _)| scene));
    let detectors = [("learned", RoiDetector::Learned(learned)), ("classical", RoiDetector::Classical)];
    let metrics = score_scenes(scenes, &detectors, &opts, &mut || progress.inc(1)).context("scoring the detectors on the test split")?;
    progress.finish_and_clear();
    Ok(metrics)
}

pub fn bench_deformed_cli(args: &BenchDeformedArgs) -> Result<()> {
    if args.volumes == 0 || args.volumes >= TRAINING_SEED_BASE {
        bail_input!("--volumes {}: must be in [1, {}) (test seeds are below the training seeds)", args.volumes, TRAINING_SEED_BASE);
    }
    let learned = learned_detector(args.weights.as_deref())?;
    let metrics = score_test_split(&learned, args.volumes, &ranges(args.ranges.as_deref())?)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&metrics)?);
    } else {
        println!("deformed-needle ROI detectors on {} test volumes (IoU ≥ 0.55):\n{}", args.volumes, deformed_markdown(&metrics));
    }
    Ok(())
}

pub fn train_detector_cli(args: &TrainDetectorArgs) -> Result<()> {
    if args.epochs == 0 || args.epochs > 1000 {
        bail_input!("--epochs {}: must be in [1, 1000]", args.epochs);
    }
    if args.volumes == 0 || args.volumes > 100_000 {
        bail_input!("--volumes {}: must be in [1, 100000]", args.volumes);
    }
    let ranges = ranges(args.ranges.as_deref())?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let opts = DeformedOptions::default();
    let mut rng = SplitMix64::new(args.seed ^ 0x6372_6f70);
    let rendering = bar(args.volumes, "training volumes");
    let mut samples = Vec::new();
    for i in 0..args.volumes {
        let seed = TRAINING_SEED_BASE + (args.seed << 24) + i;
        let (scene, _) = randomized_scene(seed, &ranges).with_context(|| format!("training scene {seed}"))?;
        let volume = scene.render().with_context(|| format!("rendering training scene {seed}"))?;
        let truth = scene.truth().with_context(|| format!("truth of training scene {seed}"))?;
        samples.extend(training_samples(&scene, &volume, &truth, CropPlan::default(), &opts, &mut rng)?);
        rendering.inc(1);
        rendering.set_message(format!("{} crops", samples.len()));
    }
    rendering.finish_and_clear();
    let options = TrainOptions { epochs: args.epochs, seed: args.seed, ..TrainOptions::default() };
    let weights = args.out.join("roi_detector.safetensors");
    let steps = samples.len().div_ceil(options.batch_size) * options.epochs;
    eprintln!(
        "{} crops from {} volumes; {} epochs ({} steps); weights after each epoch in {}",
        samples.len(),
        args.volumes,
        options.epochs,
        steps,
        weights.display()
    );
    let training = bar(steps as u64, "steps");
    let run = train(&samples, &options, Some(&weights), &mut |p| {
        training.inc(1);
        training.set_message(format!("epoch {} loss {:.4}", p.epoch + 1, p.loss));
    })
    .context("training the detector")?;
    training.finish_and_clear();
    run.save(&weights).context("writing the weights")?;
    std::fs::write(args.out.join("losses.json"), serde_json::to_string_pretty(&run.losses)?).context("writing losses.json")?;
    let curve = |name: &str, f: fn(&perception::detector::train::EpochLoss) -> f64| Series {
        name: name.into(),
        points: run.losses.iter().map(|l| ((l.epoch + 1) as f64, f(l))).collect(),
    };
    let svg = line_chart(
        "loss",
        "Detector training loss",
        "epoch",
        "loss per object anchor",
        &[curve("focal (class)", |l| l.class_loss), curve("smooth L1 (box)", |l| l.box_loss), curve("total", |l| l.class_loss + l.box_loss)],
        &[],
        false,
    );
    std::fs::write(args.out.join("loss.svg"), svg).context("writing loss.svg")?;
    if let Some(last) = run.losses.last() {
        eprintln!("final epoch: class {:.4}, box {:.4}", last.class_loss, last.box_loss);
    }
    if args.test_volumes > 0 {
        let metrics = score_test_split(&run.detector, args.test_volumes, &ranges)?;
        let table = deformed_markdown(&metrics);
        println!("test split, {} volumes (IoU ≥ 0.55):\n{table}", args.test_volumes);
        std::fs::write(args.out.join("test.md"), table).context("writing test.md")?;
        std::fs::write(args.out.join("test.json"), serde_json::to_string_pretty(&metrics)?).context("writing test.json")?;
    }
    Ok(())
}
