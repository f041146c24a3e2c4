//! Galvanometer fan-beam distortion (thesis §4.3.1, Eq. 4.1, Table 4.1).
//!
//! Model (Van der Jeught et al., the thesis's ref. [91]): each scan mirror deflects the beam
//! about a virtual pivot; the raw image plots the scan angle along x (y) and the optical path
//! length from the pivot along z, as if the beams were parallel. A raw voxel `(x, y, z)` is
//! therefore a point in polar coordinates about the pivots, and Eq. 4.1 converts it to the true
//! position `(x', y', z')`:
//!
//! ```text
//! R_x = z + z_xc,        θ = (x − x_c) / z_xc,   x' = R_x sin θ + x_c,   z* = R_x cos θ − z_xc
//! R_y = z* + z_yc,       φ = (y − y_c) / z_yc,   y' = R_y sin φ + y_c,   z' = R_y cos φ − z_yc
//! ```
//!
//! The pivots lie `z_xc` and `z_yc` on the microscope side of the z = 0 plane of O (the thesis's
//! Table 4.1 gives their magnitudes, 151.563 mm and 428.541 mm, as the centres of the circles
//! fitted to a flat slide in the raw image, which sit that far *below* the slide); θ is the arc
//! length at radius `z_xc` so the centre of the field keeps its scale. A flat surface at true
//! depth `c` appears in the raw image as an arch whose edges are deeper by ≈ Δx²/(2·z_xc)
//! (≈ 7.4 µm at the edge of a 3 mm field): the "curved flat surface" of thesis Fig. 4.3. Fitting a
//! circle to it per B-scan and averaging the centres recovers `(x_c, c + z_xc)`, the calibration
//! of SPEC §5.1.
//!
//! Because both stages are linear in z for a fixed (x, y), every A-scan is a straight ray in true
//! space with unit direction `(sin θ, cos θ sin φ, cos θ cos φ)` and the raw depth is the path
//! length along it — which is what lets the renderer intersect analytically.

use nalgebra::Vector3;
use perception::Distortion;

/// Eq. 4.1 with pivots `params` (metres, frame O).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GalvoDistortion {
    pub params: Distortion,
}

/// One A-scan in true frame-O coordinates: the point at raw depth `z` is `origin + z·direction`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AScanRay {
    pub origin: Vector3<f64>,
    /// Unit direction (path length = raw depth).
    pub direction: Vector3<f64>,
}

impl AScanRay {
    /// The straight A-scan of an undistorted scanner at raw lateral position (x, y).
    pub fn straight(x: f64, y: f64) -> Self {
        Self { origin: Vector3::new(x, y, 0.0), direction: Vector3::new(0.0, 0.0, 1.0) }
    }

    pub fn at(&self, z: f64) -> Vector3<f64> {
        self.origin + self.direction * z
    }
}

impl GalvoDistortion {
    /// Table 4.1 of the thesis.
    pub const THESIS: GalvoDistortion = GalvoDistortion { params: Distortion::THESIS };

    pub fn new(params: Distortion) -> Self {
        Self { params }
    }

    /// Table 4.1 was calibrated on the 3 × 3 mm field; for another field keep the pivots at the
    /// same place relative to the field centre (the galvanometers do not move when the range
    /// changes, the field grows about its centre).
    pub fn thesis_for_field(scan_range: [f64; 3]) -> Self {
        let p = Distortion::THESIS;
        Self { params: Distortion { x_c: p.x_c + (scan_range[0] - 3e-3) / 2.0, y_c: p.y_c + (scan_range[1] - 3e-3) / 2.0, ..p } }
    }

    /// Eq. 4.1: true position of the raw voxel position `raw` (frame O, metres). This is the
    /// distortion *correction* a perception stage applies.
    pub fn true_from_raw(&self, raw: &Vector3<f64>) -> Vector3<f64> {
        let Distortion { x_c, z_xc, y_c, z_yc } = self.params;
        let r_x = raw.z + z_xc;
        let theta = (raw.x - x_c) / z_xc;
        let x_true = r_x * theta.sin() + x_c;
        let z_star = r_x * theta.cos() - z_xc;
        let r_y = z_star + z_yc;
        let phi = (raw.y - y_c) / z_yc;
        Vector3::new(x_true, r_y * phi.sin() + y_c, r_y * phi.cos() - z_yc)
    }

    /// Inverse of Eq. 4.1: where a true point (frame O) appears in the raw volume. This is the
    /// forward model of the imaging, used to predict where a known object shows up.
    pub fn raw_from_true(&self, p: &Vector3<f64>) -> Vector3<f64> {
        let Distortion { x_c, z_xc, y_c, z_yc } = self.params;
        let (dy, hy) = (p.y - y_c, p.z + z_yc);
        let phi = dy.atan2(hy);
        let r_y = (dy * dy + hy * hy).sqrt();
        let y_raw = y_c + z_yc * phi;
        let z_star = r_y - z_yc;
        let (dx, hx) = (p.x - x_c, z_star + z_xc);
        let theta = dx.atan2(hx);
        let r_x = (dx * dx + hx * hx).sqrt();
        Vector3::new(x_c + z_xc * theta, y_raw, r_x - z_xc)
    }

    /// The A-scan at raw lateral position (x, y) as a straight ray in true coordinates.
    pub fn ray(&self, x: f64, y: f64) -> AScanRay {
        let Distortion { x_c, z_xc, y_c, z_yc } = self.params;
        let theta = (x - x_c) / z_xc;
        let phi = (y - y_c) / z_yc;
        let origin = self.true_from_raw(&Vector3::new(x, y, 0.0));
        let direction = Vector3::new(theta.sin(), theta.cos() * phi.sin(), theta.cos() * phi.cos());
        AScanRay { origin, direction }
    }
}

/// The ray of A-scan (x, y) with or without distortion.
pub(crate) fn a_scan_ray(distortion: Option<&GalvoDistortion>, x: f64, y: f64) -> AScanRay {
    match distortion {
        Some(g) => g.ray(x, y),
        None => AScanRay::straight(x, y),
    }
}
