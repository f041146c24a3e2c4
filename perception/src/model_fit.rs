//! Whether the CAD needle model fits the needle the volume shows (SPEC §5 step 4): SR-ICP
//! (Eq. 3.3–3.13) fits the model's surface to the needle points whatever the model's diameter, so
//! a model of the wrong needle still converges — onto a tip misplaced along the axis. The
//! radius of the visible needle is measured from the points themselves instead: the points of
//! the model's constant-radius tip part, behind the bevel, projected onto the plane normal to the
//! fitted axis lie on an arc of the needle's true radius (the microscope side of the mantle), and
//! a circle fitted to them (centre and radius free) gives that radius with its standard error
//! from the fit's own residuals. The needle is wider than the model when the radius exceeds the
//! model's by more than the data resolve: three standard errors (the points' noise), plus their
//! RMS distance from the circle (deviations from a circle that are not independent noise bias
//! the radius by about that much), plus one voxel (their quantum).
//!
//! Only a wider needle is conclusive. What the OCT shows of the arc comes out of round toward a
//! smaller radius in ways a circle's residuals do not reveal: measured, the simulator's 30G at
//! half resolution +1…+10 µm over its 155 µm radius, but the perception crate's synthetic
//! volumes' 30G −31 µm and single volumes of the microcannula's 117.5 µm thin part down to
//! −48 µm. So a model thinner than the needle (a 30G under the microcannula's model) is caught,
//! one thicker than it is not.

use crate::shape::PosedNeedle;
use nalgebra::{Matrix3, Vector2, Vector3};

/// Fewest points on the arc for a radius.
const MIN_ARC_POINTS: usize = 30;
/// Gauss–Newton iterations of the geometric circle fit after the algebraic start.
const CIRCLE_ITERATIONS: usize = 8;
/// Standard errors of the measured radius beyond which it disagrees with the model's.
const RADIUS_SIGMAS: f64 = 3.0;

/// The visible needle's radius against the model's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RadiusCheck {
    /// Radius of the circle fitted to the arc (m).
    pub seen: f64,
    /// Its standard error (m), from the fit's residuals.
    pub sigma: f64,
    /// RMS distance of the points from the fitted circle (m).
    pub rms: f64,
    /// The model's radius there (m).
    pub model: f64,
    /// Largest excess of `seen` over `model` still taken as agreement (m).
    pub tolerance: f64,
    pub points: usize,
}

impl RadiusCheck {
    /// Whether the visible needle is no wider than the model (see the module docs).
    pub fn fits(&self) -> bool {
        self.seen - self.model <= self.tolerance
    }
}

/// The radius of the needle seen in `points` (frame O) against the radius of the posed model
/// `needle`'s tip part. Uses the points where the posed model's mantle is intact (behind the
/// bevel at their angle about the axis, by a radius more) and a diameter inside the tip part;
/// `voxel` is the points' quantum (m). `None` with too few points or a degenerate arc.
pub fn check_radius(points: &[Vector3<f64>], needle: &PosedNeedle, voxel: f64) -> Option<RadiusCheck> {
    let n = needle.pose.axis.try_normalize(1e-12)?;
    let (r_model, tan) = (needle.r_tip, needle.tan_bevel.max(1e-3));
    let e_t = needle.e_t;
    let side = n.cross(&e_t);
    let origin = needle.axis_origin;
    let arc: Vec<Vector2<f64>> = points
        .iter()
        .filter_map(|p| {
            let d = p - origin;
            let behind = -d.dot(&n);
            let q = Vector2::new(d.dot(&e_t), d.dot(&side));
            let cos = q.x / q.norm().max(1e-12);
            // The bevel cuts the mantle at angle θ up to r(1 − cos θ)/tan β behind the tip.
            let intact = behind >= r_model * (1.0 - cos) / tan + r_model;
            // A diameter short of the tip part's end, so a tip misplaced along the axis does not
            // bring a microcannula's taper into the arc.
            let in_tip_part = (needle.model.radius_at(behind + 2.0 * r_model) - r_model).abs() < 1e-9;
            (intact && in_tip_part).then_some(q)
        })
        .collect();
    if arc.len() < MIN_ARC_POINTS {
        return None;
    }
    let (seen, sigma, rms) = fit_circle(&arc)?;
    Some(RadiusCheck { seen, sigma, rms, model: r_model, tolerance: RADIUS_SIGMAS * sigma + rms + voxel, points: arc.len() })
}

