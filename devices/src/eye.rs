//! The simulated eye of SPEC §3: globe, retina with seeded bumps and thickness, trocar, target.
//!
//! Everything is expressed in frame W (eye centre, +z toward the microscope). Depth below the
//! ILM is measured along the local radial normal, which is the tangent-plane distance of
//! Eq. 5.9 for a sphere.

use crate::config::{load_toml, parse_toml, ConfigError, Validator};
use nalgebra::{Unit, Vector3};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const DEFAULT_EYE_TOML: &str = include_str!("../../specs/eye.toml");

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Globe {
    pub radius: f64,
    pub limbus_radius: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Retina {
    pub ilm_radius: f64,
    pub thickness: f64,
    pub thickness_variation: f64,
    pub bump_amplitude: f64,
    pub bump_width: f64,
    pub bump_count: u32,
    pub max_indentation: f64,
    /// Arc length on the sclera from the limbus back to the ora serrata, where the retina
    /// begins; in front of it (the pars plana, where the trocar goes) there is no retina.
    pub ora_serrata_behind_limbus: f64,
    /// Curvature range (1/m, [low, high]) of a flexible needle's part in the retina (thesis
    /// Ch. 6: the 41G bends during the insertion): each seeded eye draws its own from it.
    pub flexible_needle_curvature: [f64; 2],
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Trocar {
    pub behind_limbus: f64,
    pub azimuth_deg: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TargetSite {
    pub polar_deg: f64,
    pub azimuth_deg: f64,
}

/// `specs/eye.toml`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EyeParams {
    pub globe: Globe,
    pub retina: Retina,
    pub trocar: Trocar,
    pub target: TargetSite,
}

impl EyeParams {
    pub fn builtin() -> Self {
        Self::from_toml_str(Path::new("specs/eye.toml"), DEFAULT_EYE_TOML).expect("the embedded specs/eye.toml is valid (checked by tests)")
    }

    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let p: EyeParams = load_toml(path)?;
        p.validate(path)?;
        Ok(p)
    }

    pub fn from_toml_str(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let p: EyeParams = parse_toml(path, text)?;
        p.validate(path)?;
        Ok(p)
    }

    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let v = Validator::new(path);
        v.range("globe.radius", self.globe.radius, 0.008, 0.016, "m")?;
        v.range("globe.limbus_radius", self.globe.limbus_radius, 0.003, self.globe.radius * 0.9, "m")?;
        let r = &self.retina;
        v.range("retina.ilm_radius", r.ilm_radius, 0.005, self.globe.radius - 0.0005, "m (inside the globe by >= 0.5 mm)")?;
        v.range("retina.thickness", r.thickness, 100e-6, 500e-6, "m")?;
        v.range("retina.thickness_variation", r.thickness_variation, 0.0, 50e-6, "m")?;
        v.range("retina.bump_amplitude", r.bump_amplitude, 0.0, 100e-6, "m")?;
        v.range("retina.bump_width", r.bump_width, 100e-6, 0.005, "m")?;
        v.range("retina.bump_count", r.bump_count as f64, 0.0, 64.0, "")?;
        v.range("retina.max_indentation", r.max_indentation, 0.0, 200e-6, "m")?;
        v.range("retina.ora_serrata_behind_limbus", r.ora_serrata_behind_limbus, 0.004, 0.012, "m")?;
        let [bend_low, bend_high] = r.flexible_needle_curvature;
        v.range("retina.flexible_needle_curvature[0]", bend_low, 0.0, 5000.0, "1/m")?;
        v.range("retina.flexible_needle_curvature[1]", bend_high, bend_low, 5000.0, "1/m (at least the low end)")?;
        v.range("trocar.behind_limbus", self.trocar.behind_limbus, 0.0, 0.008, "m")?;
        v.require(
            self.trocar.behind_limbus < r.ora_serrata_behind_limbus,
            "trocar.behind_limbus",
            self.trocar.behind_limbus,
            format!("the trocar must enter through the pars plana, in front of the ora serrata ({} m behind the limbus)", r.ora_serrata_behind_limbus),
        )?;
        v.range("trocar.azimuth_deg", self.trocar.azimuth_deg, -180.0, 360.0, "deg")?;
        v.range("target.polar_deg", self.target.polar_deg, 120.0, 180.0, "deg (posterior pole region)")?;
        v.range("target.azimuth_deg", self.target.azimuth_deg, -180.0, 360.0, "deg")?;
        Ok(())
    }
}

