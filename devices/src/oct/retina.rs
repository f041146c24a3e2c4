//! Reflectivity along one A-scan through the layered fundus (SPEC §3): vitreous, ILM, the retinal
//! layers between the ILM and the RPE, the RPE, choroid and sclera, with depth attenuation.
//!
//! The eye model gives the ILM and RPE as direction-dependent radii about the eye centre
//! ([`EyeModel::ilm_radius`], [`EyeModel::rpe_radius`]); an A-scan is a ray that enters the
//! posterior wall from inside the globe, so each boundary is the far intersection of the ray with
//! a (bumpy) sphere, found by a few fixed-point steps because the bumps are smooth.
//!
//! Levels are intensities in dB relative to the level shown as grey 255; the log compression maps
//! `[−dynamic_range_db, 0]` onto `[0, 255]`.

use crate::eye::EyeModel;
use nalgebra::{Unit, Vector3};

/// One retinal layer below the ILM, as a fraction of the local ILM–RPE thickness.
#[derive(Debug, Clone, PartialEq)]
pub struct RetinalLayer {
    pub name: &'static str,
    pub thickness_fraction: f64,
    pub level_db: f64,
    /// A thin bright line at the top of the layer (ELM, IS/OS junction), dB; None for none.
    pub top_line_db: Option<f64>,
}

/// How tissue, needle and glass look in the simulated OCT (SPEC §3 rendering).
#[derive(Debug, Clone, PartialEq)]
pub struct TissueAppearance {
    /// Range of intensities shown (dB below the level shown as 255).
    pub dynamic_range_db: f64,
    /// The level shown as 255 (dB): the display's gain; 0 shows a 0 dB reflector as white.
    pub white_db: f64,
    /// Additive (thermal/shot) noise floor, dB; shows as the grey of the empty vitreous.
    pub noise_floor_db: f64,
    pub vitreous_db: f64,
    /// The bright ILM reflection at the top of the nerve-fibre layer.
    pub ilm_line_db: f64,
    /// Layers from the ILM down to the RPE; fractions sum to 1.
    pub retina_layers: Vec<RetinalLayer>,
    pub rpe_db: f64,
    pub rpe_line_db: f64,
    pub rpe_thickness: f64,
    pub choroid_db: f64,
    pub choroid_thickness: f64,
    pub sclera_db: f64,
    pub orbit_db: f64,
    /// Intensity attenuation coefficients µ (1/m); the round trip attenuates by exp(−2µ·path).
    pub retina_attenuation: f64,
    pub choroid_attenuation: f64,
    pub sclera_attenuation: f64,
    /// Width of a thin interface line (m): about the axial resolution of the engine.
    pub line_width: f64,
    /// Spectral-domain sensitivity roll-off: dB lost at the bottom of the depth range.
    pub rolloff_db: f64,
    /// Specular reflection of the needle's metal top surface (dB), its thickness in the image
    /// (m), and the fraction kept where the surface is steep to the beam.
    pub needle_db: f64,
    pub needle_band: f64,
    pub needle_oblique_floor: f64,
    /// Signal left under the needle above the retina (dB; the shadow, thesis Fig. 5.3a).
    pub needle_shadow_db: f64,
    /// Inside the retina the needle is only faintly brighter than the tissue and its shadow is
    /// unclear (thesis Fig. 5.3b): gain over the local tissue and attenuation below it (dB).
    pub needle_in_tissue_gain_db: f64,
    pub needle_in_tissue_shadow_db: f64,
    /// Mirror ghost of needle parts above the top of the range (thesis Fig. 3.1b ③), relative to
    /// the direct reflection (dB).
    pub mirror_db: f64,
    /// Glass slide: air/glass reflection at the top, glass/air at the bottom, the bulk.
    pub glass_top_db: f64,
    pub glass_bottom_db: f64,
    pub glass_bulk_db: f64,
    pub glass_group_index: f64,
}

