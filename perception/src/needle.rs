//! Needle models of `specs/needles/*.toml` (SPEC §3): the "CAD" geometry that the simulator
//! renders and that SR-ICP and the needle calibration fit against.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NeedleKind {
    /// One diameter to the bevelled tip (30G).
    Straight,
    /// Main body, conical taper, thin part (Ch. 5).
    Microcannula,
    /// Thin flexible part that bends in tissue (Ch. 6).
    Flexible,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NeedleModel {
    pub name: String,
    pub kind: NeedleKind,
    /// Outer diameter of the main body (m).
    pub diameter: f64,
    /// Thin part diameter (m); microcannula only.
    #[serde(default)]
    pub thin_diameter: Option<f64>,
    /// Length of the thin (or flexible) part (m).
    #[serde(default)]
    pub thin_length: Option<f64>,
    /// Length of the conical transition (m); microcannula only.
    #[serde(default)]
    pub taper_length: Option<f64>,
    /// E·I of the flexible part (N m²); flexible only.
    #[serde(default)]
    pub flexural_rigidity: Option<f64>,
    pub bevel_deg: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum NeedleError {
    #[error("{file}: cannot read: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: {message}")]
    Parse { file: PathBuf, message: String },
    #[error("{file}: `{key}` = {value}: {reason}")]
    Invalid { file: PathBuf, key: String, value: String, reason: String },
}

pub const BUILTIN_NEEDLES: [(&str, &str); 3] = [
    ("30g", include_str!("../../specs/needles/30g.toml")),
    ("microcannula", include_str!("../../specs/needles/microcannula.toml")),
    ("41g", include_str!("../../specs/needles/41g.toml")),
];

impl NeedleModel {
    pub fn load(path: &Path) -> Result<Self, NeedleError> {
        let text = std::fs::read_to_string(path).map_err(|source| NeedleError::Io { file: path.to_path_buf(), source })?;
        Self::from_toml_str(path, &text)
    }

    pub fn from_toml_str(path: &Path, text: &str) -> Result<Self, NeedleError> {
        let model: NeedleModel =
            toml::from_str(text).map_err(|e| NeedleError::Parse { file: path.to_path_buf(), message: e.to_string().trim_end().replace('\n', " ") })?;
        model.validate(path)?;
        Ok(model)
    }

    /// A built-in model by name ("30g", "microcannula", "41g").
    pub fn builtin(name: &str) -> Option<Self> {
        BUILTIN_NEEDLES.iter().find(|(n, _)| *n == name).map(|(n, text)| {
            Self::from_toml_str(Path::new(&format!("specs/needles/{n}.toml")), text).expect("embedded needle models are valid (checked by tests)")
        })
    }

    fn validate(&self, path: &Path) -> Result<(), NeedleError> {
        let invalid = |key: &str, value: f64, reason: &str| NeedleError::Invalid {
            file: path.to_path_buf(),
            key: key.into(),
            value: value.to_string(),
            reason: reason.into(),
        };
        let check = |key: &str, value: f64, lo: f64, hi: f64| {
            if value.is_finite() && value > lo && value <= hi {
                Ok(())
            } else {
                Err(invalid(key, value, &format!("must be in ({lo}, {hi}]")))
            }
        };
        check("diameter", self.diameter, 0.0, 2e-3)?;
        check("bevel_deg", self.bevel_deg, 0.0, 90.0)?;
        match self.kind {
            NeedleKind::Straight => {}
            NeedleKind::Microcannula => {
                let thin = self.thin_diameter.ok_or_else(|| invalid("thin_diameter", f64::NAN, "required for a microcannula"))?;
                check("thin_diameter", thin, 0.0, self.diameter)?;
                check("thin_length", self.thin_length.ok_or_else(|| invalid("thin_length", f64::NAN, "required for a microcannula"))?, 0.0, 20e-3)?;
                check("taper_length", self.taper_length.unwrap_or(0.5e-3), 0.0, 5e-3)?;
            }
            NeedleKind::Flexible => {
                check("thin_length", self.thin_length.ok_or_else(|| invalid("thin_length", f64::NAN, "required for a flexible needle"))?, 0.0, 20e-3)?;
                check(
                    "flexural_rigidity",
                    self.flexural_rigidity.ok_or_else(|| invalid("flexural_rigidity", f64::NAN, "required for a flexible needle"))?,
                    0.0,
                    1.0,
                )?;
            }
        }
        Ok(())
    }

    /// Diameter of the part that enters the retina (the thin part where there is one).
    pub fn tip_diameter(&self) -> f64 {
        match self.kind {
            NeedleKind::Microcannula => self.thin_diameter.unwrap_or(self.diameter),
            _ => self.diameter,
        }
    }

    /// Length (m) of the bevel along the axis, d / tan β with d the tip part's diameter (β
    /// floored so that a flat bevel stays finite): behind it a section is the whole tube.
    pub fn bevel_length(&self) -> f64 {
        self.tip_diameter() / self.bevel_deg.to_radians().tan().max(1e-3)
    }

    /// Outer radius at distance `u` behind the tip along the axis (m), ignoring the bevel.
    pub fn radius_at(&self, u: f64) -> f64 {
        match self.kind {
            NeedleKind::Microcannula => {
                let thin = self.thin_diameter.unwrap_or(self.diameter) / 2.0;
                let body = self.diameter / 2.0;
                let l = self.thin_length.unwrap_or(0.0);
                let taper = self.taper_length.unwrap_or(0.5e-3);
                if u <= l {
                    thin
                } else if u <= l + taper {
                    thin + (body - thin) * (u - l) / taper
                } else {
                    body
                }
            }
            _ => self.diameter / 2.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_models_load() {
        for (name, _) in BUILTIN_NEEDLES {
            let m = NeedleModel::builtin(name).unwrap();
            assert_eq!(m.name, name);
        }
        let mc = NeedleModel::builtin("microcannula").unwrap();
        assert!((mc.radius_at(0.0) - 0.1175e-3).abs() < 1e-12);
        assert!((mc.radius_at(10e-3) - 0.454e-3).abs() < 1e-12);
    }

    #[test]
    fn microcannula_without_thin_part_is_rejected() {
        let err = NeedleModel::from_toml_str(Path::new("x.toml"), "name='m'\nkind='microcannula'\ndiameter=0.9e-3\nbevel_deg=15.0\n").unwrap_err();
        assert!(err.to_string().contains("thin_diameter"), "{err}");
    }
}