/// One smooth Gaussian bump on the sphere, a function of the direction from the eye centre.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Bump {
    centre: Unit<Vector3<f64>>,
    amplitude: f64,
    /// Width as an angle on the sphere (rad).
    width: f64,
}

impl Bump {
    fn at(&self, dir: &Unit<Vector3<f64>>) -> f64 {
        let cos = self.centre.dot(dir).clamp(-1.0, 1.0);
        let angle = cos.acos();
        self.amplitude * (-(angle * angle) / (2.0 * self.width * self.width)).exp()
    }
}

/// A seeded eye: the same seed gives the same retina.
#[derive(Debug, Clone, PartialEq)]
pub struct EyeModel {
    pub params: EyeParams,
    pub seed: u64,
    ilm_bumps: Vec<Bump>,
    thickness_bumps: Vec<Bump>,
}

fn spherical(polar_deg: f64, azimuth_deg: f64) -> Unit<Vector3<f64>> {
    let (st, ct) = polar_deg.to_radians().sin_cos();
    let (sp, cp) = azimuth_deg.to_radians().sin_cos();
    Unit::new_normalize(Vector3::new(st * cp, st * sp, ct))
}

impl EyeModel {
    pub fn new(params: EyeParams, seed: u64) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6579_655f_6d6f_6465);
        let r = &params.retina;
        let width = r.bump_width / r.ilm_radius;
        // Bumps scattered within ~2 mm of the target so the OCT field sees them.
        let scatter = |amplitude: f64, rng: &mut rand_chacha::ChaCha8Rng| {
            let dp = rng.gen_range(-2.0e-3..2.0e-3) / r.ilm_radius;
            let da = rng.gen_range(-2.0e-3..2.0e-3) / r.ilm_radius;
            let centre = spherical(params.target.polar_deg + dp.to_degrees(), params.target.azimuth_deg + da.to_degrees());
            Bump { centre, amplitude: amplitude * rng.gen_range(-1.0..1.0), width: width * rng.gen_range(0.7..1.5) }
        };
        let ilm_bumps = (0..r.bump_count).map(|_| scatter(r.bump_amplitude, &mut rng)).collect();
        let thickness_bumps = (0..r.bump_count).map(|_| scatter(r.thickness_variation, &mut rng)).collect();
        Self { params, seed, ilm_bumps, thickness_bumps }
    }

    /// The curvature (1/m) a flexible needle takes in this eye's retina: drawn from
    /// `retina.flexible_needle_curvature` by the eye's seed, on its own stream.
    pub fn flexible_needle_curvature(&self) -> f64 {
        let [low, high] = self.params.retina.flexible_needle_curvature;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.seed ^ 0x6265_6e64_5f6e_6565);
        if high > low {
            rng.gen_range(low..=high)
        } else {
            low
        }
    }

    /// Unit direction of a surface point from the eye centre.
    pub fn direction(polar_deg: f64, azimuth_deg: f64) -> Unit<Vector3<f64>> {
        spherical(polar_deg, azimuth_deg)
    }

    /// ILM radius along `dir` (undeformed).
    pub fn ilm_radius(&self, dir: &Unit<Vector3<f64>>) -> f64 {
        self.params.retina.ilm_radius + self.ilm_bumps.iter().map(|b| b.at(dir)).sum::<f64>()
    }

    /// Retina thickness (ILM to RPE) along `dir`: the nominal thickness plus the seeded bumps,
    /// smoothly saturated (tanh) so it never leaves nominal ± `thickness_variation` — the bound
    /// the scenario check of SR-CONFIG relies on (overlapping bumps would otherwise add up).
    pub fn retina_thickness(&self, dir: &Unit<Vector3<f64>>) -> f64 {
        let r = &self.params.retina;
        let bumps = self.thickness_bumps.iter().map(|b| b.at(dir)).sum::<f64>();
        let variation = if r.thickness_variation > 0.0 { r.thickness_variation * (bumps / r.thickness_variation).tanh() } else { 0.0 };
        r.thickness + variation
    }

    /// RPE radius along `dir` (farther from the centre than the ILM).
    pub fn rpe_radius(&self, dir: &Unit<Vector3<f64>>) -> f64 {
        self.ilm_radius(dir) + self.retina_thickness(dir)
    }

    /// Signed depth of `p` below the undeformed ILM (m, positive under the ILM).
    pub fn depth_below_ilm(&self, p: &Vector3<f64>) -> f64 {
        let dir = Unit::new_normalize(*p);
        p.norm() - self.ilm_radius(&dir)
    }

    /// Signed distance of `p` above the RPE (m, positive while the RPE is still below `p`).
    pub fn margin_to_rpe(&self, p: &Vector3<f64>) -> f64 {
        let dir = Unit::new_normalize(*p);
        self.rpe_radius(&dir) - p.norm()
    }

    /// The trocar entrance on the sclera (W).
    pub fn trocar(&self) -> Vector3<f64> {
        let g = &self.params.globe;
        let polar = (g.limbus_radius / g.radius).asin() + self.params.trocar.behind_limbus / g.radius;
        spherical(polar.to_degrees(), self.params.trocar.azimuth_deg).into_inner() * g.radius
    }

    /// Inward normal of the sclera at the trocar: the needle's orientation at registration.
    pub fn trocar_axis(&self) -> Unit<Vector3<f64>> {
        Unit::new_normalize(-self.trocar())
    }

    /// The target point on the (undeformed) ILM.
    pub fn target_on_ilm(&self) -> Vector3<f64> {
        let dir = spherical(self.params.target.polar_deg, self.params.target.azimuth_deg);
        dir.into_inner() * self.ilm_radius(&dir)
    }

    /// Whether `p` is inside the globe (inside the sclera's outer surface).
    pub fn inside_globe(&self, p: &Vector3<f64>) -> bool {
        p.norm() < self.params.globe.radius
    }

    /// Whether `p` lies inside the globe behind the ora serrata, where there is retina under it:
    /// depths below the ILM and margins to the RPE mean something only there (at the trocar the
    /// needle crosses the sclera, which is "below the ILM sphere" but no retina).
    pub fn in_retina_region(&self, p: &Vector3<f64>) -> bool {
        let g = &self.params.globe;
        let ora_polar = (g.limbus_radius / g.radius).asin() + self.params.retina.ora_serrata_behind_limbus / g.radius;
        let n = p.norm();
        self.inside_globe(p) && n > 0.0 && (p.z / n).clamp(-1.0, 1.0).acos() >= ora_polar
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_eye_is_valid_and_geometric() {
        let eye = EyeModel::new(EyeParams::builtin(), 1);
        let t = eye.trocar();
        assert!((t.norm() - 0.012).abs() < 1e-12);
        let target = eye.target_on_ilm();
        assert!(eye.depth_below_ilm(&target).abs() < 1e-12);
        let thickness = eye.margin_to_rpe(&target);
        assert!((200e-6..=300e-6).contains(&thickness), "thickness {thickness}");
        assert!((target.norm() - 0.011).abs() <= 20e-6 * 6.0);
    }

    /// The thickness stays within nominal ± variation everywhere, for many seeds, while still
    /// varying (the bumps are not flattened away).
    #[test]
    fn retina_thickness_stays_within_its_variation() {
        let params = EyeParams::builtin();
        let (nominal, variation) = (params.retina.thickness, params.retina.thickness_variation);
        let (mut lowest, mut highest) = (f64::INFINITY, f64::NEG_INFINITY);
        for seed in 0..200 {
            let eye = EyeModel::new(params.clone(), seed);
            for i in 0..400 {
                let polar = 150.0 + 30.0 * (i as f64 * 0.618_034).fract();
                let azimuth = 360.0 * (i as f64 * 0.414_214).fract();
                let t = eye.retina_thickness(&EyeModel::direction(polar, azimuth));
                lowest = lowest.min(t);
                highest = highest.max(t);
            }
        }
        assert!(lowest >= nominal - variation && highest <= nominal + variation, "{lowest} .. {highest}");
        assert!(highest - lowest > variation, "the thickness hardly varies: {lowest} .. {highest}");
    }

    #[test]
    fn same_seed_same_retina_different_seed_differs() {
        let a = EyeModel::new(EyeParams::builtin(), 7);
        let b = EyeModel::new(EyeParams::builtin(), 7);
        let c = EyeModel::new(EyeParams::builtin(), 8);
        assert_eq!(a.target_on_ilm(), b.target_on_ilm());
        assert_ne!(a.target_on_ilm(), c.target_on_ilm());
    }
}