/// Circle through 2-D points: the algebraic (Kåsa) fit refined by Gauss–Newton on the geometric
/// distances; (radius, its standard error, RMS residual). `None` when ill-conditioned.
fn fit_circle(points: &[Vector2<f64>]) -> Option<(f64, f64, f64)> {
    let mean = points.iter().sum::<Vector2<f64>>() / points.len() as f64;
    // Kåsa: x² + y² + D x + E y + F = 0, least squares in (D, E, F), about the mean.
    let (mut a, mut b) = (Matrix3::zeros(), Vector3::zeros());
    for p in points {
        let q = p - mean;
        let row = Vector3::new(q.x, q.y, 1.0);
        a += row * row.transpose();
        b -= row * q.norm_squared();
    }
    let s = a.lu().solve(&b)?;
    let mut c = Vector2::new(-s.x / 2.0, -s.y / 2.0);
    let mut r = (c.norm_squared() - s.z).max(0.0).sqrt();
    let mut cov = Matrix3::zeros();
    let mut sigma2 = f64::NAN;
    for _ in 0..CIRCLE_ITERATIONS {
        let (mut jtj, mut jtr, mut sum) = (Matrix3::zeros(), Vector3::zeros(), 0.0);
        for p in points {
            let d = (p - mean) - c;
            let dist = d.norm().max(1e-12);
            let res = dist - r;
            let j = Vector3::new(-d.x / dist, -d.y / dist, -1.0);
            jtj += j * j.transpose();
            jtr += j * res;
            sum += res * res;
        }
        let inv = jtj.try_inverse()?;
        let step = -(inv * jtr);
        c += Vector2::new(step.x, step.y);
        r += step.z;
        cov = inv;
        sigma2 = sum / (points.len() as f64 - 3.0).max(1.0);
        if step.norm() < 1e-10 {
            break;
        }
    }
    let dof = (points.len() as f64 - 3.0).max(1.0);
    let sigma_r = (sigma2 * cov[(2, 2)]).sqrt();
    let rms = (sigma2 * dof / points.len() as f64).sqrt();
    (r.is_finite() && r > 0.0 && sigma_r.is_finite()).then_some((r, sigma_r, rms))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shape::NeedlePose;
    use crate::NeedleModel;

    /// Points on the microscope side (±50° about `up`) of a cylinder of radius `r` about the
    /// line through `origin` along `n`, from 0.2 to 1.15 mm behind it, with a ±2 µm jitter.
    fn mantle(origin: Vector3<f64>, n: Vector3<f64>, up: Vector3<f64>, r: f64) -> Vec<Vector3<f64>> {
        let side = n.cross(&up);
        (0..400)
            .map(|k| {
                let behind = 0.2e-3 + (k / 20) as f64 * 50e-6;
                let angle = (-50.0 + (k % 20) as f64 * 5.0).to_radians();
                let jitter = if k % 3 == 0 {
                    2e-6
                } else if k % 3 == 1 {
                    -2e-6
                } else {
                    0.0
                };
                origin - n * behind + (up * angle.cos() + side * angle.sin()) * (r + jitter)
            })
            .collect()
    }

    #[test]
    fn the_radius_of_the_visible_needle_is_measured_and_a_wrong_model_refused() {
        let n = Vector3::new(0.0, -0.47, 0.88).normalize();
        let tip = Vector3::new(1.5e-3, 1.5e-3, 1.0e-3);
        // Bevel away from the microscope (roll π): the mantle's top line runs to the tip.
        let pose = NeedlePose { tip, axis: n, roll: std::f64::consts::PI };
        let thirty = PosedNeedle::new(&NeedleModel::builtin("30g").expect("30G"), pose);
        let points = mantle(thirty.axis_origin, n, thirty.e_t, 155e-6);
        let right = check_radius(&points, &thirty, 3.9e-6).expect("a radius");
        assert!((right.seen - 155e-6).abs() < 1e-6 && right.fits(), "{right:?}");
        let cannula = PosedNeedle::new(&NeedleModel::builtin("microcannula").expect("microcannula"), pose);
        let wrong = check_radius(&points, &cannula, 3.9e-6).expect("a radius");
        assert!(!wrong.fits(), "a 30G seen as the microcannula's 117.5 µm thin part: {wrong:?}");
        // A needle narrower than its model is not conclusive: the 30G's model on a 117.5 µm arc.
        let thin = mantle(thirty.axis_origin, n, thirty.e_t, 117.5e-6);
        let narrower = check_radius(&thin, &thirty, 3.9e-6).expect("a radius");
        assert!((narrower.seen - 117.5e-6).abs() < 1e-6 && narrower.fits(), "{narrower:?}");
        assert!(check_radius(&points[..10], &thirty, 3.9e-6).is_none());
    }
}
