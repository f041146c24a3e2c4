//! Randomized volumes (SPEC §3, §5): each one draws its tissue appearance, speckle grain, log
//! compression, noise, needle (bevel angle, reflectivity), pose and scan from the ranges of
//! `specs/randomized_volumes.toml`, seeded, so perception is measured on volumes it was not tuned
//! to rather than on the one appearance it was developed with.
//!
//! A share of the volumes is unusable (blank, saturated, noise only) or shows the retina alone:
//! the right answer for those is a refusal, and the set measures that too.

use super::render::{render, GreyNoise, NoiseSettings, NoiseTail, OctFault, RenderOptions};
use super::scanner::OctScanner;
use super::speckle::{BscanSpeckle, SpeckleGrain};
use super::{GalvoDistortion, NeedleState, OctError};
use crate::config::{load_toml, parse_toml, ConfigError, Validator};
use crate::eye::{EyeModel, EyeParams};
use nalgebra::Vector3;
use perception::{NeedleModel, Volume, VolumeMeta};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Deserialize;
use std::path::Path;

/// The embedded `specs/randomized_volumes.toml`.
pub const DEFAULT_RANDOMIZED_TOML: &str = include_str!("../../../specs/randomized_volumes.toml");

/// A closed range `[low, high]`.
pub type Range = [f64; 2];

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanRanges {
    pub bscans: [usize; 2],
    pub field: [f64; 3],
    pub ilm_fraction: Range,
    pub distorted_share: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EyeRanges {
    pub ilm_radius: Range,
    pub retina_thickness: Range,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AppearanceRanges {
    pub layer_level_jitter_db: f64,
    pub layer_thickness_jitter: f64,
    pub ilm_line_db: Range,
    pub rpe_db: Range,
    pub choroid_db: Range,
    pub dynamic_range_db: Range,
    pub white_db: Range,
    pub noise_floor_db: Range,
    pub speckle_looks: [u32; 2],
    pub speckle_axial_taps: [usize; 2],
    pub speckle_lateral_centre: Range,
    pub rolloff_db: Range,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseRanges {
    pub grey_sigma: Range,
    pub heavy_tailed_share: f64,
    pub contamination_fraction: Range,
    pub contamination_scale: Range,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NeedleRanges {
    pub model: String,
    pub bevel_deg: Range,
    pub reflectivity_db: Range,
    pub shadow_db: Range,
    pub mirror_db: Range,
    pub elevation_deg: Range,
    pub yaw_deg: Range,
    pub roll_deg: Range,
    pub height: Range,
    pub tip_x_fraction: Range,
    pub tip_y_fraction: Range,
    pub depth_in_tissue_fraction: Range,
    pub in_tissue_gain_db: Range,
    pub in_tissue_shadow_db: Range,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VolumeMix {
    pub unusable_every: u64,
    pub needle_free_every: u64,
}

/// The ranges every randomized volume is drawn from.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomizedRanges {
    pub scan: ScanRanges,
    pub eye: EyeRanges,
    pub appearance: AppearanceRanges,
    pub noise: NoiseRanges,
    pub needle: NeedleRanges,
    pub mix: VolumeMix,
}

/// What a randomized volume shows.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum VolumeKind {
    /// The retina and the needle above it.
    Needle,
    /// The retina alone.
    NeedleFree,
    Blank,
    Saturated,
    /// Gaussian grey levels `mean ± sigma`, no structure.
    NoiseOnly {
        mean: f64,
        sigma: f64,
    },
}

impl VolumeKind {
    /// Whether the volume cannot support any estimate (the quality gate's to refuse).
    pub fn unusable(self) -> bool {
        matches!(self, VolumeKind::Blank | VolumeKind::Saturated | VolumeKind::NoiseOnly { .. })
    }
}

/// One drawn volume: everything needed to render it, and the draws a table reports.
#[derive(Debug, Clone, PartialEq)]
pub struct RandomizedVolume {
    pub seed: u64,
    pub kind: VolumeKind,
    pub dims: [usize; 3],
    pub field: [f64; 3],
    pub ilm_fraction: f64,
    pub eye: EyeParams,
    pub options: RenderOptions,
    pub needle: NeedleModel,
    pub elevation_deg: f64,
    pub yaw_deg: f64,
    pub roll_deg: f64,
    /// The tip above the undeformed ILM (m; negative: under it).
    pub height: f64,
    pub tip_fraction: [f64; 2],
    /// The draws of the in-tissue variant ([`RandomizedVolume::in_tissue`]).
    pub in_tissue: InTissueDraw,
}

/// What the in-tissue variant of a volume changes: the tip's depth past the ILM's give, as a
/// fraction of the retina's thickness under it, and the needle's band and shadow in the tissue.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InTissueDraw {
    pub depth_fraction: f64,
    pub gain_db: f64,
    pub shadow_db: f64,
}

impl RandomizedRanges {
    pub fn builtin() -> Self {
        Self::from_toml_str(Path::new("specs/randomized_volumes.toml"), DEFAULT_RANDOMIZED_TOML)
            .expect("the embedded specs/randomized_volumes.toml is valid (checked by tests)")
    }

    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let r: Self = load_toml(path)?;
        r.validate(path)?;
        Ok(r)
    }

    pub fn from_toml_str(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let r: Self = parse_toml(path, text)?;
        r.validate(path)?;
        Ok(r)
    }

    /// Every range ordered and inside what the renderer accepts.
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let v = Validator::new(path);
        let range = |key: &str, r: Range, min: f64, max: f64, unit: &str| -> Result<(), ConfigError> {
            v.range(&format!("{key}[0]"), r[0], min, max, unit)?;
            v.range(&format!("{key}[1]"), r[1], r[0], max, &format!("{unit} and ≥ {key}[0]"))
        };
        let count = |key: &str, r: [usize; 2], min: usize, max: usize| range(key, [r[0] as f64, r[1] as f64], min as f64, max as f64, "");
        let s = &self.scan;
        count("scan.bscans", s.bscans, 8, 512)?;
        for (axis, value) in s.field.iter().enumerate() {
            v.range(&format!("scan.field[{axis}]"), *value, 0.5e-3, 10e-3, "m")?;
        }
        range("scan.ilm_fraction", s.ilm_fraction, 0.2, 0.9, "")?;
        v.range("scan.distorted_share", s.distorted_share, 0.0, 1.0, "")?;
        range("eye.ilm_radius", self.eye.ilm_radius, 8e-3, 14.5e-3, "m")?;
        range("eye.retina_thickness", self.eye.retina_thickness, 100e-6, 500e-6, "m")?;
        let a = &self.appearance;
        v.range("appearance.layer_level_jitter_db", a.layer_level_jitter_db, 0.0, 15.0, "dB")?;
        v.range("appearance.layer_thickness_jitter", a.layer_thickness_jitter, 0.0, 0.9, "")?;
        range("appearance.ilm_line_db", a.ilm_line_db, -30.0, 10.0, "dB")?;
        range("appearance.rpe_db", a.rpe_db, -30.0, 10.0, "dB")?;
        range("appearance.choroid_db", a.choroid_db, -40.0, 0.0, "dB")?;
        range("appearance.dynamic_range_db", a.dynamic_range_db, 20.0, 90.0, "dB")?;
        range("appearance.white_db", a.white_db, -20.0, 20.0, "dB")?;
        range("appearance.noise_floor_db", a.noise_floor_db, -90.0, -10.0, "dB")?;
        range("appearance.speckle_looks", a.speckle_looks.map(f64::from), 1.0, 8.0, "")?;
        count("appearance.speckle_axial_taps", a.speckle_axial_taps, 3, super::speckle::MAX_AXIAL_TAPS)?;
        range("appearance.speckle_lateral_centre", a.speckle_lateral_centre, 1.0 / 3.0, 1.0, "")?;
        range("appearance.rolloff_db", a.rolloff_db, 0.0, 30.0, "dB")?;
        let n = &self.noise;
        range("noise.grey_sigma", n.grey_sigma, 0.0, 64.0, "grey levels")?;
        v.range("noise.heavy_tailed_share", n.heavy_tailed_share, 0.0, 1.0, "")?;
        range("noise.contamination_fraction", n.contamination_fraction, 0.0, 0.5, "")?;
        range("noise.contamination_scale", n.contamination_scale, 1.0, 20.0, "")?;
        let nd = &self.needle;
        v.require(NeedleModel::builtin(&nd.model).is_some(), "needle.model", &nd.model, "must be a built-in needle: 30g, microcannula or 41g")?;
        range("needle.bevel_deg", nd.bevel_deg, 5.0, 60.0, "deg")?;
        range("needle.reflectivity_db", nd.reflectivity_db, -30.0, 20.0, "dB")?;
        range("needle.shadow_db", nd.shadow_db, -60.0, 0.0, "dB")?;
        range("needle.mirror_db", nd.mirror_db, -30.0, 0.0, "dB")?;
        range("needle.elevation_deg", nd.elevation_deg, 0.0, 80.0, "deg")?;
        range("needle.yaw_deg", nd.yaw_deg, -90.0, 90.0, "deg")?;
        range("needle.roll_deg", nd.roll_deg, -180.0, 180.0, "deg")?;
        range("needle.height", nd.height, 0.0, 1.5e-3, "m")?;
        range("needle.tip_x_fraction", nd.tip_x_fraction, 0.05, 0.95, "")?;
        range("needle.tip_y_fraction", nd.tip_y_fraction, 0.05, 0.95, "")?;
        range("needle.depth_in_tissue_fraction", nd.depth_in_tissue_fraction, 0.0, 0.95, "of the retina's thickness")?;
        range("needle.in_tissue_gain_db", nd.in_tissue_gain_db, -10.0, 20.0, "dB")?;
        range("needle.in_tissue_shadow_db", nd.in_tissue_shadow_db, -30.0, 0.0, "dB")?;
        v.range("mix.unusable_every", self.mix.unusable_every as f64, 2.0, 1e6, "")?;
        v.range("mix.needle_free_every", self.mix.needle_free_every as f64, 2.0, 1e6, "")?;
        Ok(())
    }

    /// Volume `index` of the set drawn with `seed`, at `scale` of the full resolution (1: 512
    /// A-scans × the drawn B-scans × 1024 px; 0.5: half of each).
    pub fn draw(&self, seed: u64, index: u64, scale: f64) -> RandomizedVolume {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(index);
        let mut u = |r: Range| if r[1] > r[0] { rng.gen_range(r[0]..=r[1]) } else { r[0] };
        let scale = scale.clamp(0.1, 1.0);
        let bscans = u([self.scan.bscans[0] as f64, self.scan.bscans[1] as f64 + 0.999]).floor();
        let dims = [(512.0 * scale).round() as usize, (bscans * scale).round().max(8.0) as usize, (1024.0 * scale).round() as usize];
        let ilm_fraction = u(self.scan.ilm_fraction);
        let distorted = u([0.0, 1.0]) < self.scan.distorted_share;
        let mut eye = EyeParams::builtin();
        eye.retina.ilm_radius = u(self.eye.ilm_radius);
        eye.globe.radius = eye.retina.ilm_radius + 1e-3;
        eye.retina.thickness = u(self.eye.retina_thickness);
        let mut appearance = self.draw_appearance(&mut u);
        let noise = self.draw_noise(&mut u);
        let nd = &self.needle;
        let mut needle = NeedleModel::builtin(&nd.model).expect("validated: a built-in needle");
        needle.bevel_deg = u(nd.bevel_deg);
        appearance.needle_db = u(nd.reflectivity_db);
        appearance.needle_shadow_db = u(nd.shadow_db);
        appearance.mirror_db = u(nd.mirror_db);
        let (elevation_deg, yaw_deg, roll_deg, height) = (u(nd.elevation_deg), u(nd.yaw_deg), u(nd.roll_deg), u(nd.height));
        let tip_fraction = [u(nd.tip_x_fraction), u(nd.tip_y_fraction)];
        // Drawn for every volume, so that the stream (and every later draw) does not depend on
        // which volumes are noise only.
        let noise_mean = u([10.0, 120.0]);
        let noise_sigma = u([5.0, 60.0]);
        // Last, so that the set's other draws do not depend on them.
        let in_tissue = InTissueDraw { depth_fraction: u(nd.depth_in_tissue_fraction), gain_db: u(nd.in_tissue_gain_db), shadow_db: u(nd.in_tissue_shadow_db) };
        let n = index + 1;
        let kind = if n % self.mix.unusable_every == 0 {
            match (n / self.mix.unusable_every) % 3 {
                1 => VolumeKind::Blank,
                2 => VolumeKind::Saturated,
                _ => VolumeKind::NoiseOnly { mean: noise_mean, sigma: noise_sigma },
            }
        } else if n % self.mix.needle_free_every == 0 {
            VolumeKind::NeedleFree
        } else {
            VolumeKind::Needle
        };
        let fault = match kind {
            VolumeKind::Blank => OctFault::Blank,
            VolumeKind::Saturated => OctFault::Saturated,
            _ => OctFault::None,
        };
        let options = RenderOptions { noise, appearance, distortion: distorted.then_some(GalvoDistortion::THESIS), fault, acquired_at: 0.0 };
        RandomizedVolume {
            seed: seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15),
            kind,
            dims,
            field: self.scan.field,
            ilm_fraction,
            eye,
            options,
            needle,
            elevation_deg,
            yaw_deg,
            roll_deg,
            height,
            tip_fraction,
            in_tissue,
        }
    }

    fn draw_appearance(&self, u: &mut impl FnMut(Range) -> f64) -> super::TissueAppearance {
        let a = &self.appearance;
        let mut app = super::TissueAppearance::default();
        for layer in &mut app.retina_layers {
            layer.level_db += u([-a.layer_level_jitter_db, a.layer_level_jitter_db]);
            layer.thickness_fraction *= 1.0 + u([-a.layer_thickness_jitter, a.layer_thickness_jitter]);
        }
        // Renormalised to sum to 1 exactly: the last layer takes what the others leave.
        let total: f64 = app.retina_layers.iter().map(|l| l.thickness_fraction).sum();
        if let Some((last, others)) = app.retina_layers.split_last_mut() {
            others.iter_mut().for_each(|layer| layer.thickness_fraction /= total);
            last.thickness_fraction = 1.0 - others.iter().map(|l| l.thickness_fraction).sum::<f64>();
        }
        app.ilm_line_db = u(a.ilm_line_db);
        app.rpe_db = u(a.rpe_db);
        app.choroid_db = u(a.choroid_db);
        app.dynamic_range_db = u(a.dynamic_range_db);
        app.white_db = u(a.white_db);
        app.noise_floor_db = u(a.noise_floor_db);
        app.vitreous_db = app.noise_floor_db - 10.0;
        app.rolloff_db = u(a.rolloff_db);
        app
    }

    fn draw_noise(&self, u: &mut impl FnMut(Range) -> f64) -> NoiseSettings {
        let a = &self.appearance;
        let n = &self.noise;
        let taps = u([a.speckle_axial_taps[0] as f64, a.speckle_axial_taps[1] as f64 + 0.999]).floor() as usize;
        let grain = SpeckleGrain { axial_taps: taps | 1, lateral_centre: u(a.speckle_lateral_centre) as f32 };
        let looks = u([a.speckle_looks[0] as f64, a.speckle_looks[1] as f64 + 0.999]).floor() as u32;
        let sigma = u(n.grey_sigma);
        let heavy = u([0.0, 1.0]) < n.heavy_tailed_share;
        let (fraction, scale) = (u(n.contamination_fraction), u(n.contamination_scale));
        let tail = if heavy { NoiseTail::Contaminated { fraction, scale } } else { NoiseTail::Gaussian };
        NoiseSettings { speckle: true, speckle_looks: looks, additive_noise: true, grain, grey: GreyNoise { sigma, tail } }
    }
}

