//! The flat glass slide of the distortion calibration (thesis §4.3.1: a 26 × 76 × 1 mm slide with
//! ±3 µm flatness error, Brand GmbH; SPEC §5.1 fits circles to its top surface per B-scan).

use super::{check_range, OctError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A glass slide lying across the field, described in true frame O.
#[derive(Debug, Clone, PartialEq)]
pub struct GlassSlide {
    /// (width, length, thickness) in metres: 26 × 76 × 1 mm; the long side runs along O.y.
    pub size: [f64; 3],
    /// Depth of the top surface at the lateral centre of the field (true O z, m).
    pub top_depth: f64,
    /// Tilt of the top surface: dz/dx and dz/dy.
    pub tilt: [f64; 2],
    /// Peak deviation from flat (m): the ±3 µm of the thesis.
    pub flatness: f64,
    /// Seed of the (smooth) flatness error.
    pub seed: u64,
    /// How the slide is placed (the reversal calibration scans all four).
    pub orientation: SlideOrientation,
}

/// Placement of the slide on the stage, about the field centre. Turning the slide over shows the
/// other face; the slide is modelled as a plate of uniform thickness whose form error is a
/// bending, so the face-down form is the face-up one mirrored and inverted in z.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SlideOrientation {
    #[default]
    AsPlaced,
    /// Turned 180° about O.z: (x, y) → (−x, −y).
    Rotated180,
    /// Turned over about the O.y axis: x → −x, form inverted.
    FlippedAboutY,
    /// Turned over about the O.x axis: y → −y, form inverted.
    FlippedAboutX,
}

impl SlideOrientation {
    /// The four reversal orientations in the order `calibrate_distortion_reversal` expects.
    pub const REVERSAL: [SlideOrientation; 4] =
        [SlideOrientation::AsPlaced, SlideOrientation::Rotated180, SlideOrientation::FlippedAboutY, SlideOrientation::FlippedAboutX];

    /// (x sign, y sign, form sign) of the slide's own coordinates at a field point.
    fn signs(self) -> (f64, f64, f64) {
        match self {
            SlideOrientation::AsPlaced => (1.0, 1.0, 1.0),
            SlideOrientation::Rotated180 => (-1.0, -1.0, 1.0),
            SlideOrientation::FlippedAboutY => (-1.0, 1.0, -1.0),
            SlideOrientation::FlippedAboutX => (1.0, -1.0, -1.0),
        }
    }
}

impl Default for GlassSlide {
    fn default() -> Self {
        Self { size: [26e-3, 76e-3, 1e-3], top_depth: 0.3e-3, tilt: [0.0, 0.0], flatness: 3e-6, seed: 0, orientation: SlideOrientation::AsPlaced }
    }
}

/// The slide reduced to what the renderer evaluates per A-scan.
#[derive(Debug, Clone)]
pub(crate) struct SlideSurface {
    pub centre: [f64; 2],
    pub half_size: [f64; 2],
    pub top_depth: f64,
    pub tilt: [f64; 2],
    pub thickness: f64,
    /// Waviness: amplitude, wave numbers (x, y) and phase of three low-frequency components.
    waves: [(f64, f64, f64, f64); 3],
    orientation: SlideOrientation,
}

impl GlassSlide {
    pub fn validate(&self) -> Result<(), OctError> {
        check_range("slide.width", self.size[0], 1e-3, 0.2, "m")?;
        check_range("slide.length", self.size[1], 1e-3, 0.2, "m")?;
        check_range("slide.thickness", self.size[2], 0.05e-3, 5e-3, "m")?;
        check_range("slide.top_depth", self.top_depth, -5e-3, 10e-3, "m")?;
        check_range("slide.tilt.x", self.tilt[0], -0.5, 0.5, "")?;
        check_range("slide.tilt.y", self.tilt[1], -0.5, 0.5, "")?;
        check_range("slide.flatness", self.flatness, 0.0, 50e-6, "m")
    }

    pub(crate) fn surface(&self, field_centre: [f64; 2]) -> SlideSurface {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x736c_6964_6521);
        // Three smooth undulations with wavelengths of 3–20 mm; amplitudes sum to `flatness`.
        let waves = [0.5, 0.3, 0.2].map(|share| {
            let wavelength = rng.gen_range(3e-3..20e-3);
            let angle: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
            let k = std::f64::consts::TAU / wavelength;
            (share * self.flatness, k * angle.cos(), k * angle.sin(), rng.gen_range(0.0..std::f64::consts::TAU))
        });
        SlideSurface {
            centre: field_centre,
            half_size: [self.size[0] / 2.0, self.size[1] / 2.0],
            top_depth: self.top_depth,
            tilt: self.tilt,
            thickness: self.size[2],
            waves,
            orientation: self.orientation,
        }
    }
}

impl SlideSurface {
    /// True depth of the top surface at true lateral (x, y), or None off the slide.
    pub fn top_at(&self, x: f64, y: f64) -> Option<f64> {
        let (dx, dy) = (x - self.centre[0], y - self.centre[1]);
        if dx.abs() > self.half_size[0] || dy.abs() > self.half_size[1] {
            return None;
        }
        // The form is the slide's own: evaluated in its coordinates, inverted when face down.
        let (mx, my, mz) = self.orientation.signs();
        let (u, v) = (mx * dx, my * dy);
        let wave: f64 = mz * self.waves.iter().map(|(a, kx, ky, phase)| a * (kx * u + ky * v + phase).sin()).sum::<f64>();
        Some(self.top_depth + self.tilt[0] * dx + self.tilt[1] * dy + wave)
    }
}
