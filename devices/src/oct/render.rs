//! Rendering of a C-scan (SPEC §3): per A-scan reflectivity from the eye or slide model, the
//! needle's bright top surface, shadow and mirror ghost, speckle, noise, roll-off and log
//! compression; fault hooks (SPEC §9: blank, saturated, noise burst, needle absent).

use super::galvo::{a_scan_ray, GalvoDistortion};
use super::needle_geometry::{needle_contact, NeedleContact, NeedleGeometry, NeedleHit, NeedleState, DIMPLE_SIGMA_BASE};
use super::retina::{add_line, fill_retina, ilm_crossing, lin, retina_boundaries, Dimple, Levels, TissueAppearance};
use super::scanner::OctScanner;
use super::slide::GlassSlide;
use super::speckle::{BscanSpeckle, LogCompressor, SpeckleGrain};
use super::{check_range, OctError};
use crate::eye::EyeModel;
use nalgebra::{Point3, Unit, Vector3};
use perception::{GroundTruth, NeedleModel, Volume, VolumeMeta};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// How far above the top of the range the needle is still looked for (m): anything between the
/// microscope's objective and the volume can block the beam.
const LOOK_ABOVE: f64 = 30e-3;

/// Speckle and noise switches. [`NoiseSettings::none`] gives the pure, noise-free reflectivity
/// for tests that check geometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseSettings {
    /// Multiplicative speckle correlated over the resolution cell.
    pub speckle: bool,
    /// Compounded looks: 1 gives fully developed (exponential) speckle, L > 1 Gamma(L).
    pub speckle_looks: u32,
    /// Additive noise at `TissueAppearance::noise_floor_db`.
    pub additive_noise: bool,
    /// Size of the speckle grain (the resolution cell).
    pub grain: SpeckleGrain,
    /// Noise added to the grey levels after log compression (the display chain's own noise,
    /// or a digitiser's), none by default.
    pub grey: GreyNoise,
}

impl Default for NoiseSettings {
    fn default() -> Self {
        Self { speckle: true, speckle_looks: 1, additive_noise: true, grain: SpeckleGrain::default(), grey: GreyNoise::default() }
    }
}

impl NoiseSettings {
    pub fn none() -> Self {
        Self { speckle: false, additive_noise: false, ..Self::default() }
    }
}

/// Zero-mean noise of `sigma` grey levels added to every voxel after log compression.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GreyNoise {
    pub sigma: f64,
    pub tail: NoiseTail,
}

/// The distribution of [`GreyNoise`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum NoiseTail {
    #[default]
    Gaussian,
    /// Heavier-tailed: a fraction of the voxels (impulses from interference, a failing
    /// digitiser bit) drawn with `scale` × σ instead of σ — the ε-contaminated Gaussian.
    Contaminated { fraction: f64, scale: f64 },
}

/// Image faults of the OCT engine (SPEC §9), applied by the render call.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum OctFault {
    #[default]
    None,
    /// Every voxel ~0 (0..=2): lost signal, shutter closed.
    Blank,
    /// Every voxel ~255 (253..=255): detector saturation.
    Saturated,
    /// Gaussian noise of `sigma` grey levels added to `bscan_count` B-scans from `first_bscan`
    /// (thesis Fig. 4.11 goes to σ = 40); `bscan_count = usize::MAX` means all.
    NoiseBurst { sigma: f64, first_bscan: usize, bscan_count: usize },
    /// The needle is in the scene (ground truth keeps it) but the image does not show it.
    NeedleAbsent,
}

impl OctFault {
    /// A noise burst over the whole volume.
    pub fn noise_burst(sigma: f64) -> Self {
        OctFault::NoiseBurst { sigma, first_bscan: 0, bscan_count: usize::MAX }
    }
}