impl RandomizedVolume {
    /// The same volume with the tip in the retina, past the ILM's give (`max_indentation`, so
    /// the ILM is punctured) by `in_tissue.depth_fraction` of the retina's thickness left under
    /// it, with the drawn band and shadow there. A volume without a needle stays as it is.
    pub fn in_tissue(&self) -> RandomizedVolume {
        let mut v = self.clone();
        if self.kind != VolumeKind::Needle {
            return v;
        }
        let retina = &self.eye.retina;
        v.height = -(retina.max_indentation + self.in_tissue.depth_fraction * (retina.thickness - retina.max_indentation).max(0.0));
        v.options.appearance.needle_in_tissue_gain_db = self.in_tissue.gain_db;
        v.options.appearance.needle_in_tissue_shadow_db = self.in_tissue.shadow_db;
        v
    }

    /// Descent of the shaft below the horizontal by the elevation, its yaw off the B-scan
    /// direction; the base toward +y (the tip in the low-y B-scans), frame O.
    pub fn axis_o(&self) -> Vector3<f64> {
        let (t, w) = (self.elevation_deg.to_radians(), self.yaw_deg.to_radians());
        Vector3::new(w.sin() * t.cos(), -w.cos() * t.cos(), t.sin())
    }

    /// The eye and the scanner whose field holds the target with the ILM at `ilm_fraction` of the
    /// depth range.
    pub fn scene(&self) -> Result<(EyeModel, OctScanner), OctError> {
        let eye = EyeModel::new(self.eye.clone(), self.seed);
        let up = Vector3::new(0.0, 0.0, 1.0) * (self.ilm_fraction - 1.0 / 3.0) * self.field[2];
        let scanner = OctScanner::centred_on(&(eye.target_on_ilm() + up), self.dims, self.field)?;
        Ok((eye, scanner))
    }

