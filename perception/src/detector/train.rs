//! Training of the ROI detector: RetinaNet's focal loss on the class subnet (thesis §6.3.2:
//! γ 2.5, α 0.75) and the smooth-L1 loss on the box subnet's offsets of the object anchors,
//! AdamW with a cosine learning-rate decay, seeded initialization, shuffling and flips.

use super::anchors::{anchors, encode, match_anchors, AnchorTarget, GridBox};
use super::net::{RoiNet, CLASS_PRIOR};
use super::{class_index, DetectorError, LearnedDetector, RoiCrop, CLASSES, INPUT_H, INPUT_W};
use crate::deformed::RoiClass;
use crate::geometry::SplitMix64;
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use std::path::Path;

/// One labelled ROI: its crop, class and (for NAR / NUR) the needle cross-section's box.
#[derive(Debug, Clone)]
pub struct TrainingSample {
    pub crop: RoiCrop,
    pub class: RoiClass,
    pub grid_box: Option<GridBox>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct TrainOptions {
    pub epochs: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub weight_decay: f64,
    pub seed: u64,
    /// Focal loss focusing γ and object weight α (thesis Table 6.2's chosen γ 2.5, α 0.75).
    pub focal_gamma: f64,
    pub focal_alpha: f64,
    /// Smooth-L1 transition of the box loss (in encoded offsets).
    pub smooth_l1_beta: f64,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self { epochs: 40, batch_size: 32, learning_rate: 2e-3, weight_decay: 1e-4, seed: 1, focal_gamma: 2.5, focal_alpha: 0.75, smooth_l1_beta: 0.11 }
    }
}

/// Mean losses of one epoch.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct EpochLoss {
    pub epoch: usize,
    pub class_loss: f64,
    pub box_loss: f64,
}

/// Reported after every optimizer step.
#[derive(Debug, Clone, Copy)]
pub struct StepProgress {
    pub epoch: usize,
    pub step: usize,
    pub steps_per_epoch: usize,
    pub loss: f64,
}

pub struct TrainingRun {
    pub detector: LearnedDetector,
    pub losses: Vec<EpochLoss>,
    varmap: VarMap,
}

impl TrainingRun {
    /// The weights as safetensors (loadable by [`LearnedDetector::from_file`]).
    pub fn save(&self, path: &Path) -> Result<(), DetectorError> {
        self.varmap.save(path).map_err(|source| DetectorError::Weights { path: path.display().to_string(), source })
    }
}

/// Seeded initialization: He-uniform for the hidden convolutions, N(0, 0.01) for the subnets'
/// output layers, zero biases but the class output's, which starts every anchor at
/// [`CLASS_PRIOR`].
fn initialize(varmap: &VarMap, seed: u64) -> Result<(), DetectorError> {
    let data = varmap.data().lock().map_err(|_| candle_core::Error::Msg("variable map poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = SplitMix64::new(seed);
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let output_layer = name.contains("subnet.out");
        let values: Vec<f32> = if name.ends_with(".bias") {
            let prior = if name.starts_with("class_subnet.out") { -((1.0 - CLASS_PRIOR) / CLASS_PRIOR).ln() } else { 0.0 };
            vec![prior as f32; n]
        } else if output_layer {
            (0..n).map(|_| (0.01 * rng.normal()) as f32).collect()
        } else {
            // Weights are (k·k·c_in, c_out).
            let fan_in = dims[0];
            let bound = (6.0 / fan_in as f64).sqrt();
            (0..n).map(|_| (bound * (2.0 * rng.uniform() - 1.0)) as f32).collect()
        };
        var.set(&Tensor::from_vec(values, dims.as_slice(), &Device::Cpu)?)?;
    }
    Ok(())
}

/// softplus(x) = ln(1 + eˣ), stable for large |x|.
fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? + x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?
}

/// Targets of one batch: class targets (B, N, C), the anchors' loss weights (B, N, 1), box
/// targets (B, N, 4) and the object mask (B, N, 1), with the number of object anchors.
struct BatchTargets {
    class: Tensor,
    weight: Tensor,
    boxes: Tensor,
    object: Tensor,
    objects: usize,
}

fn batch_targets(samples: &[(&TrainingSample, bool)], grid: &[GridBox]) -> Result<BatchTargets, DetectorError> {
    let n = grid.len();
    let b = samples.len();
    let (mut class, mut weight, mut boxes, mut object) = (vec![0f32; b * n * CLASSES], vec![0f32; b * n], vec![0f32; b * n * 4], vec![0f32; b * n]);
    let mut objects = 0;
    for (i, (sample, flipped)) in samples.iter().enumerate() {
        let truth = sample.grid_box.map(|g| if *flipped { [INPUT_W as f32 - g[2], g[1], INPUT_W as f32 - g[0], g[3]] } else { g });
        let truth = truth.filter(|_| sample.class != RoiClass::Nn);
        let channel = class_index(sample.class);
        for (a, target) in match_anchors(grid, truth.as_ref()).iter().enumerate() {
            let k = i * n + a;
            match target {
                AnchorTarget::Ignored => {}
                AnchorTarget::Background => weight[k] = 1.0,
                AnchorTarget::Object => {
                    weight[k] = 1.0;
                    object[k] = 1.0;
                    objects += 1;
                    if let (Some(c), Some(t)) = (channel, truth.as_ref()) {
                        class[k * CLASSES + c] = 1.0;
                        boxes[k * 4..k * 4 + 4].copy_from_slice(&encode(&grid[a], t));
                    }
                }
            }
        }
    }
    let dev = Device::Cpu;
    Ok(BatchTargets {
        class: Tensor::from_vec(class, (b, n, CLASSES), &dev)?,
        weight: Tensor::from_vec(weight, (b, n, 1), &dev)?,
        boxes: Tensor::from_vec(boxes, (b, n, 4), &dev)?,
        object: Tensor::from_vec(object, (b, n, 1), &dev)?,
        objects,
    })
}