/// Everything a render call needs besides the scene and the scanner.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    pub noise: NoiseSettings,
    pub appearance: TissueAppearance,
    /// Galvanometer distortion of Eq. 4.1 present in the raw data; `None` renders pure geometry.
    pub distortion: Option<GalvoDistortion>,
    pub fault: OctFault,
    /// Start of the acquisition on the run clock (s), copied into the metadata.
    pub acquired_at: f64,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            noise: NoiseSettings::default(),
            appearance: TissueAppearance::default(),
            distortion: Some(GalvoDistortion::THESIS),
            fault: OctFault::None,
            acquired_at: 0.0,
        }
    }
}

impl RenderOptions {
    /// No speckle, no noise, no distortion: voxels follow the geometry exactly.
    pub fn geometric() -> Self {
        Self { noise: NoiseSettings::none(), distortion: None, ..Self::default() }
    }

    pub fn validate(&self, scanner: &OctScanner) -> Result<(), OctError> {
        check_range("noise.speckle_looks", self.noise.speckle_looks as f64, 1.0, 8.0, "")?;
        let grain = self.noise.grain;
        if !(grain.axial_taps % 2 == 1 && (3..=super::speckle::MAX_AXIAL_TAPS).contains(&grain.axial_taps)) {
            return Err(OctError::InvalidParameter {
                name: "noise.grain.axial_taps",
                value: grain.axial_taps as f64,
                reason: format!("must be odd, in [3, {}] px", super::speckle::MAX_AXIAL_TAPS),
            });
        }
        check_range("noise.grain.lateral_centre", grain.lateral_centre as f64, 1.0 / 3.0, 1.0, "")?;
        check_range("noise.grey.sigma", self.noise.grey.sigma, 0.0, 128.0, "grey levels")?;
        if let NoiseTail::Contaminated { fraction, scale } = self.noise.grey.tail {
            check_range("noise.grey.fraction", fraction, 0.0, 1.0, "")?;
            check_range("noise.grey.scale", scale, 1.0, 100.0, "")?;
        }
        let app = &self.appearance;
        check_range("appearance.dynamic_range_db", app.dynamic_range_db, 10.0, 100.0, "dB")?;
        check_range("appearance.white_db", app.white_db, -30.0, 30.0, "dB")?;
        check_range("appearance.line_width", app.line_width, 0.1e-6, 50e-6, "m")?;
        check_range("appearance.needle_band", app.needle_band, 0.1e-6, 50e-6, "m")?;
        check_range("appearance.glass_group_index", app.glass_group_index, 1.0, 3.0, "")?;
        let fractions: f64 = app.retina_layers.iter().map(|l| l.thickness_fraction).sum();
        if app.retina_layers.is_empty()
            || (fractions - 1.0).abs() > 1e-6
            || app.retina_layers.iter().any(|l| l.thickness_fraction.is_nan() || l.thickness_fraction < 0.0)
        {
            return Err(OctError::InvalidParameter {
                name: "appearance.retina_layers",
                value: fractions,
                reason: "thickness fractions must be ≥ 0 and sum to 1".into(),
            });
        }
        check_range("acquired_at", self.acquired_at, -1e9, 1e9, "s")?;
        if let Some(g) = &self.distortion {
            let p = g.params;
            check_range("distortion.z_xc", p.z_xc, 10e-3, 10.0, "m")?;
            check_range("distortion.z_yc", p.z_yc, 10e-3, 10.0, "m")?;
            check_range("distortion.x_c", p.x_c, -0.1, 0.1, "m")?;
            check_range("distortion.y_c", p.y_c, -0.1, 0.1, "m")?;
        }
        if let OctFault::NoiseBurst { sigma, first_bscan, bscan_count } = self.fault {
            check_range("fault.sigma", sigma, 0.0, 128.0, "grey levels")?;
            if first_bscan >= scanner.dims[1] || bscan_count == 0 {
                return Err(OctError::InvalidParameter {
                    name: "fault.first_bscan",
                    value: first_bscan as f64,
                    reason: format!("burst must cover at least one of the {} B-scans", scanner.dims[1]),
                });
            }
        }
        Ok(())
    }
}

