//! TEST FIXTURE — a small synthetic OCT volume generator for perception's own tests and benches.
//!
//! This is NOT the product's simulator (that lives in `devices::oct` and perception must not depend
//! on it). It draws just enough of SPEC §3 to exercise the pipeline with known ground truth: a
//! curved, gently bumped layered retina (ILM, inner layers, photoreceptor band, RPE, choroid), a
//! needle from its `NeedleModel` with a bright metal top surface and a shadow below it (low
//! contrast inside tissue), multiplicative speckle and additive noise, and optionally the
//! galvanometer distortion of Eq. 4.1 or a flat glass slide for distortion calibration.
//! Deterministic for a seed; B-scans are rendered in parallel.

use crate::distortion::distort_column;
use crate::geometry::SplitMix64;
use crate::needle::NeedleModel;
use crate::shape::{NeedlePose, PosedNeedle};
use crate::volume::{Distortion, GroundTruth, Volume, VolumeMeta};
use nalgebra::Vector3;
use rayon::prelude::*;

/// What lies under the vitreous.
#[derive(Debug, Clone, PartialEq)]
pub enum Background {
    /// Layered retina whose ILM is at `ilm_depth` (m) at the field centre.
    Retina { ilm_depth: f64, thickness: f64, bump_amplitude: f64, eye_radius: f64 },
    /// Flat glass slide with its top surface at `depth` (m) (Ch. 4 distortion calibration).
    FlatSlide { depth: f64 },
    /// Nothing but noise (blank volume).
    Empty,
}

/// A scene to render.
#[derive(Debug, Clone)]
pub struct Scene {
    pub dims: [usize; 3],
    pub scan_range: [f64; 3],
    pub background: Background,
    pub needle: Option<(NeedleModel, NeedlePose)>,
    /// Additive noise σ (u8 grey levels).
    pub noise_sigma: f64,
    /// Multiplicative speckle σ (relative).
    pub speckle: f64,
    /// Grey level of the vitreous.
    pub vitreous_level: f64,
    /// Distortion to impose (Eq. 4.1), also written to the metadata.
    pub distortion: Option<Distortion>,
    pub seed: u64,
}

impl Scene {
    /// A reduced-size default scene (3 × 3 × 2 mm) with a 30G needle hovering 150 µm above
    /// the retina, its tip near the field centre, inserted along −y (B-scan direction matched to
    /// the insertion direction as in the thesis, §3.3.1).
    pub fn needle_above_retina(dims: [usize; 3], seed: u64) -> Self {
        let model = NeedleModel::builtin("30g").expect("built-in 30g");
        let ilm = 1.0e-3;
        let tip = Vector3::new(1.43e-3, 1.1e-3, ilm - 0.15e-3 - 0.01e-3);
        let axis = Vector3::new(0.08, -0.96, 0.27).normalize();
        Self {
            dims,
            scan_range: [3e-3, 3e-3, 2e-3],
            background: Background::Retina { ilm_depth: ilm, thickness: 250e-6, bump_amplitude: 15e-6, eye_radius: 11e-3 },
            needle: Some((model, NeedlePose { tip, axis, roll: 0.1 })),
            noise_sigma: 6.0,
            speckle: 0.25,
            vitreous_level: 18.0,
            distortion: None,
            seed,
        }
    }

    pub fn voxel_size(&self) -> [f64; 3] {
        [self.scan_range[0] / self.dims[0] as f64, self.scan_range[1] / self.dims[1] as f64, self.scan_range[2] / self.dims[2] as f64]
    }