impl Default for TissueAppearance {
    fn default() -> Self {
        let layer = |name, thickness_fraction, level_db, top_line_db| RetinalLayer { name, thickness_fraction, level_db, top_line_db };
        Self {
            dynamic_range_db: 50.0,
            white_db: 0.0,
            noise_floor_db: -44.0,
            vitreous_db: -55.0,
            ilm_line_db: -3.0,
            retina_layers: vec![
                layer("nerve fibre layer", 0.12, -9.0, None),
                layer("ganglion cell layer", 0.12, -20.0, None),
                layer("inner plexiform layer", 0.11, -15.0, None),
                layer("inner nuclear layer", 0.12, -24.0, None),
                layer("outer plexiform layer", 0.07, -16.0, None),
                layer("outer nuclear layer", 0.20, -26.0, None),
                layer("photoreceptor inner segments", 0.10, -22.0, Some(-16.0)),
                layer("photoreceptor outer segments", 0.16, -18.0, Some(-7.0)),
            ],
            rpe_db: -3.0,
            rpe_line_db: 0.0,
            rpe_thickness: 20e-6,
            choroid_db: -11.0,
            choroid_thickness: 200e-6,
            sclera_db: -15.0,
            orbit_db: -45.0,
            retina_attenuation: 1500.0,
            choroid_attenuation: 6000.0,
            sclera_attenuation: 3000.0,
            line_width: 2.0e-6,
            rolloff_db: 6.0,
            needle_db: 4.0,
            needle_band: 5.0e-6,
            needle_oblique_floor: 0.15,
            needle_shadow_db: -45.0,
            needle_in_tissue_gain_db: 3.0,
            needle_in_tissue_shadow_db: -5.0,
            mirror_db: -4.0,
            glass_top_db: 0.0,
            glass_bottom_db: -6.0,
            glass_bulk_db: -52.0,
            glass_group_index: 1.52,
        }
    }
}

/// dB → linear intensity.
pub(crate) fn lin(db: f64) -> f64 {
    10f64.powf(db / 10.0)
}

/// One-sided pulse used for interface lines: 0 at `x = 0` (so the rising edge sits exactly on the
/// interface), peak 1 at `x = 1`, decaying after.
#[inline]
pub(crate) fn pulse(x: f64) -> f64 {
    if x <= 0.0 {
        0.0
    } else {
        x * (1.0 - x).exp()
    }
}

/// Add `amplitude·pulse((t − t0)/width)` to the pixels after `t0` (pixel i at depth i·dz);
/// `mirrored` makes the pulse extend toward smaller depths instead (a conjugate image).
pub(crate) fn add_line(profile: &mut [f32], dz: f64, t0: f64, width: f64, amplitude: f64, mirrored: bool) {
    let n = profile.len() as isize;
    let reach = 8.0 * width;
    let (first, last) = if mirrored { ((t0 - reach) / dz, t0 / dz) } else { (t0 / dz, (t0 + reach) / dz) };
    let (first, last) = ((first.ceil() as isize).max(0), (last.floor() as isize).min(n - 1));
    for i in first..=last {
        let t = i as f64 * dz;
        let x = if mirrored { (t0 - t) / width } else { (t - t0) / width };
        profile[i as usize] += (amplitude * pulse(x)) as f32;
    }
}

/// Boundaries along one ray (path lengths, m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RetinaBoundaries {
    /// Undeformed ILM.
    pub ilm_undeformed: f64,
    /// ILM after the indentation dimple.
    pub ilm: f64,
    pub rpe: f64,
    pub choroid: f64,
    pub sclera: f64,
    pub globe: f64,
}

/// The ILM dimple under a pressing needle tip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Dimple {
    /// Point of the undeformed ILM under the tip (W).
    pub centre: Vector3<f64>,
    pub depth: f64,
    pub sigma: f64,
}