/// Render the eye (and the needle at `needle_state`, frame W) as the scanner sees it.
///
/// The result's `meta.ground_truth` holds the needle's true tip (the sharp point, bent if bent),
/// axis and roll in true frame O, the undeformed ILM's z at the tip's (x, y), the signed depth
/// below the ILM, the margin to the RPE and whether the needle shows in the image; it is `None`
/// without a needle. Deterministic in `seed` (one ChaCha stream per B-scan).
pub fn render(
    eye: &EyeModel,
    needle: &NeedleModel,
    needle_state: Option<&NeedleState>,
    scanner: &OctScanner,
    options: &RenderOptions,
    seed: u64,
) -> Result<Volume, OctError> {
    scanner.validate()?;
    options.validate(scanner)?;
    let up_w = scanner.up_w();
    let scene_needle: Option<(NeedleState, NeedleContact, NeedleGeometry)> = match needle_state {
        Some(state) => {
            let contact = needle_contact(eye, state)?;
            let geometry = NeedleGeometry::build(needle, state, &up_w, contact.length_in_tissue)?;
            Some((*state, contact, geometry))
        }
        None => None,
    };
    let drawn = scene_needle.as_ref().filter(|_| options.fault != OctFault::NeedleAbsent);
    let dimple = drawn.and_then(|(state, contact, geometry)| {
        (contact.indentation > 0.0).then(|| {
            let dir = Unit::new_normalize(state.tip);
            Dimple { centre: dir.into_inner() * eye.ilm_radius(&dir), depth: contact.indentation, sigma: DIMPLE_SIGMA_BASE + geometry.tip_radius }
        })
    });
    let geometry = drawn.map(|(_, _, g)| g);
    let [dx, dy, dz] = scanner.voxel_size();
    let range_z = scanner.scan_range[2];
    let app = &options.appearance;
    let galvo = options.distortion.as_ref();
    let pose = scanner.pose_wo;
    let vitreous = lin(app.vitreous_db) as f32;
    let levels = Levels::new(app);
    let needle_levels = NeedleLevels::new(app);

    let fill = |ix: usize, iy: usize, diffuse: &mut [f32], specular: &mut [f32]| -> u32 {
        let ray = a_scan_ray(galvo, ix as f64 * dx, iy as f64 * dy);
        let o = pose.transform_point(&Point3::from(ray.origin)).coords;
        let d = pose.rotation * ray.direction;
        let Some(bounds) = retina_boundaries(eye, app, &o, &d, dimple.as_ref()) else {
            diffuse.iter_mut().for_each(|v| *v = vitreous);
            return 0;
        };
        fill_retina(app, &levels, &bounds, dz, diffuse);
        match geometry.and_then(|g| g.first_hit(&o, &d, -LOOK_ABOVE, range_z)) {
            Some(hit) => {
                apply_needle(app, &needle_levels, &hit, &d, bounds.ilm, dz, range_z, diffuse, specular);
                // Seen directly or as its mirror ghost (a needle high above only shadows).
                u32::from(hit.t > -range_z)
            }
            None => 0,
        }
    };
    let (data, hits) = render_core(scanner, options, seed, fill);

    let ground_truth = scene_needle.map(|(state, _, geometry)| {
        let tip_o = scanner.o_from_w(&geometry.tip);
        let axis_o = pose.rotation.inverse() * geometry.axis;
        let column = AScanRayW::vertical(scanner, tip_o.x, tip_o.y);
        let ilm_z_at_tip = ilm_crossing(eye, &column.0, &column.1).unwrap_or(f64::NAN);
        let image_ok = !matches!(options.fault, OctFault::Blank | OctFault::Saturated | OctFault::NeedleAbsent);
        GroundTruth {
            tip: tip_o,
            axis: axis_o,
            roll: state.roll,
            ilm_z_at_tip,
            depth: eye.depth_below_ilm(&geometry.tip),
            rpe_margin: eye.margin_to_rpe(&geometry.tip),
            needle_visible: image_ok && hits > 0,
            needle: needle.name.clone(),
        }
    });
    Ok(volume(scanner, options, data, ground_truth))
}

