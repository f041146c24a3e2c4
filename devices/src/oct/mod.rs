//! The simulated OCT engine of SPEC §3: renders C-scans of the simulated eye and needle (or of a
//! flat glass slide for distortion calibration) into [`perception::Volume`]s with ground truth.
//!
//! Why a renderer and not a table of pictures: every perception stage (SPEC §5) and the
//! workflow's closed-loop insertion need volumes whose truth is known exactly, at any needle
//! pose, with the artefacts the thesis fights against — speckle, the needle's shadow, the
//! mirror ghost where the needle leaves the imaging range (Fig. 3.1b, Eq. 3.1), the low contrast
//! of a needle inside the retina (Fig. 5.3b), the ILM indentation before puncture, the bending of
//! the 41G needle (Ch. 6) and the fan-beam distortion of the galvanometer scanner (Eq. 4.1,
//! Table 4.1).
//!
//! Frame O (SPEC §1): origin at the centre of voxel (0,0,0), +x along the A-scans of a B-scan
//! (fast axis), +y along the B-scan index (slow axis), +z along depth away from the microscope.
//! A voxel `(ix, iy, iz)` of the *raw* volume is the raw position `(ix·dx, iy·dy, iz·dz)`; with
//! the galvanometer distortion switched off that is also its true position, with it on the true
//! position is Eq. 4.1 of the raw one ([`GalvoDistortion::true_from_raw`]). Ground truth is
//! always in true (undistorted) O coordinates.
//!
//! Rendering works per A-scan: each A-scan is a straight ray in true space (also under Eq. 4.1,
//! see [`GalvoDistortion`]), intersected analytically with the layered retina and the needle;
//! speckle and noise are seeded per B-scan so rayon's scheduling order never changes a byte.
//!
//! ```
//! use devices::oct::{render, NeedleState, OctResolution, OctScanner, RenderOptions, SCAN_RANGE_3MM};
//! use devices::{EyeModel, EyeParams};
//! use nalgebra::Vector3;
//! use perception::NeedleModel;
//!
//! let eye = EyeModel::new(EyeParams::builtin(), 1);
//! let scanner = OctScanner::centred_on_retina(&eye, OctResolution::Quarter.dims(), SCAN_RANGE_3MM)?;
//! // A 30G needle 200 µm above the target, descending at 25° along the B-scans (frame W).
//! let tip = eye.target_on_ilm() + Vector3::new(0.0, 0.0, 200e-6);
//! let axis = Vector3::new(25f64.to_radians().cos(), 0.0, -25f64.to_radians().sin());
//! let needle = NeedleModel::builtin("30g").expect("built-in model");
//! let volume = render(&eye, &needle, Some(&NeedleState::new(tip, axis, 0.0)), &scanner, &RenderOptions::default(), 7)?;
//! let truth = volume.meta.ground_truth.expect("a needle was rendered");
//! assert!(truth.needle_visible && truth.depth < 0.0);
//! assert_eq!(volume.meta.acquisition_time, 128.0 * 32.0 / 27_000.0);
//! # Ok::<(), devices::oct::OctError>(())
//! ```

mod galvo;
mod needle_geometry;
mod randomized;
mod render;
mod retina;
mod scanner;
mod slide;
mod speckle;

#[cfg(test)]
mod tests;

pub use galvo::{AScanRay, GalvoDistortion};
pub use needle_geometry::{bent_tip, bent_tip_in_tissue, needle_contact, NeedleBend, NeedleContact, NeedleGeometry, NeedleHit, NeedleState};
pub use randomized::{InTissueDraw, RandomizedRanges, RandomizedVolume, VolumeKind, DEFAULT_RANDOMIZED_TOML};
pub use render::{ilm_z_in_o, render, render_glass_slide, GreyNoise, NoiseSettings, NoiseTail, OctFault, RenderOptions};
pub use retina::{RetinalLayer, TissueAppearance};
pub use scanner::{OctResolution, OctScanner, A_SCAN_RATE_HZ, SCAN_RANGE_3MM, SCAN_RANGE_4MM};
pub use slide::{GlassSlide, SlideOrientation};
pub use speckle::{SpeckleGrain, MAX_AXIAL_TAPS};

/// Why an OCT scanner configuration, a scene or a render request was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OctError {
    #[error("volume dimensions {dims:?} invalid: {reason}")]
    InvalidDims { dims: [usize; 3], reason: String },
    #[error("`{name}` = {value}: {reason}")]
    InvalidParameter { name: &'static str, value: f64, reason: String },
    #[error("{what} must be finite")]
    NonFinite { what: &'static str },
    #[error("needle axis must be a non-zero finite vector")]
    ZeroNeedleAxis,
}

/// Range check shared by the configuration types of this module.
pub(crate) fn check_range(name: &'static str, value: f64, min: f64, max: f64, unit: &str) -> Result<(), OctError> {
    if value.is_finite() && value >= min && value <= max {
        Ok(())
    } else {
        Err(OctError::InvalidParameter { name, value, reason: format!("must be in [{min}, {max}] {unit}").trim_end().to_string() })
    }
}
