//! The network: a small residual backbone, a feature pyramid over its last three stages and
//! RetinaNet's class and box subnets shared across the levels (thesis §6.3.2; Lin et al. 2017).
//!
//! Lighter than the thesis's ResNet-18 (8/16/32 channels, one residual block per stage, a
//! 16-channel pyramid, one hidden layer per subnet): the ROI is a single-channel 96 × 64 image
//! of one needle cross-section, and it must run in a few milliseconds on two CPU cores.
//!
//! Activations are channel-last (B, H, W, C) and every convolution is an im2col
//! ([`super::im2col`]) and one matrix product over the whole batch: on candle's CPU backend this
//! is several times faster than its per-image convolution for batches of small images, and the
//! same code trains and infers.

use super::anchors::ANCHORS_PER_CELL;
use super::CLASSES;
use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

const STEM_CHANNELS: usize = 8;
const STAGE_CHANNELS: [usize; 3] = [16, 32, 32];
const PYRAMID_CHANNELS: usize = 16;
/// Class-subnet output bias so that every anchor starts at this needle probability (RetinaNet's
/// prior π = 0.01: the background anchors' loss does not swamp the first steps).
pub const CLASS_PRIOR: f64 = 0.01;

/// A k × k convolution with zero padding k/2: weight (k·k·c_in, c_out), rows in (ky, kx, c_in)
/// order, and bias (c_out).
pub(super) struct Conv {
    weight: Tensor,
    bias: Tensor,
    kernel: usize,
    stride: usize,
    c_out: usize,
}

impl Conv {
    pub(super) fn new(vb: VarBuilder, c_in: usize, c_out: usize, kernel: usize, stride: usize) -> Result<Self> {
        // (The initial values are set by the training's seeded initialization.)
        let weight = vb.get_with_hints((kernel * kernel * c_in, c_out), "weight", Init::Const(0.0))?;
        let bias = vb.get_with_hints(c_out, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias, kernel, stride, c_out })
    }

    /// (B, H, W, c_in) → (B, ⌈H/s⌉, ⌈W/s⌉, c_out) for even H, W or stride 1.
    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let (k, s) = (self.kernel, self.stride);
        let (oh, ow) = (h.div_ceil(s), w.div_ceil(s));
        let columns = if k == 1 && s == 1 { x.reshape((b * h * w, c))? } else { super::im2col::im2col(x, k, s)? };
        columns.matmul(&self.weight)?.broadcast_add(&self.bias)?.reshape((b, oh, ow, self.c_out))
    }
}

/// Nearest-neighbour ×2 upsampling of (B, H, W, C).
fn upsample2(x: &Tensor) -> Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    x.reshape((b, h, 1, w, 1, c))?.broadcast_as((b, h, 2, w, 2, c))?.reshape((b, 2 * h, 2 * w, c))
}

/// A strided convolution followed by a basic residual block (two 3 × 3 convolutions and the
/// identity).
struct Stage {
    down: Conv,
    a: Conv,
    b: Conv,
}

impl Stage {
    fn new(vb: VarBuilder, c_in: usize, c_out: usize) -> Result<Self> {
        Ok(Self {
            down: Conv::new(vb.pp("down"), c_in, c_out, 3, 2)?,
            a: Conv::new(vb.pp("a"), c_out, c_out, 3, 1)?,
            b: Conv::new(vb.pp("b"), c_out, c_out, 3, 1)?,
        })
    }
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.down.forward(x)?.relu()?;
        let y = self.b.forward(&self.a.forward(&x)?.relu()?)?;
        (x + y)?.relu()
    }
}

/// One subnet: a hidden 3 × 3 convolution and the output convolution.
struct Subnet {
    hidden: Conv,
    out: Conv,
}

impl Subnet {
    fn new(vb: VarBuilder, outputs: usize) -> Result<Self> {
        Ok(Self {
            hidden: Conv::new(vb.pp("hidden"), PYRAMID_CHANNELS, PYRAMID_CHANNELS, 3, 1)?,
            out: Conv::new(vb.pp("out"), PYRAMID_CHANNELS, outputs, 3, 1)?,
        })
    }
    /// (B, H, W, P) → (B, H·W·A, per_anchor): anchors in row, column, shape order.
    fn forward(&self, p: &Tensor, per_anchor: usize) -> Result<Tensor> {
        let y = self.out.forward(&self.hidden.forward(p)?.relu()?)?;
        let (b, h, w, _) = y.dims4()?;
        y.reshape((b, h * w * ANCHORS_PER_CELL, per_anchor))
    }
}

