//! The learned ROI detector of thesis §6.3.2: a one-stage RetinaNet-style network (residual
//! backbone, feature pyramid, class and box subnets, focal loss γ 2.5, α 0.75) that reads an
//! Eq. 6.5 ROI and returns the needle's class (NAR / NUR) and its cross-section's box, or no
//! needle (NN). It runs on candle's CPU backend; [`train`] trains it from labelled crops.
//!
//! Every ROI is resampled to the same physical grid, [`INPUT_W`] × [`INPUT_H`] pixels over the
//! ROI's 0.70 × 0.47 mm (7.3 µm square pixels at the default ROI size), whatever the volume's
//! resolution, and standardized by its own mean and spread: the network sees the same needle at
//! every sampling and brightness.

pub mod anchors;
mod im2col;
mod net;
pub mod train;

use crate::deformed::{PixelBox, Roi, RoiClass};
use crate::volume::Volume;
use anchors::{decode, GridBox};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::path::Path;

/// Input grid of the network: lateral × depth pixels.
pub const INPUT_W: usize = 96;
pub const INPUT_H: usize = 64;
/// Strides of the pyramid levels P3, P4, P5 in input pixels.
pub const PYRAMID_STRIDES: [usize; 3] = [4, 8, 16];
/// Object classes the class subnet scores (NN is the absence of both).
pub const CLASSES: usize = 2;
/// Needle probability above which an ROI holds a needle.
pub const DETECTION_THRESHOLD: f32 = 0.5;

/// The weights trained by `subretinal train-detector` (seed and settings in BENCHMARKS.md).
const BUILTIN_WEIGHTS: &[u8] = include_bytes!("../../weights/roi_detector.safetensors");

#[derive(Debug, thiserror::Error)]
pub enum DetectorError {
    #[error("detector weights {path}")]
    Weights {
        path: String,
        #[source]
        source: candle_core::Error,
    },
    #[error("detector network: {0}")]
    Network(#[from] candle_core::Error),
    #[error("ROI {roi:?} is outside the volume {dims:?}")]
    RoiOutside { roi: Roi, dims: [usize; 3] },
}

/// Class index of the subnet's outputs.
pub fn class_index(class: RoiClass) -> Option<usize> {
    match class {
        RoiClass::Nn => None,
        RoiClass::Nar => Some(0),
        RoiClass::Nur => Some(1),
    }
}

fn class_of_index(i: usize) -> RoiClass {
    if i == 0 {
        RoiClass::Nar
    } else {
        RoiClass::Nur
    }
}

/// An ROI resampled to the input grid and standardized (row-major, depth rows).
#[derive(Debug, Clone, PartialEq)]
pub struct RoiCrop {
    pub pixels: Vec<f32>,
}

/// Area-weighted resampling of `n_in` samples onto `n_out`: for each output cell the source
/// samples it overlaps and their weights (overlap lengths, normalized).
fn area_weights(n_in: usize, n_out: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| {
            let (a, b) = (o as f64 * scale, (o + 1) as f64 * scale);
            let mut w: Vec<(usize, f32)> =
                (a.floor() as usize..(b.ceil() as usize).min(n_in)).map(|i| (i, ((b.min(i as f64 + 1.0) - a.max(i as f64)).max(0.0)) as f32)).collect();
            let total: f32 = w.iter().map(|x| x.1).sum();
            w.iter_mut().for_each(|x| x.1 /= total.max(f32::MIN_POSITIVE));
            w
        })
        .collect()
}

/// The ROI of `volume` on the input grid.
pub fn crop_roi(volume: &Volume, roi: &Roi) -> Result<RoiCrop, DetectorError> {
    let [nx, ny, nz] = volume.dims;
    if roi.bscan >= ny || roi.w == 0 || roi.h == 0 || roi.x0 + roi.w > nx || roi.z0 + roi.h > nz {
        return Err(DetectorError::RoiOutside { roi: *roi, dims: volume.dims });
    }
    let (wz, wx) = (area_weights(roi.h, INPUT_H), area_weights(roi.w, INPUT_W));
    // Depth first (each A-scan is contiguous), then laterally.
    let mut columns = vec![0f32; roi.w * INPUT_H];
    for c in 0..roi.w {
        let start = volume.index(roi.x0 + c, roi.bscan, roi.z0);
        let a_scan = &volume.data[start..start + roi.h];
        for (r, weights) in wz.iter().enumerate() {
            columns[c * INPUT_H + r] = weights.iter().map(|&(i, w)| a_scan[i] as f32 * w).sum();
        }
    }
    let mut pixels = vec![0f32; INPUT_W * INPUT_H];
    for (u, weights) in wx.iter().enumerate() {
        for r in 0..INPUT_H {
            pixels[r * INPUT_W + u] = weights.iter().map(|&(c, w)| columns[c * INPUT_H + r] * w).sum();
        }
    }
    standardize(&mut pixels);
    Ok(RoiCrop { pixels })
}