/// Far intersection of `o + t·d` (unit d) with the sphere of radius `r` about W's origin.
#[inline]
fn sphere_exit(o: &Vector3<f64>, d: &Vector3<f64>, r: f64) -> Option<f64> {
    let b = o.dot(d);
    let disc = b * b - o.norm_squared() + r * r;
    (disc >= 0.0).then(|| -b + disc.sqrt())
}

/// Far intersection with a direction-dependent radius, by fixed-point iteration.
fn bumpy_exit(o: &Vector3<f64>, d: &Vector3<f64>, radius: impl Fn(&Unit<Vector3<f64>>) -> f64, start: f64, iterations: usize) -> Option<(f64, f64)> {
    let mut r = start;
    let mut t = sphere_exit(o, d, r)?;
    for _ in 0..iterations {
        let dir = Unit::new_normalize(o + d * t);
        r = radius(&dir);
        t = sphere_exit(o, d, r)?;
    }
    Some((t, r))
}

/// Path length to the undeformed ILM along a ray in frame W.
pub(crate) fn ilm_crossing(eye: &EyeModel, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
    bumpy_exit(o, d, |dir| eye.ilm_radius(dir), eye.params.retina.ilm_radius, 3).map(|(t, _)| t)
}

/// All boundaries along the ray `o + t·d` (frame W, unit d).
pub(crate) fn retina_boundaries(
    eye: &EyeModel,
    app: &TissueAppearance,
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    dimple: Option<&Dimple>,
) -> Option<RetinaBoundaries> {
    let (t_ilm, r_ilm) = bumpy_exit(o, d, |dir| eye.ilm_radius(dir), eye.params.retina.ilm_radius, 2)?;
    let p_ilm = o + d * t_ilm;
    let dir_ilm = Unit::new_normalize(p_ilm);
    let thickness = eye.retina_thickness(&dir_ilm);
    let (t_rpe, r_rpe) = bumpy_exit(o, d, |dir| eye.rpe_radius(dir), r_ilm + thickness, 1)?;
    let globe_r = eye.params.globe.radius;
    let r_choroid = (r_rpe + app.rpe_thickness).min(globe_r);
    let r_sclera = (r_choroid + app.choroid_thickness).min(globe_r);
    let t_choroid = sphere_exit(o, d, r_choroid)?;
    let t_sclera = sphere_exit(o, d, r_sclera)?;
    let t_globe = sphere_exit(o, d, globe_r)?;
    let mut ilm = t_ilm;
    if let Some(dimple) = dimple {
        let rho2 = (p_ilm - dimple.centre).norm_squared();
        let push = dimple.depth * (-rho2 / (2.0 * dimple.sigma * dimple.sigma)).exp();
        // The membrane is pushed along the local normal; the ray meets it 1/cos later.
        let cos = d.dot(&dir_ilm).abs().max(0.2);
        ilm = (t_ilm + push / cos).min(t_ilm + 0.7 * (t_rpe - t_ilm));
    }
    Some(RetinaBoundaries { ilm_undeformed: t_ilm, ilm, rpe: t_rpe, choroid: t_choroid, sclera: t_sclera, globe: t_globe })
}

/// A span of constant base level and attenuation, starting at `start`.
#[derive(Debug, Clone, Copy)]
struct Span {
    start: f64,
    level: f64,
    attenuation: f64,
}

/// The linear levels of a [`TissueAppearance`], computed once per volume (not per A-scan).
#[derive(Debug, Clone)]
pub(crate) struct Levels {
    vitreous: f64,
    ilm_line: f64,
    /// (thickness fraction, level, top line level).
    layers: Vec<(f64, f64, Option<f64>)>,
    rpe: f64,
    rpe_line: f64,
    choroid: f64,
    sclera: f64,
    orbit: f64,
}

impl Levels {
    pub(crate) fn new(app: &TissueAppearance) -> Self {
        Self {
            vitreous: lin(app.vitreous_db),
            ilm_line: lin(app.ilm_line_db),
            layers: app.retina_layers.iter().map(|l| (l.thickness_fraction, lin(l.level_db), l.top_line_db.map(lin))).collect(),
            rpe: lin(app.rpe_db),
            rpe_line: lin(app.rpe_line_db),
            choroid: lin(app.choroid_db),
            sclera: lin(app.sclera_db),
            orbit: lin(app.orbit_db),
        }
    }
}