    /// z of the undeformed ILM at (x, y) in true coordinates.
    pub fn ilm_z(&self, x: f64, y: f64) -> Option<f64> {
        match self.background {
            Background::Retina { ilm_depth, bump_amplitude, eye_radius, .. } => {
                let (cx, cy) = (self.scan_range[0] / 2.0, self.scan_range[1] / 2.0);
                let r2 = (x - cx).powi(2) + (y - cy).powi(2);
                let phase = (self.seed % 1000) as f64 * 0.37;
                let bumps =
                    bump_amplitude * (0.6 * (x * 2100.0 + phase).sin() * (y * 1700.0 - phase).cos() + 0.4 * (x * 900.0 - y * 1300.0 + 2.0 * phase).sin());
                Some(ilm_depth - r2 / (2.0 * eye_radius) + bumps)
            }
            Background::FlatSlide { depth } => Some(depth),
            Background::Empty => None,
        }
    }

    /// Local retina thickness (ILM → RPE top) at (x, y).
    pub fn thickness(&self, x: f64, y: f64) -> f64 {
        match self.background {
            Background::Retina { thickness, .. } => thickness * (1.0 + 0.08 * (x * 800.0 + y * 500.0).sin()),
            _ => 0.0,
        }
    }

    /// Render the volume and its ground truth.
    pub fn render(&self) -> (Volume, Option<GroundTruth>) {
        let [nx, ny, nz] = self.dims;
        let voxel = self.voxel_size();
        let posed = self.needle.as_ref().map(|(m, p)| PosedNeedle::new(m, *p));
        let mut data = vec![0u8; nx * ny * nz];
        data.par_chunks_mut(nx * nz).enumerate().for_each(|(iy, bscan)| {
            let mut rng = SplitMix64::new(self.seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ iy as u64);
            let mut profile = vec![0f64; nz];
            for ix in 0..nx {
                let (origin, step) = match &self.distortion {
                    Some(d) => distort_column(d, ix as f64 * voxel[0], iy as f64 * voxel[1], voxel[2]),
                    None => (Vector3::new(ix as f64 * voxel[0], iy as f64 * voxel[1], 0.0), Vector3::new(0.0, 0.0, voxel[2])),
                };
                self.column_profile(&origin, &step, posed.as_ref(), &mut profile);
                let column = &mut bscan[ix * nz..(ix + 1) * nz];
                for (out, clean) in column.iter_mut().zip(&profile) {
                    let bits = rng.next_u64();
                    let n1 = irwin_hall(bits);
                    let n2 = irwin_hall(bits.rotate_left(32) ^ 0x5555_5555_5555_5555);
                    let v = clean * (1.0 + self.speckle * n1).max(0.05) + self.noise_sigma * n2;
                    *out = v.round().clamp(0.0, 255.0) as u8;
                }
            }
        });
        let meta = VolumeMeta {
            distortion: self.distortion,
            scan_range: self.scan_range,
            acquired_at: 0.0,
            acquisition_time: (nx * ny) as f64 / 27_000.0,
            ground_truth: None,
        };
        let mut volume = Volume { dims: self.dims, voxel_size: voxel, data, meta };
        let truth = self.ground_truth();
        volume.meta.ground_truth = truth.clone();
        (volume, truth)
    }

    /// Ground truth of the needle, if any.
    pub fn ground_truth(&self) -> Option<GroundTruth> {
        let (model, pose) = self.needle.as_ref()?;
        let ilm = self.ilm_z(pose.tip.x, pose.tip.y).unwrap_or(f64::NAN);
        let rpe = ilm + self.thickness(pose.tip.x, pose.tip.y);
        let inside = |v: f64, n: usize| v >= 0.0 && v <= (n - 1) as f64;
        let vs = self.voxel_size();
        let visible = inside(pose.tip.x / vs[0], self.dims[0]) && inside(pose.tip.y / vs[1], self.dims[1]) && inside(pose.tip.z / vs[2], self.dims[2]);
        Some(GroundTruth {
            tip: pose.tip,
            axis: pose.axis.normalize(),
            roll: pose.roll,
            ilm_z_at_tip: ilm,
            depth: pose.tip.z - ilm,
            rpe_margin: rpe - pose.tip.z,
            needle_visible: visible,
            needle: model.name.clone(),
        })
    }