/// Zero mean and unit spread (a flat ROI stays zero).
fn standardize(pixels: &mut [f32]) {
    let n = pixels.len() as f32;
    let mean = pixels.iter().sum::<f32>() / n;
    let sd = (pixels.iter().map(|p| (p - mean).powi(2)).sum::<f32>() / n).sqrt();
    let scale = if sd > 1e-3 { 1.0 / sd } else { 0.0 };
    pixels.iter_mut().for_each(|p| *p = (*p - mean) * scale);
}

/// One ROI's verdict on the input grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridDetection {
    pub class: RoiClass,
    /// Probability of the verdict: the best anchor's needle probability for NAR / NUR, one minus
    /// it for NN.
    pub score: f32,
    /// The best anchor's box (present for NN too: the most needle-like place).
    pub grid_box: GridBox,
}

impl GridDetection {
    /// The box in B-scan pixels of `roi` (None for NN).
    pub fn pixel_box(&self, roi: &Roi) -> Option<PixelBox> {
        (self.class != RoiClass::Nn).then(|| {
            let (kx, kz) = (roi.w as f64 / INPUT_W as f64, roi.h as f64 / INPUT_H as f64);
            let b = self.grid_box.map(|v| v as f64);
            [roi.x0 as f64 + b[0] * kx, roi.z0 as f64 + b[1] * kz, roi.x0 as f64 + b[2] * kx, roi.z0 as f64 + b[3] * kz]
        })
    }
}

/// The trained network and its anchors.
pub struct LearnedDetector {
    net: net::RoiNet,
    anchors: Vec<GridBox>,
}

impl LearnedDetector {
    /// The weights shipped with the crate.
    pub fn builtin() -> Result<Self, DetectorError> {
        Self::from_bytes(BUILTIN_WEIGHTS, "built-in")
    }