    /// Render the volume; its ground truth (for a needle, drawn or not) comes with it.
    pub fn render(&self) -> Result<Volume, OctError> {
        let (eye, scanner) = self.scene()?;
        if let VolumeKind::NoiseOnly { mean, sigma } = self.kind {
            return Ok(noise_only(&scanner, mean, sigma, self.seed));
        }
        let [vx, vy, _] = scanner.voxel_size();
        let (x, y) = (self.tip_fraction[0] * self.dims[0] as f64 * vx, self.tip_fraction[1] * self.dims[1] as f64 * vy);
        let ilm = super::ilm_z_in_o(&eye, &scanner, x, y).ok_or(OctError::InvalidParameter {
            name: "tip_fraction",
            value: self.tip_fraction[0],
            reason: "no retina under the drawn tip".into(),
        })?;
        let tip_o = Vector3::new(x, y, ilm - self.height);
        let state = NeedleState::new(scanner.w_from_o(&tip_o), scanner.pose_wo.rotation * self.axis_o(), self.roll_deg.to_radians());
        let with_needle = self.kind != VolumeKind::NeedleFree;
        render(&eye, &self.needle, with_needle.then_some(&state), &scanner, &self.options, self.seed)
    }
}

/// Gaussian grey levels `mean ± sigma` over the scanner's volume, one seeded stream per B-scan.
fn noise_only(scanner: &OctScanner, mean: f64, sigma: f64, seed: u64) -> Volume {
    let [nx, ny, nz] = scanner.dims;
    let meta =
        VolumeMeta { distortion: None, scan_range: scanner.scan_range, acquired_at: 0.0, acquisition_time: scanner.acquisition_time(), ground_truth: None };
    let mut volume = Volume::zeros(scanner.dims, scanner.voxel_size(), meta);
    volume.data.par_chunks_mut(nx * nz).take(ny).enumerate().for_each(|(iy, bscan)| {
        let mut generator = BscanSpeckle::new(seed ^ 0x6e6f_6973_655f_6f6e, iy as u64, nz, 1, SpeckleGrain::default());
        let mut gauss = vec![0f32; nz];
        for column in bscan.chunks_mut(nz) {
            generator.gaussian_column(&mut gauss);
            for (v, g) in column.iter_mut().zip(&gauss) {
                *v = (mean + sigma * *g as f64).round().clamp(0.0, 255.0) as u8;
            }
        }
    });
    volume
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_builtin_ranges_load_and_a_bad_one_names_its_key() {
        let r = RandomizedRanges::builtin();
        assert_eq!(r.needle.model, "30g");
        let bad = DEFAULT_RANDOMIZED_TOML.replace("bevel_deg = [10.0, 30.0]", "bevel_deg = [30.0, 10.0]");
        let err = RandomizedRanges::from_toml_str(Path::new("r.toml"), &bad).unwrap_err();
        assert!(err.to_string().contains("needle.bevel_deg[1]"), "{err}");
    }

    #[test]
    fn draws_are_seeded_within_their_ranges_and_mixed() {
        let r = RandomizedRanges::builtin();
        let draws: Vec<RandomizedVolume> = (0..100).map(|i| r.draw(7, i, 1.0)).collect();
        assert_eq!(draws[3], r.draw(7, 3, 1.0), "same seed and index, same volume");
        assert_ne!(draws[3], r.draw(8, 3, 1.0));
        for d in &draws {
            assert!((64..=128).contains(&d.dims[1]), "{:?}", d.dims);
            assert!((10.0..=30.0).contains(&d.needle.bevel_deg));
            assert!((15.0..=65.0).contains(&d.elevation_deg) && d.yaw_deg.abs() <= 30.0);
            assert!((30e-6..=600e-6).contains(&d.height));
            assert!((9e-3..=14e-3).contains(&d.eye.retina.ilm_radius));
            let taps = d.options.noise.grain.axial_taps;
            assert!(taps % 2 == 1 && (3..=9).contains(&taps), "{taps}");
            d.eye.validate(Path::new("eye")).expect("a drawn eye is valid");
        }
        let unusable = draws.iter().filter(|d| d.kind.unusable()).count();
        let free = draws.iter().filter(|d| d.kind == VolumeKind::NeedleFree).count();
        assert_eq!((unusable, free), (5, 3), "every 20th unusable, every 25th needle-free (100: unusable)");
        assert!(draws.iter().any(|d| matches!(d.options.noise.grey.tail, NoiseTail::Contaminated { .. })));
    }

    #[test]
    fn a_drawn_volume_renders_with_its_needle_above_the_retina() {
        let r = RandomizedRanges::builtin();
        let draw = (0..).map(|i| r.draw(1, i, 0.25)).find(|d| d.kind == VolumeKind::Needle).expect("a needle volume");
        let volume = draw.render().expect("renders");
        assert_eq!(volume.dims, draw.dims);
        let truth = volume.meta.ground_truth.expect("a needle was drawn");
        let above = truth.ilm_z_at_tip - truth.tip.z;
        assert!((above - draw.height).abs() < 1e-9, "{above} vs {}", draw.height);
        let noise = r.draw(1, 19, 0.25);
        assert!(noise.kind.unusable());
        assert_eq!(noise.render().expect("renders").data.len(), noise.dims.iter().product::<usize>());
    }

    #[test]
    fn the_in_tissue_variant_has_punctured_the_ilm_and_keeps_the_other_draws() {
        let r = RandomizedRanges::builtin();
        let draws: Vec<RandomizedVolume> = (0..40).map(|i| r.draw(1, i, 0.25)).filter(|d| d.kind == VolumeKind::Needle).collect();
        for d in &draws {
            let t = d.in_tissue();
            let retina = &d.eye.retina;
            assert!(-t.height >= retina.max_indentation && -t.height <= retina.thickness, "{} under a {} thick retina", -t.height, retina.thickness);
            assert_eq!((t.elevation_deg, t.roll_deg, t.needle.bevel_deg, t.dims), (d.elevation_deg, d.roll_deg, d.needle.bevel_deg, d.dims));
            let (g, s) = (t.options.appearance.needle_in_tissue_gain_db, t.options.appearance.needle_in_tissue_shadow_db);
            assert!((0.0..=6.0).contains(&g) && (-8.0..=-2.0).contains(&s), "{g} {s}");
        }
        let t = draws[0].in_tissue();
        let truth = t.render().expect("renders").meta.ground_truth.expect("a needle was drawn");
        let under = truth.tip.z - truth.ilm_z_at_tip;
        assert!((under + t.height).abs() < 1e-9, "the tip {under} under the ILM, drawn {}", -t.height);
        assert!(truth.needle_visible);
        let free = r.draw(1, 24, 0.25);
        assert_eq!((free.kind, free.in_tissue()), (VolumeKind::NeedleFree, free.clone()), "no needle to move");
    }
}