    /// Noise-free reflectivity along one A-scan ray (`origin + k·step`, k = 0..nz).
    fn column_profile(&self, origin: &Vector3<f64>, step: &Vector3<f64>, needle: Option<&PosedNeedle>, out: &mut [f64]) {
        let nz = out.len();
        let bg = self.vitreous_level;
        let step_len = step.norm();
        let dir = step / step_len;
        // Surface depth along this ray (the ray is nearly vertical: evaluate at its mid-depth).
        let mid = origin + step * (nz as f64 * 0.5);
        let surface = self.ilm_z(mid.x, mid.y);
        let thickness = self.thickness(mid.x, mid.y);
        let hit = needle.and_then(|n| n.first_hit(origin, &dir, step_len * nz as f64, step_len * 0.05)).map(|t| t / step_len);
        for (k, out_v) in out.iter_mut().enumerate() {
            let z = origin.z + step.z * k as f64;
            *out_v = match (&self.background, surface) {
                (Background::Retina { .. }, Some(ilm)) => retina_reflectivity(z - ilm, thickness, bg),
                (Background::FlatSlide { .. }, Some(top)) => {
                    let d = z - top;
                    if d < 0.0 {
                        bg
                    } else if d < 8e-6 {
                        210.0
                    } else {
                        bg + 25.0 * (-(d / 400e-6)).exp()
                    }
                }
                _ => bg,
            };
        }
        if let Some(k_hit) = hit {
            let k0 = k_hit.ceil() as usize;
            let band = (20e-6 / step_len).max(3.0);
            let in_tissue = surface.map(|s| origin.z + step.z * k_hit > s + 4e-6).unwrap_or(false);
            for (k, out_v) in out.iter_mut().enumerate().skip(k0.min(nz)) {
                let into = k as f64 - k_hit;
                if into < band {
                    *out_v = if in_tissue { *out_v + 25.0 } else { 235.0 };
                } else {
                    // Shadow: the metal blocks the beam.
                    *out_v = bg + (*out_v - bg).max(0.0) * 0.08;
                }
            }
        }
    }
}

/// Layered retina reflectivity at depth `d` below the ILM (SPEC §3's layers).
fn retina_reflectivity(d: f64, thickness: f64, bg: f64) -> f64 {
    if d < 0.0 {
        return bg;
    }
    let rpe_top = thickness;
    if d < 8e-6 {
        190.0 // ILM
    } else if d < 45e-6 {
        140.0 // nerve-fibre layer
    } else if d < 0.35 * thickness {
        85.0 // ganglion / inner plexiform
    } else if d < 0.5 * thickness {
        55.0 // inner nuclear
    } else if d < 0.6 * thickness {
        95.0 // outer plexiform
    } else if d < rpe_top - 35e-6 {
        45.0 // outer nuclear
    } else if d < rpe_top - 20e-6 {
        150.0 // photoreceptor band
    } else if d < rpe_top {
        70.0
    } else if d < rpe_top + 20e-6 {
        215.0 // RPE
    } else {
        bg + 110.0 * (-((d - rpe_top - 20e-6) / 250e-6)).exp() // choroid, attenuated
    }
}

/// Approximately standard normal from 64 random bits (sum of four 16-bit uniforms).
#[inline]
fn irwin_hall(bits: u64) -> f64 {
    let s = (bits & 0xFFFF) + ((bits >> 16) & 0xFFFF) + ((bits >> 32) & 0xFFFF) + (bits >> 48);
    (s as f64 / 65536.0 - 2.0) * 3f64.sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn render_is_deterministic_and_has_bright_needle() {
        let scene = Scene::needle_above_retina([128, 32, 256], 3);
        let (a, truth) = scene.render();
        let (b, _) = scene.render();
        assert_eq!(a.data, b.data);
        let truth = truth.unwrap();
        assert!(truth.depth < -100e-6 && truth.needle_visible);
        let bright = a.data.iter().filter(|v| **v > 200).count();
        assert!(bright > 100, "{bright}");
    }
}