/// A straight ray along O.z at true (x, y), in frame W.
/// z (frame O) of the undeformed ILM on the O column (x, y): the same crossing as the ground
/// truth's `ilm_z_at_tip`, for callers that place a needle relative to the retina.
pub fn ilm_z_in_o(eye: &EyeModel, scanner: &OctScanner, x: f64, y: f64) -> Option<f64> {
    let column = AScanRayW::vertical(scanner, x, y);
    ilm_crossing(eye, &column.0, &column.1)
}

struct AScanRayW(Vector3<f64>, Vector3<f64>);

impl AScanRayW {
    fn vertical(scanner: &OctScanner, x: f64, y: f64) -> Self {
        Self(scanner.w_from_o(&Vector3::new(x, y, 0.0)), scanner.pose_wo.rotation * Vector3::z())
    }
}

/// Render the flat glass slide of the distortion calibration (no eye, no needle; ground truth
/// `None`). The slide is described in true frame O, so `scanner.pose_wo` does not matter.
pub fn render_glass_slide(slide: &GlassSlide, scanner: &OctScanner, options: &RenderOptions, seed: u64) -> Result<Volume, OctError> {
    scanner.validate()?;
    options.validate(scanner)?;
    slide.validate()?;
    let [dx, dy, dz] = scanner.voxel_size();
    let [nx, ny, _] = scanner.dims;
    let surface = slide.surface([(nx as f64 - 1.0) / 2.0 * dx, (ny as f64 - 1.0) / 2.0 * dy]);
    let app = &options.appearance;
    let galvo = options.distortion.as_ref();
    let (air, bulk) = (lin(app.vitreous_db) as f32, lin(app.glass_bulk_db) as f32);
    let fill = |ix: usize, iy: usize, diffuse: &mut [f32], specular: &mut [f32]| -> u32 {
        let ray = a_scan_ray(galvo, ix as f64 * dx, iy as f64 * dy);
        let (o, d) = (ray.origin, ray.direction);
        // The top surface is a gentle height field: a few fixed-point steps meet it exactly.
        let mut t = (surface.top_depth - o.z) / d.z;
        let mut on_slide = true;
        for _ in 0..4 {
            let p = o + d * t;
            match surface.top_at(p.x, p.y) {
                Some(h) => t = (h - o.z) / d.z,
                None => on_slide = false,
            }
        }
        if !on_slide {
            diffuse.iter_mut().for_each(|v| *v = air);
            return 0;
        }
        let bottom = t + app.glass_group_index * surface.thickness / d.z.abs().max(0.1);
        for (i, v) in diffuse.iter_mut().enumerate() {
            let z = i as f64 * dz;
            *v = if z >= t && z < bottom { bulk } else { air };
        }
        add_line(specular, dz, t, app.line_width, lin(app.glass_top_db), false);
        add_line(specular, dz, bottom, app.line_width, lin(app.glass_bottom_db), false);
        0
    };
    let (data, _) = render_core(scanner, options, seed, fill);
    Ok(volume(scanner, options, data, None))
}

fn volume(scanner: &OctScanner, options: &RenderOptions, data: Vec<u8>, ground_truth: Option<GroundTruth>) -> Volume {
    Volume {
        dims: scanner.dims,
        voxel_size: scanner.voxel_size(),
        data,
        meta: VolumeMeta {
            distortion: options.distortion.map(|g| g.params),
            scan_range: scanner.scan_range,
            acquired_at: options.acquired_at,
            acquisition_time: scanner.acquisition_time(),
            ground_truth,
        },
    }
}