    /// Weights from a safetensors file (as `train-detector` writes).
    pub fn from_file(path: &Path) -> Result<Self, DetectorError> {
        let bytes = std::fs::read(path).map_err(|e| DetectorError::Weights { path: path.display().to_string(), source: e.into() })?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    fn from_bytes(bytes: &[u8], name: &str) -> Result<Self, DetectorError> {
        let weights = |source| DetectorError::Weights { path: name.to_string(), source };
        let vb = VarBuilder::from_slice_safetensors(bytes, DType::F32, &Device::Cpu).map_err(weights)?;
        let net = net::RoiNet::new(vb).map_err(weights)?;
        Ok(Self { net, anchors: anchors::anchors() })
    }

    /// The network whose variables `varmap` holds (a training run's).
    pub(crate) fn from_varmap(varmap: &candle_nn::VarMap) -> Result<Self, DetectorError> {
        let net = net::RoiNet::new(VarBuilder::from_varmap(varmap, DType::F32, &Device::Cpu))?;
        Ok(Self { net, anchors: anchors::anchors() })
    }

    /// Detections for a batch of crops (one forward pass).
    pub fn detect(&self, crops: &[RoiCrop]) -> Result<Vec<GridDetection>, DetectorError> {
        if crops.is_empty() {
            return Ok(Vec::new());
        }
        let data: Vec<f32> = crops.iter().flat_map(|c| c.pixels.iter().copied()).collect();
        let x = Tensor::from_vec(data, (crops.len(), INPUT_H, INPUT_W, 1), &Device::Cpu)?;
        let (logits, deltas) = self.net.forward(&x)?;
        let logits = logits.flatten_all()?.to_vec1::<f32>()?;
        let deltas = deltas.flatten_all()?.to_vec1::<f32>()?;
        let n = self.anchors.len();
        Ok((0..crops.len()).map(|i| self.best(&logits[i * n * CLASSES..][..n * CLASSES], &deltas[i * n * 4..][..n * 4])).collect())
    }

    /// The verdict of one ROI from its anchors' logits (anchors × CLASSES) and deltas
    /// (anchors × 4): the most probable (anchor, class).
    fn best(&self, logits: &[f32], deltas: &[f32]) -> GridDetection {
        let (mut anchor, mut class, mut best) = (0, 0, f32::NEG_INFINITY);
        for (i, &v) in logits.iter().enumerate() {
            if v > best {
                (anchor, class, best) = (i / CLASSES, i % CLASSES, v);
            }
        }
        let p = 1.0 / (1.0 + (-best).exp());
        let d = &deltas[anchor * 4..anchor * 4 + 4];
        let grid_box = decode(&self.anchors[anchor], &[d[0], d[1], d[2], d[3]]);
        if p >= DETECTION_THRESHOLD {
            GridDetection { class: class_of_index(class), score: p, grid_box }
        } else {
            GridDetection { class: RoiClass::Nn, score: 1.0 - p, grid_box }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::VolumeMeta;

    fn volume(dims: [usize; 3], f: impl Fn(usize, usize) -> u8) -> Volume {
        let meta = VolumeMeta { distortion: None, scan_range: [3e-3, 3e-3, 2e-3], acquired_at: 0.0, acquisition_time: 0.0, ground_truth: None };
        let [nx, ny, nz] = dims;
        let mut v = Volume { dims, voxel_size: [3e-3 / nx as f64, 3e-3 / ny as f64, 2e-3 / nz as f64], data: vec![0u8; nx * ny * nz], meta };
        for ix in 0..nx {
            for iy in 0..ny {
                for iz in 0..nz {
                    let i = v.index(ix, iy, iz);
                    v.data[i] = f(ix, iz);
                }
            }
        }
        v
    }

    #[test]
    fn crop_keeps_a_bright_square_in_place_at_two_samplings() {
        // A square 30 % to 50 % across and 40 % to 60 % deep in the ROI, at full and half size.
        for scale in [1, 2] {
            let (w, h) = (120 / scale, 240 / scale);
            let v = volume([200 / scale, 2, 400 / scale], |ix, iz| {
                let (u, d) = ((ix as f64 - 10.0 / scale as f64) / w as f64, (iz as f64 - 20.0 / scale as f64) / h as f64);
                if (0.3..0.5).contains(&u) && (0.4..0.6).contains(&d) {
                    200
                } else {
                    20
                }
            });
            let crop = crop_roi(&v, &Roi { bscan: 1, x0: 10 / scale, z0: 20 / scale, w, h }).unwrap();
            let at = |u: f64, d: f64| crop.pixels[(d * INPUT_H as f64) as usize * INPUT_W + (u * INPUT_W as f64) as usize];
            assert!(at(0.4, 0.5) > 1.0 && at(0.1, 0.5) < 0.0 && at(0.4, 0.8) < 0.0, "scale {scale}");
            let mean: f32 = crop.pixels.iter().sum::<f32>() / crop.pixels.len() as f32;
            assert!(mean.abs() < 1e-4);
        }
        let v = volume([50, 2, 60], |_, _| 7);
        assert!(matches!(crop_roi(&v, &Roi { bscan: 0, x0: 40, z0: 0, w: 20, h: 10 }), Err(DetectorError::RoiOutside { .. })));
        assert!(crop_roi(&v, &Roi { bscan: 0, x0: 0, z0: 0, w: 20, h: 10 }).unwrap().pixels.iter().all(|&p| p == 0.0));
    }

    #[test]
    fn area_weights_sum_to_one_and_cover_the_input() {
        for (n_in, n_out) in [(240, 64), (120, 96), (60, 96), (7, 7)] {
            let w = area_weights(n_in, n_out);
            for cell in &w {
                assert!((cell.iter().map(|x| x.1).sum::<f32>() - 1.0).abs() < 1e-5);
            }
            let mass: f32 = w.iter().flatten().map(|x| x.1).sum::<f32>() * n_in as f32 / n_out as f32;
            assert!((mass - n_in as f32).abs() < 1e-3 * n_in as f32);
        }
    }
}