pub struct RoiNet {
    stem: Conv,
    stages: [Stage; 3],
    lateral: [Conv; 3],
    class_subnet: Subnet,
    box_subnet: Subnet,
}

impl RoiNet {
    pub fn new(vb: VarBuilder) -> Result<Self> {
        let [c3, c4, c5] = STAGE_CHANNELS;
        let lateral = |name: &str, c: usize| Conv::new(vb.pp(name), c, PYRAMID_CHANNELS, 1, 1);
        Ok(Self {
            stem: Conv::new(vb.pp("stem"), 1, STEM_CHANNELS, 3, 2)?,
            stages: [Stage::new(vb.pp("stage3"), STEM_CHANNELS, c3)?, Stage::new(vb.pp("stage4"), c3, c4)?, Stage::new(vb.pp("stage5"), c4, c5)?],
            lateral: [lateral("lateral3", c3)?, lateral("lateral4", c4)?, lateral("lateral5", c5)?],
            class_subnet: Subnet::new(vb.pp("class_subnet"), ANCHORS_PER_CELL * CLASSES)?,
            box_subnet: Subnet::new(vb.pp("box_subnet"), ANCHORS_PER_CELL * 4)?,
        })
    }

    /// `x`: (B, INPUT_H, INPUT_W, 1) → class logits (B, anchors, CLASSES) and box deltas
    /// (B, anchors, 4), anchors in [`super::anchors::anchors`] order.
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let s = self.stem.forward(x)?.relu()?;
        let c3 = self.stages[0].forward(&s)?;
        let c4 = self.stages[1].forward(&c3)?;
        let c5 = self.stages[2].forward(&c4)?;
        // Top-down pathway: each level plus its coarser neighbour upsampled.
        let p5 = self.lateral[2].forward(&c5)?;
        let p4 = (self.lateral[1].forward(&c4)? + upsample2(&p5)?)?;
        let p3 = (self.lateral[0].forward(&c3)? + upsample2(&p4)?)?;
        let mut logits = Vec::with_capacity(3);
        let mut deltas = Vec::with_capacity(3);
        for p in [&p3, &p4, &p5] {
            logits.push(self.class_subnet.forward(p, CLASSES)?);
            deltas.push(self.box_subnet.forward(p, 4)?);
        }
        Ok((Tensor::cat(&logits, 1)?, Tensor::cat(&deltas, 1)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::SplitMix64;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    /// The im2col convolution equals the textbook sum, at strides 1 and 2, kernels 1 and 3.
    #[test]
    fn im2col_convolution_matches_the_direct_sum() {
        let mut rng = SplitMix64::new(3);
        for (k, s) in [(3, 1), (3, 2), (1, 1)] {
            let (b, h, w, ci, co) = (2, 6, 8, 3, 4);
            let varmap = VarMap::new();
            let conv = Conv::new(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu), ci, co, k, s).unwrap();
            let wv: Vec<f32> = (0..k * k * ci * co).map(|_| rng.normal() as f32).collect();
            let bv: Vec<f32> = (0..co).map(|_| rng.normal() as f32).collect();
            for var in varmap.all_vars() {
                let values = if var.dims().len() == 2 { wv.clone() } else { bv.clone() };
                var.set(&Tensor::from_vec(values, var.dims(), &Device::Cpu).unwrap()).unwrap();
            }
            let xv: Vec<f32> = (0..b * h * w * ci).map(|_| rng.normal() as f32).collect();
            let y = conv.forward(&Tensor::from_vec(xv.clone(), (b, h, w, ci), &Device::Cpu).unwrap()).unwrap();
            let (oh, ow) = (h.div_ceil(s), w.div_ceil(s));
            assert_eq!(y.dims4().unwrap(), (b, oh, ow, co));
            let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let pad = (k / 2) as isize;
            for n in 0..b {
                for oy in 0..oh {
                    for ox in 0..ow {
                        for o in 0..co {
                            let mut sum = bv[o];
                            for ky in 0..k {
                                for kx in 0..k {
                                    let (iy, ix) = ((oy * s + ky) as isize - pad, (ox * s + kx) as isize - pad);
                                    if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                        continue;
                                    }
                                    for c in 0..ci {
                                        sum += xv[((n * h + iy as usize) * w + ix as usize) * ci + c] * wv[((ky * k + kx) * ci + c) * co + o];
                                    }
                                }
                            }
                            let got = y[((n * oh + oy) * ow + ox) * co + o];
                            assert!((got - sum).abs() < 1e-4, "k {k} s {s}: {got} vs {sum}");
                        }
                    }
                }
            }
        }
    }
}