/// The needle in one A-scan: bright specular band on the metal top surface and a dark shadow
/// below it when the hit is above the tissue; a faint band and a weak shadow when the hit is
/// inside the retina (thesis Fig. 5.3); when the top surface is above the imaging range, a mirror
/// ghost at the conjugate depth (thesis Fig. 3.1b) and the shadow over the whole A-scan.
#[allow(clippy::too_many_arguments)]
fn apply_needle(
    app: &TissueAppearance,
    levels: &NeedleLevels,
    hit: &NeedleHit,
    d: &Vector3<f64>,
    ilm: f64,
    dz: f64,
    range_z: f64,
    diffuse: &mut [f32],
    specular: &mut [f32],
) {
    let n = diffuse.len();
    let first_below = |t: f64| ((t.max(0.0) / dz).ceil() as usize).min(n);
    let cos = hit.normal.dot(d).abs();
    let metal = levels.metal * (app.needle_oblique_floor + (1.0 - app.needle_oblique_floor) * cos.powi(4));
    let start = first_below(hit.t);
    if hit.t > ilm && hit.t < range_z {
        let local = diffuse.get(start).copied().unwrap_or(0.0) as f64;
        diffuse[start..].iter_mut().for_each(|v| *v *= levels.tissue_shadow);
        add_line(diffuse, dz, hit.t, app.needle_band, local * levels.tissue_gain, false);
    } else {
        diffuse[start..].iter_mut().for_each(|v| *v *= levels.shadow);
        if hit.t >= 0.0 {
            add_line(specular, dz, hit.t, app.needle_band, metal, false);
        } else if -hit.t < range_z {
            add_line(specular, dz, -hit.t, app.needle_band, metal * levels.mirror, true);
        }
    }
}

/// Linear needle levels, once per volume.
struct NeedleLevels {
    metal: f64,
    shadow: f32,
    tissue_shadow: f32,
    tissue_gain: f64,
    mirror: f64,
}

impl NeedleLevels {
    fn new(app: &TissueAppearance) -> Self {
        Self {
            metal: lin(app.needle_db),
            shadow: lin(app.needle_shadow_db) as f32,
            tissue_shadow: lin(app.needle_in_tissue_shadow_db) as f32,
            tissue_gain: lin(app.needle_in_tissue_gain_db),
            mirror: lin(app.mirror_db),
        }
    }
}