/// Fill `profile` (pixel i at path length i·dz) with the layered reflectivity of `b`.
pub(crate) fn fill_retina(app: &TissueAppearance, levels: &Levels, b: &RetinaBoundaries, dz: f64, profile: &mut [f32]) {
    let thickness = (b.rpe - b.ilm).max(1e-6);
    let mut spans: Vec<Span> = Vec::with_capacity(16);
    let mut lines: Vec<(f64, f64)> = Vec::with_capacity(8);
    spans.push(Span { start: f64::NEG_INFINITY, level: levels.vitreous, attenuation: 0.0 });
    let mut t = b.ilm;
    lines.push((b.ilm, levels.ilm_line));
    for &(fraction, level, line) in &levels.layers {
        spans.push(Span { start: t, level, attenuation: app.retina_attenuation });
        if let Some(line) = line {
            lines.push((t, line));
        }
        t += fraction * thickness;
    }
    spans.push(Span { start: b.rpe, level: levels.rpe, attenuation: app.retina_attenuation });
    lines.push((b.rpe, levels.rpe_line));
    spans.push(Span { start: b.choroid, level: levels.choroid, attenuation: app.choroid_attenuation });
    spans.push(Span { start: b.sclera, level: levels.sclera, attenuation: app.sclera_attenuation });
    spans.push(Span { start: b.globe, level: levels.orbit, attenuation: app.sclera_attenuation });
    // Guard against layer fractions that overshoot the RPE.
    for i in 1..spans.len() {
        if spans[i].start < spans[i - 1].start {
            spans[i].start = spans[i - 1].start;
        }
    }
    // Cumulative round-trip attenuation at each span start.
    let mut att_start = Vec::with_capacity(spans.len());
    let mut att = 1.0f64;
    for (i, s) in spans.iter().enumerate() {
        if i > 0 {
            let prev = &spans[i - 1];
            let from = if prev.start.is_finite() { prev.start } else { s.start };
            att *= (-2.0 * prev.attenuation * (s.start - from)).exp();
        }
        att_start.push(att);
    }
    let att_at = |t: f64| -> f64 {
        let j = spans.partition_point(|s| s.start <= t).saturating_sub(1);
        let s = &spans[j];
        let from = if s.start.is_finite() { s.start } else { t };
        att_start[j] * (-2.0 * s.attenuation * (t - from)).exp()
    };
    let n = profile.len();
    let mut j = 0usize;
    let mut i = 0usize;
    while i < n {
        let t_i = i as f64 * dz;
        while j + 1 < spans.len() && spans[j + 1].start <= t_i {
            j += 1;
        }
        let end = if j + 1 < spans.len() { ((spans[j + 1].start / dz).ceil().max(0.0) as usize).min(n) } else { n };
        let end = end.max(i + 1);
        let s = spans[j];
        let mut value = s.level * att_at(t_i);
        if s.attenuation == 0.0 {
            profile[i..end].iter_mut().for_each(|p| *p = value as f32);
        } else {
            // value·stepᵏ in blocks of 8 with precomputed powers: no serial multiply chain.
            let step = (-2.0 * s.attenuation * dz).exp();
            let mut powers = [1.0f64; 8];
            for k in 1..8 {
                powers[k] = powers[k - 1] * step;
            }
            let block = powers[7] * step;
            for chunk in profile[i..end].chunks_mut(8) {
                for (p, power) in chunk.iter_mut().zip(&powers) {
                    *p = (value * power) as f32;
                }
                value *= block;
            }
        }
        i = end;
    }
    for (t0, amplitude) in lines {
        add_line(profile, dz, t0, app.line_width, amplitude * att_at(t0), false);
    }
}
