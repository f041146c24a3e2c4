//! The needle's solid shape from its `NeedleModel` ("CAD model"), posed in frame O: used by SR-ICP
//! (as the closest-point correspondences of Eq. 3.6 with an infinitely dense CAD cloud) and by the
//! synthetic test fixture.
//!
//! Conventions (frame O, metres):
//! - `axis` is the unit needle axis, base → tip.
//! - The tip lies on the rim of the bevelled (thin) part: `tip = A0 + r_tip·e_t`, where `A0` is the
//!   axis point at the tip's axial position and `e_t` the unit radial direction of the tip
//!   (Eq. 3.13: t_c = (d/2, 0, 0); Eq. 5.1: T0 = (d1/2, 0, d1/(2 tan β))).
//! - Roll φ turns `e_t` about the axis from `e_0`, the direction of +z (away from the microscope)
//!   projected perpendicular to the axis: φ = 0 puts the tip underneath and the bevel face up,
//!   towards the microscope (the thesis's "bevel upwards", §5.4.1).
//! - The bevel plane contains the tip and the direction `axis × e_t`, and makes the bevel angle β
//!   with the axis: behind the tip plane by `s`, a point at radial offset `q_t` along `e_t` is in the
//!   solid when `s·tan β + q_t − r_tip ≥ 0`.

use crate::needle::{NeedleKind, NeedleModel};
use nalgebra::Vector3;

/// A rigid needle pose (6 DOF: tip, axis direction, roll).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedlePose {
    pub tip: Vector3<f64>,
    /// Unit axis, base → tip.
    pub axis: Vector3<f64>,
    /// Roll about the axis (rad), see the module doc.
    pub roll: f64,
}

/// The roll reference `e_0`: +z projected perpendicular to the axis.
pub fn roll_reference(axis: &Vector3<f64>) -> Vector3<f64> {
    let z = Vector3::z();
    let e0 = z - axis * axis.dot(&z);
    if e0.norm() > 1e-6 {
        e0.normalize()
    } else {
        let x = Vector3::x();
        (x - axis * axis.dot(&x)).normalize()
    }
}

/// Unit radial direction of the tip for a given axis and roll.
pub fn tip_direction(axis: &Vector3<f64>, roll: f64) -> Vector3<f64> {
    let e0 = roll_reference(axis);
    let e1 = axis.cross(&e0);
    e0 * roll.cos() + e1 * roll.sin()
}

/// Roll of a radial direction (inverse of [`tip_direction`]).
pub fn roll_of(axis: &Vector3<f64>, radial: &Vector3<f64>) -> f64 {
    let e0 = roll_reference(axis);
    let e1 = axis.cross(&e0);
    radial.dot(&e1).atan2(radial.dot(&e0))
}

/// A needle model prepared for fast signed-distance evaluation at a pose.
#[derive(Debug, Clone)]
pub struct PosedNeedle {
    pub pose: NeedlePose,
    /// Axis point at the tip's axial position.
    pub axis_origin: Vector3<f64>,
    pub e_t: Vector3<f64>,
    pub r_tip: f64,
    pub tan_bevel: f64,
    pub cos_bevel: f64,
    pub model: NeedleModel,
    /// Largest radius slope (for a safe distance bound over the taper).
    lipschitz: f64,
    /// Length of the needle behind the tip that exists (m).
    pub length: f64,
}

impl PosedNeedle {
    pub fn new(model: &NeedleModel, pose: NeedlePose) -> Self {
        let axis = pose.axis.normalize();
        let e_t = tip_direction(&axis, pose.roll);
        let r_tip = model.tip_diameter() / 2.0;
        let bevel = model.bevel_deg.to_radians();
        let lipschitz = match model.kind {
            NeedleKind::Microcannula => {
                let taper = model.taper_length.unwrap_or(0.5e-3);
                let slope = (model.diameter - model.tip_diameter()) / 2.0 / taper;
                (1.0 + slope * slope).sqrt()
            }
            _ => 1.0,
        };
        Self {
            pose: NeedlePose { axis, ..pose },
            axis_origin: pose.tip - e_t * r_tip,
            e_t,
            r_tip,
            tan_bevel: bevel.tan(),
            cos_bevel: bevel.cos(),
            model: model.clone(),
            lipschitz,
            length: 40e-3,
        }
    }

    /// Approximate signed distance to the needle surface (negative inside): the larger of the
    /// distances to the mantle and to the bevel plane — exact on the surface, a lower bound
    /// outside (after dividing by the taper's Lipschitz factor).
    #[inline]
    pub fn signed_distance(&self, p: &Vector3<f64>) -> f64 {
        let rel = p - self.axis_origin;
        let along = rel.dot(&self.pose.axis);
        let s = -along; // distance behind the tip plane
        let radial = rel - self.pose.axis * along;
        let q_t = radial.dot(&self.e_t);
        let radius = self.model.radius_at(s.max(0.0));
        let d_mantle = (radial.norm() - radius) / self.lipschitz;
        let d_bevel = -(s * self.tan_bevel + q_t - self.r_tip) * self.cos_bevel;
        let d_back = s - self.length;
        d_mantle.max(d_bevel).max(d_back)
    }

    /// First point along the ray `origin + t·direction` (t ≥ 0, `direction` unit) inside the solid,
    /// by sphere tracing then bisection to `tolerance` (m). None if the ray misses within `t_max`.
    pub fn first_hit(&self, origin: &Vector3<f64>, direction: &Vector3<f64>, t_max: f64, tolerance: f64) -> Option<f64> {
        let mut t = 0.0;
        let mut prev = 0.0;
        let min_step = tolerance.max(1e-7);
        while t <= t_max {
            let d = self.signed_distance(&(origin + direction * t));
            if d <= 0.0 {
                let (mut lo, mut hi) = (prev, t);
                while hi - lo > tolerance {
                    let mid = 0.5 * (lo + hi);
                    if self.signed_distance(&(origin + direction * mid)) <= 0.0 {
                        hi = mid;
                    } else {
                        lo = mid;
                    }
                }
                return Some(hi);
            }
            prev = t;
            t += (d * 0.9).max(min_step);
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tip_is_on_the_surface_and_roll_round_trips() {
        let model = NeedleModel::builtin("30g").unwrap();
        let axis = Vector3::new(0.1, -0.95, 0.3).normalize();
        for roll in [-1.0, 0.0, 0.7, 2.5] {
            let p = PosedNeedle::new(&model, NeedlePose { tip: Vector3::new(1e-3, 1e-3, 0.5e-3), axis, roll });
            assert!(p.signed_distance(&p.pose.tip).abs() < 1e-12);
            assert!((roll_of(&axis, &p.e_t) - roll).abs() < 1e-12);
            // A point just behind the tip along the axis, inside the cylinder, is inside.
            let inside = p.axis_origin - axis * 2e-3;
            assert!(p.signed_distance(&inside) < 0.0);
            // The tip is the most forward point of the solid.
            assert!(p.signed_distance(&(p.pose.tip + axis * 1e-6)) > 0.0);
        }
    }
}