/// Focal loss (Lin et al. Eq. 5) over all anchors and classes and smooth-L1 over the object
/// anchors' offsets, both per object anchor.
fn losses(logits: &Tensor, deltas: &Tensor, t: &BatchTargets, opts: &TrainOptions) -> candle_core::Result<(Tensor, Tensor)> {
    let norm = t.objects.max(1) as f64;
    let p = candle_nn::ops::sigmoid(logits)?.clamp(1e-6f32, 1.0 - 1e-6f32)?;
    let positive = &t.class;
    let negative = positive.affine(-1.0, 1.0)?;
    let ce = ((positive * softplus(&logits.neg()?)?)? + (&negative * softplus(logits)?)?)?;
    let focus = ((positive * p.affine(-1.0, 1.0)?.powf(opts.focal_gamma)?)?.affine(opts.focal_alpha, 0.0)?
        + (&negative * p.powf(opts.focal_gamma)?)?.affine(1.0 - opts.focal_alpha, 0.0)?)?;
    let class_loss = (ce * focus)?.broadcast_mul(&t.weight)?.sum_all()?.affine(1.0 / norm, 0.0)?;
    let beta = opts.smooth_l1_beta;
    let diff = (deltas - &t.boxes)?.abs()?;
    let inner = diff.minimum(beta)?;
    let smooth = (inner.sqr()?.affine(0.5 / beta, 0.0)? + (&diff - &inner)?)?;
    let box_loss = smooth.broadcast_mul(&t.object)?.sum_all()?.affine(1.0 / norm, 0.0)?;
    Ok((class_loss, box_loss))
}

/// The crop mirrored laterally.
fn flipped_pixels(crop: &RoiCrop) -> impl Iterator<Item = f32> + '_ {
    crop.pixels.chunks(INPUT_W).flat_map(|row| row.iter().rev().copied())
}

/// Train a detector from `samples`; `on_step` sees every step (for a progress bar). With a
/// `checkpoint` path the weights are written there after every epoch, so an interrupted run
/// keeps its last whole epoch.
pub fn train(
    samples: &[TrainingSample],
    opts: &TrainOptions,
    checkpoint: Option<&Path>,
    on_step: &mut dyn FnMut(StepProgress),
) -> Result<TrainingRun, DetectorError> {
    if samples.is_empty() || opts.batch_size == 0 {
        return Err(candle_core::Error::Msg("no training samples".into()).into());
    }
    let varmap = VarMap::new();
    let net = RoiNet::new(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
    initialize(&varmap, opts.seed)?;
    let params = ParamsAdamW { lr: opts.learning_rate, weight_decay: opts.weight_decay, ..Default::default() };
    let mut optimizer = AdamW::new(varmap.all_vars(), params)?;
    let grid = anchors();
    let mut rng = SplitMix64::new(opts.seed ^ 0x7472_6169_6e);
    let steps_per_epoch = samples.len().div_ceil(opts.batch_size);
    let total_steps = (steps_per_epoch * opts.epochs).max(1);
    let mut order: Vec<usize> = (0..samples.len()).collect();
    let mut history = Vec::with_capacity(opts.epochs);
    for epoch in 0..opts.epochs {
        for i in (1..order.len()).rev() {
            order.swap(i, rng.index(i + 1));
        }
        let (mut class_sum, mut box_sum) = (0.0, 0.0);
        for (step, chunk) in order.chunks(opts.batch_size).enumerate() {
            let progress = (epoch * steps_per_epoch + step) as f64 / total_steps as f64;
            optimizer.set_learning_rate(opts.learning_rate * (0.05 + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())));
            let batch: Vec<(&TrainingSample, bool)> = chunk.iter().map(|&i| (&samples[i], rng.uniform() < 0.5)).collect();
            let pixels: Vec<f32> = batch
                .iter()
                .flat_map(|(s, flip)| -> Box<dyn Iterator<Item = f32>> {
                    if *flip {
                        Box::new(flipped_pixels(&s.crop))
                    } else {
                        Box::new(s.crop.pixels.iter().copied())
                    }
                })
                .collect();
            let x = Tensor::from_vec(pixels, (batch.len(), INPUT_H, INPUT_W, 1), &Device::Cpu)?;
            let targets = batch_targets(&batch, &grid)?;
            let (logits, deltas) = net.forward(&x)?;
            let (class_loss, box_loss) = losses(&logits, &deltas, &targets, opts)?;
            let total = (&class_loss + &box_loss)?;
            optimizer.backward_step(&total)?;
            let (c, b) = (class_loss.to_scalar::<f32>()? as f64, box_loss.to_scalar::<f32>()? as f64);
            class_sum += c;
            box_sum += b;
            on_step(StepProgress { epoch, step, steps_per_epoch, loss: c + b });
        }
        history.push(EpochLoss { epoch, class_loss: class_sum / steps_per_epoch as f64, box_loss: box_sum / steps_per_epoch as f64 });
        if let Some(path) = checkpoint {
            varmap.save(path).map_err(|source| DetectorError::Weights { path: path.display().to_string(), source })?;
        }
    }
    Ok(TrainingRun { detector: LearnedDetector::from_varmap(&varmap)?, losses: history, varmap })
}