/// Run `fill(ix, iy, diffuse, specular)` for every A-scan (B-scans in parallel), apply speckle,
/// noise, roll-off, log compression and the image faults. Returns the data and the number of
/// A-scans for which `fill` reported the needle.
fn render_core<F>(scanner: &OctScanner, options: &RenderOptions, seed: u64, fill: F) -> (Vec<u8>, u64)
where
    F: Fn(usize, usize, &mut [f32], &mut [f32]) -> u32 + Sync,
{
    let [nx, ny, nz] = scanner.dims;
    let bscan_len = nx * nz;
    let mut data = vec![0u8; bscan_len * ny];
    match options.fault {
        OctFault::Blank => {
            constant_fault(&mut data, bscan_len, seed, 0);
            return (data, 0);
        }
        OctFault::Saturated => {
            constant_fault(&mut data, bscan_len, seed, 253);
            return (data, 0);
        }
        _ => {}
    }
    let app = &options.appearance;
    let noise = options.noise;
    let compressor = LogCompressor::new(app.dynamic_range_db, app.white_db);
    let rolloff: Vec<f32> = (0..nz).map(|i| lin(-app.rolloff_db * (i as f64 / nz as f64).powi(2)) as f32).collect();
    let noise_level = if noise.additive_noise { lin(app.noise_floor_db) as f32 } else { 0.0 };
    // Keeps log compression away from log(0) without showing: far below grey 0.
    let floor = lin(app.white_db - app.dynamic_range_db - 20.0) as f32;
    let random = noise.speckle || noise.additive_noise;
    let hits: u64 = data
        .par_chunks_mut(bscan_len)
        .enumerate()
        .map(|(iy, bscan)| {
            let mut generator = random.then(|| BscanSpeckle::new(seed, iy as u64, nz, noise.speckle_looks as usize, noise.grain));
            if let Some(g) = generator.as_mut() {
                g.push_column();
                g.push_column();
            }
            let mut diffuse = vec![0f32; nz];
            let mut specular = vec![0f32; nz];
            let mut speckle = vec![1f32; nz];
            let mut count = 0u64;
            for ix in 0..nx {
                diffuse.iter_mut().for_each(|v| *v = 0.0);
                specular.iter_mut().for_each(|v| *v = 0.0);
                count += fill(ix, iy, &mut diffuse, &mut specular) as u64;
                let out = &mut bscan[ix * nz..(ix + 1) * nz];
                match generator.as_mut() {
                    Some(g) => {
                        g.push_column();
                        debug_assert!(g.ready());
                        if noise.speckle {
                            g.speckle(&mut speckle);
                        }
                        let white = g.noise();
                        // Intensity into `diffuse` (a vectorisable pass), then the table pass.
                        for ((((d, &sp), &s), &r), &w) in diffuse.iter_mut().zip(&specular).zip(&speckle).zip(&rolloff).zip(white) {
                            // Metal reflects specularly: much less speckle than tissue.
                            *d = (*d * s + sp * (0.75 + 0.25 * s)) * r + noise_level * w + floor;
                        }
                    }
                    None => {
                        for ((d, &sp), &r) in diffuse.iter_mut().zip(&specular).zip(&rolloff) {
                            *d = (*d + sp) * r + floor;
                        }
                    }
                }
                for (o, &i) in out.iter_mut().zip(&diffuse) {
                    *o = compressor.grey(i);
                }
            }
            count
        })
        .sum();
    if let OctFault::NoiseBurst { sigma, first_bscan, bscan_count } = options.fault {
        let last = first_bscan.saturating_add(bscan_count).min(ny);
        let burst = GreyNoise { sigma, tail: NoiseTail::Gaussian };
        add_grey_noise(&mut data[first_bscan * bscan_len..last * bscan_len], bscan_len, nz, first_bscan, seed ^ 0x6e6f_6973_655f_6275, burst);
    }
    if noise.grey.sigma > 0.0 {
        add_grey_noise(&mut data, bscan_len, nz, 0, seed ^ 0x6772_6579_5f6e_6f69, noise.grey);
    }
    (data, hits)
}

/// Add `noise` to every voxel of the B-scans in `data` (`bscan_len` voxels each, `nz` per
/// A-scan), the first being B-scan `first_bscan`: one seeded stream per B-scan, so which B-scans
/// are noisy never changes the noise of the others.
fn add_grey_noise(data: &mut [u8], bscan_len: usize, nz: usize, first_bscan: usize, seed: u64, noise: GreyNoise) {
    data.par_chunks_mut(bscan_len).enumerate().for_each(|(k, bscan)| {
        let mut generator = BscanSpeckle::new(seed, (first_bscan + k) as u64, nz, 1, SpeckleGrain::default());
        let mut gauss = vec![0f32; nz];
        let mut pick = vec![0f32; nz];
        for column in bscan.chunks_mut(nz) {
            generator.gaussian_column(&mut gauss);
            if let NoiseTail::Contaminated { fraction, scale } = noise.tail {
                generator.uniform_column(&mut pick);
                for (g, u) in gauss.iter_mut().zip(&pick) {
                    if (*u as f64) < fraction {
                        *g *= scale as f32;
                    }
                }
            }
            for (v, g) in column.iter_mut().zip(&gauss) {
                *v = (*v as f64 + noise.sigma * *g as f64).round().clamp(0.0, 255.0) as u8;
            }
        }
    });
}

/// Fill with `base + {0, 1, 2}` from a seeded stream per B-scan.
fn constant_fault(data: &mut [u8], bscan_len: usize, seed: u64, base: u8) {
    data.par_chunks_mut(bscan_len).enumerate().for_each(|(iy, bscan)| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0066_6175_6c74);
        rng.set_stream(iy as u64);
        for chunk in bscan.chunks_mut(32) {
            let mut bits = rng.next_u64();
            for v in chunk {
                *v = base + ((bits & 3) as u8).min(2);
                bits >>= 2;
            }
        }
    });
}
