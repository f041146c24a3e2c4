//! The tip-end silhouette fit: where along its axis the needle's tip lies, from the lateral
//! extents of its top surface in the B-scans that cut the tip end ([`fit_tip_end`]).

use super::pose_from;
use crate::geometry::Line3;
use crate::needle::NeedleModel;
use crate::shape::{roll_reference, NeedlePose, PosedNeedle};
use nalgebra::Vector3;
use rayon::prelude::*;

/// What one B-scan near the tip shows of the needle from above: the true-frame y of the B-scan
/// and the lateral extent `(x_min, x_max)` of the needle's top surface in it, `None` when the
/// B-scan shows no needle there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SectionObservation {
    pub y: f64,
    pub extent: Option<(f64, f64)>,
}

/// The tip-end silhouette fit (after SR-ICP) and its result.
#[derive(Debug, Clone, PartialEq)]
pub struct TipEndFit {
    pub pose: NeedlePose,
    /// Shift along the axis from the visual tip's projection p_v and roll (as in Eq. 3.8).
    pub shift: f64,
    pub roll: f64,
    /// RMS lateral mismatch per B-scan edge (m).
    pub rms: f64,
    pub sections: usize,
}

/// Which part of a needle section's top the OCT shows. The metal returns the beam only where its
/// surface faces the microscope closely enough: the round mantle's flanks are too oblique, and
/// so is a bevel face turned away, while a bevel face turned toward the microscope shows across
/// its whole chord, however far from the axis it reaches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Visibility {
    /// The least cosine between a surface's outward normal and the direction to the microscope
    /// (−z) at which the surface is seen.
    pub min_facing: f64,
}

impl Visibility {
    /// All of the section: its whole lateral extent.
    pub const WHOLE: Visibility = Visibility { min_facing: f64::NEG_INFINITY };

    /// The visibility under which the mantle of a needle of radius `r` along `axis` shows
    /// `half_width` either side of the section's centre in a B-scan — the half-width seen far
    /// behind the tip, where the section is the full cylinder. The mantle's normals within α of
    /// its most upward one (facing F = √(1 − n_z²)) cover a lateral half-extent H(α) that grows
    /// with α; α is found by bisection, and the facing there is F·cos α. A half-width at least
    /// that of the whole upper mantle (α = 90°) sees all of the upper boundary.
    pub fn from_half_width(axis: &Vector3<f64>, r: f64, half_width: f64) -> Self {
        let n = axis.normalize();
        let up = -Vector3::z();
        let Some(u_top) = (up - n * n.dot(&up)).try_normalize(1e-9) else { return Self::WHOLE };
        if n.y.abs() < 0.05 {
            return Self::WHOLE;
        }
        let w = n.cross(&u_top);
        let offset = |u: &Vector3<f64>| r * (u.x - n.x * u.y / n.y);
        let (a, b) = (offset(&u_top), offset(&w));
        // Half the lateral extent of the arc |φ| ≤ α of a·cos φ + b·sin φ: its extremes are at
        // the arc's ends or where the derivative vanishes inside it.
        let half_extent = |alpha: f64| {
            let stationary = b.atan2(a);
            let candidates = [alpha, -alpha, stationary, stationary + std::f64::consts::PI, stationary - std::f64::consts::PI];
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for phi in candidates.into_iter().filter(|phi| phi.abs() <= alpha) {
                let x = a * phi.cos() + b * phi.sin();
                lo = lo.min(x);
                hi = hi.max(x);
            }
            0.5 * (hi - lo)
        };
        let facing_top = u_top.dot(&up);
        let right_angle = std::f64::consts::FRAC_PI_2;
        if half_width >= half_extent(right_angle) {
            return Visibility { min_facing: 0.0 };
        }
        let (mut lo, mut hi) = (0.0, right_angle);
        for _ in 0..48 {
            let mid = 0.5 * (lo + hi);
            if half_extent(mid) < half_width {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        Visibility { min_facing: facing_top * (0.5 * (lo + hi)).cos() }
    }

    fn sees(&self, facing: f64) -> bool {
        facing >= self.min_facing - 1e-12
    }
}

/// The points (cos θ, sin θ) of the unit circle with p + q·cos θ + s·sin θ = 0 (none, or two
/// that may coincide).
fn sinusoid_roots(p: f64, q: f64, s: f64) -> [Option<(f64, f64)>; 2] {
    let r2 = q * q + s * s;
    if r2 < 1e-300 || p * p > r2 {
        return [None, None];
    }
    let k = (r2 - p * p).sqrt();
    [Some(((-p * q + s * k) / r2, (-p * s - q * k) / r2)), Some(((-p * q - s * k) / r2, (-p * s + q * k) / r2))]
}

/// What the sections of the bevelled tip part depend on: the unit axis `n` (base → tip), the
/// axis point at the tip's axial position, the tip's radial direction e_t, the radius and tan β.
#[derive(Debug, Clone, Copy)]
struct TipPart {
    n: Vector3<f64>,
    origin: Vector3<f64>,
    e_t: Vector3<f64>,
    r: f64,
    tan_bevel: f64,
}

impl TipPart {
    fn of(needle: &PosedNeedle) -> Self {
        Self { n: needle.pose.axis, origin: needle.axis_origin, e_t: needle.e_t, r: needle.r_tip, tan_bevel: needle.tan_bevel }
    }

    /// The axis's crossing of the plane y = c.
    fn centre_x(&self, c: f64) -> f64 {
        self.origin.x - self.n.x * (self.origin.y - c) / self.n.y
    }

    /// See [`visible_section_extent`].
    fn visible_extent(&self, c: f64, visibility: Visibility) -> Option<(f64, f64)> {
        let TipPart { n, origin, e_t: a, r, tan_bevel: tan } = *self;
        if n.y.abs() < 0.05 {
            return None;
        }
        let b = n.cross(&a);
        // Boundary point at angle θ: origin − n·t + r(cos θ·a + sin θ·b), with t from y = c; it
        // is in the solid when s·tan β + q_t − r ≥ 0 (s = t behind the tip plane, q_t = r cos θ).
        let (ty0, tya, tyb) = ((origin.y - c) / n.y, r * a.y / n.y, r * b.y / n.y);
        let (xa, xb) = (r * a.x - n.x * tya, r * b.x - n.x * tyb);
        let x0 = origin.x - n.x * ty0;
        let (g0, gc, gs) = (ty0 * tan - r, tya * tan + r, tyb * tan);
        let in_solid = |(cos, sin): (f64, f64)| g0 + gc * cos + gs * sin >= -1e-12 * r;
        let mantle_facing = |(cos, sin): (f64, f64)| -(a.z * cos + b.z * sin);
        // The bevel face's outward normal is (n·tan β − e_t)·cos β.
        let bevel_seen = visibility.sees((a.z - n.z * tan) / (1.0 + tan * tan).sqrt());
        let chord_ends = sinusoid_roots(g0, gc, gs);
        let facing_limits = if visibility.min_facing.is_finite() { sinusoid_roots(-visibility.min_facing, -a.z, -b.z) } else { [None, None] };
        let h = xa.hypot(xb).max(1e-300);
        let stationary = [Some((xa / h, xb / h)), Some((-xa / h, -xb / h))];
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        let mut include = |(cos, sin): (f64, f64)| {
            let x = x0 + xa * cos + xb * sin;
            lo = lo.min(x);
            hi = hi.max(x);
        };
        for point in chord_ends.into_iter().chain(facing_limits).chain(stationary).flatten() {
            if in_solid(point) && visibility.sees(mantle_facing(point)) {
                include(point);
            }
        }
        if bevel_seen {
            chord_ends.into_iter().flatten().for_each(&mut include);
        }
        (lo <= hi).then_some((lo, hi))
    }

    /// See [`silhouette_cost`].
    fn silhouette_cost(&self, observations: &[SectionObservation], min_width: f64, visibility: Visibility) -> f64 {
        let mut sum = 0.0;
        for o in observations {
            sum += match (o.extent, self.visible_extent(o.y, visibility)) {
                (Some((ol, oh)), Some((ml, mh))) => (ol - ml).powi(2) + (oh - mh).powi(2),
                // Seen where the model has no section: as if the section had shrunk to its centre.
                (Some((ol, oh)), None) => {
                    let centre = self.centre_x(o.y);
                    (ol - centre).powi(2) + (oh - centre).powi(2)
                }
                // Not seen: only the part of the model's width beyond what can go unseen counts,
                // so the cost does not jump when a small section crosses the detection limit.
                (None, Some((ml, mh))) => 0.5 * (mh - ml - min_width).max(0.0).powi(2),
                (None, None) => 0.0,
            };
        }
        sum
    }
}

/// Lateral extent `(x_min, x_max, x_centre)` of the whole cross-section of the posed needle's
/// bevelled tip part by the plane y = c (see [`visible_section_extent`]), or `None` when the
/// plane misses the solid.
pub fn section_extent(needle: &PosedNeedle, c: f64) -> Option<(f64, f64, f64)> {
    visible_section_extent(needle, c, Visibility::WHOLE)
}

/// Lateral extent `(x_min, x_max, x_centre)` of what the OCT shows (`visibility`) of the
/// cross-section of the posed needle's bevelled tip part (cylinder of radius r_tip ∩ the bevel
/// half-space, see `shape`) by the plane y = c, with `x_centre` the axis's crossing; `None` when
/// nothing of it shows. The cylinder's boundary in the plane is swept by the angle θ about the
/// axis, the point at θ lying at x(θ) = x0 + xa·cos θ + xb·sin θ with outward normal
/// cos θ·e_t + sin θ·(n × e_t); it is in the solid where g(θ) = g0 + gc·cos θ + gs·sin θ ≥ 0
/// (the bevel plane's test s·tan β + r cos θ − r ≥ 0) and seen where its normal faces the
/// microscope enough; the chord that the bevel face cuts runs between the two roots of g and is
/// seen whole when the face is. Every bound of these sinusoids' arcs is a root or a stationary
/// point, so the extent is exact.
pub fn visible_section_extent(needle: &PosedNeedle, c: f64, visibility: Visibility) -> Option<(f64, f64, f64)> {
    let part = TipPart::of(needle);
    part.visible_extent(c, visibility).map(|(lo, hi)| (lo, hi, part.centre_x(c)))
}

/// Sum over the B-scans of the squared mismatch of the two lateral edges between what is seen and
/// what the posed CAD model shows (an absent section counts as an empty extent at the section's
/// centre); see [`fit_tip_end`].
pub fn silhouette_cost(observations: &[SectionObservation], needle: &PosedNeedle, min_width: f64, visibility: Visibility) -> f64 {
    TipPart::of(needle).silhouette_cost(observations, min_width, visibility)
}

/// Refine the tip along the axis (and the roll) by the needle's silhouette in the B-scans at
/// its tip end. SR-ICP's point-to-surface cost (Eq. 3.7) cannot place the tip of a needle whose
/// visible surface near the tip is its round mantle (the bevel facing away from the
/// microscope): the mantle is invariant under a shift along the axis, so nothing there stops the
/// CAD model from sliding past the visual tip. What does fix the tip is where the needle is *not*
/// seen: in the B-scans that cut the tip, the visible cross-section is a cap whose width grows
/// from zero at the tip, and the B-scans ahead of it show nothing. This fit finds the shift δ and
/// roll φ (the unknowns of Eq. 3.8, same parametrisation) whose CAD cross-sections
/// ([`visible_section_extent`]) match the observed lateral extents, by a coarse-to-fine grid
/// search over shifts from `shift_range.0` behind to `shift_range.1` ahead of p_v; extents
/// narrower than `min_width` (the segmentation's filters erase them) count as not seen. What the
/// model shows of a section is what faces the microscope as closely as the mantle does at
/// `visible_half_width` from the centre far behind the tip ([`Visibility::from_half_width`]):
/// the steep flanks are too oblique to show, a bevel face turned toward the microscope shows whole.
#[allow(clippy::too_many_arguments)]
pub fn fit_tip_end(
    observations: &[SectionObservation],
    axis: &Line3,
    visual_tip: &Vector3<f64>,
    model: &NeedleModel,
    roll_start: f64,
    shift_range: (f64, f64),
    min_width: f64,
    visible_half_width: f64,
) -> Option<TipEndFit> {
    if observations.iter().filter(|o| o.extent.is_some()).count() < 2 || axis.direction.y.abs() < 0.05 {
        return None;
    }
    let p_v = axis.project(visual_tip);
    let d0 = 0.0;
    let visibility = Visibility::from_half_width(&axis.direction, 0.5 * model.tip_diameter(), visible_half_width);
    let n = axis.direction.normalize();
    let e0 = roll_reference(&n);
    let e1 = n.cross(&e0);
    let (r, tan_bevel) = (0.5 * model.tip_diameter(), model.bevel_deg.to_radians().tan());
    // The pose of `pose_from(axis, p_v, model, shift, roll)`, without building the whole needle.
    let cost = |shift: f64, roll: f64| -> f64 {
        let (sin, cos) = roll.sin_cos();
        let part = TipPart { n, origin: p_v + n * shift, e_t: e0 * cos + e1 * sin, r, tan_bevel };
        part.silhouette_cost(observations, min_width, visibility)
    };
    // Coarse: the whole roll circle and the shift range (rolls in parallel). The cost is not
    // convex (sections appear and vanish at the tip), so the best few distinct coarse minima are
    // each refined coarse-to-fine, and the best refined one wins.
    const ROLLS: usize = 36;
    const STARTS: usize = 8;
    let coarse_shift = 8e-6;
    let roll_step = std::f64::consts::TAU / ROLLS as f64;
    let shifts = ((shift_range.0 + shift_range.1) / coarse_shift).ceil() as i32;
    let mut coarse: Vec<(f64, f64, f64)> = (0..ROLLS)
        .into_par_iter()
        .flat_map_iter(|j| {
            let roll = roll_start + j as f64 * roll_step;
            (0..=shifts).map(move |i| {
                let shift = d0 - shift_range.0 + i as f64 * coarse_shift;
                (cost(shift, roll), shift, roll)
            })
        })
        .collect();
    coarse.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.total_cmp(&b.2)));
    let mut starts: Vec<(f64, f64, f64)> = Vec::with_capacity(STARTS);
    for c in coarse {
        if starts.len() == STARTS {
            break;
        }
        let distinct = starts.iter().all(|s| (s.1 - c.1).abs() > 2.5 * coarse_shift || (s.2 - c.2).abs() > 1.5 * roll_step);
        if distinct {
            starts.push(c);
        }
    }
    // Pattern search: at each scale the 5 × 5 stencil moves to its best point until that is its
    // centre (a few moves at most, so a valley diagonal in shift and roll is followed), then the
    // scale halves.
    let refine = |start: (f64, f64, f64)| {
        let mut best = start;
        let (mut ds, mut rs) = (2.0 * coarse_shift, roll_step);
        for _ in 0..7 {
            for _ in 0..4 {
                let centre = best;
                for i in -2..=2 {
                    for j in -2..=2 {
                        let (shift, roll) = (centre.1 + ds * i as f64 / 2.0, centre.2 + rs * j as f64 / 2.0);
                        let c = cost(shift, roll);
                        if c < best.0 {
                            best = (c, shift, roll);
                        }
                    }
                }
                if best == centre {
                    break;
                }
            }
            ds /= 2.0;
            rs /= 2.0;
        }
        best
    };
    let best = starts.into_par_iter().map(refine).reduce(|| (f64::INFINITY, d0, roll_start), |a, b| if b.0 < a.0 { b } else { a });
    let (c, shift, roll) = best;
    let roll = roll.rem_euclid(std::f64::consts::TAU);
    let needle = pose_from(axis, &p_v, model, shift, roll);
    Some(TipEndFit { pose: needle.pose, shift, roll, rms: (c / (2 * observations.len()) as f64).sqrt(), sections: observations.len() })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A steep needle (62° below horizontal, bevel away from the microscope) crossing the
    /// B-scans: far behind the tip a section is the full diameter about the axis, ahead of the
    /// tip there is none; the silhouette fit recovers the tip along the axis from exact
    /// sections of a known pose, started from a visual tip two B-scans behind.
    #[test]
    fn tip_end_silhouette_recovers_the_tip_of_a_steep_needle() {
        let model = NeedleModel::builtin("30g").unwrap();
        let axis = Vector3::new(0.0, -62f64.to_radians().cos(), 62f64.to_radians().sin());
        let truth = PosedNeedle::new(&model, NeedlePose { tip: Vector3::new(1.5e-3, 1.5e-3, 1.0e-3), axis, roll: std::f64::consts::PI });
        let r = model.tip_diameter() / 2.0;
        let (lo, hi, cx) = section_extent(&truth, 2.5e-3).unwrap();
        assert!((hi - lo - 2.0 * r).abs() < 0.5e-6 && (0.5 * (lo + hi) - cx).abs() < 0.5e-6, "{lo} {hi} {cx}");
        assert!(section_extent(&truth, 1.45e-3).is_none());
        let observations: Vec<SectionObservation> = (0..14)
            .map(|k| {
                let y = 1.45e-3 + k as f64 * 23.4e-6;
                SectionObservation { y, extent: section_extent(&truth, y).map(|(a, b, _)| (a, b)) }
            })
            .collect();
        let line = Line3 { point: truth.axis_origin, direction: axis };
        let visual_tip = truth.pose.tip - axis * (2.0 * 23.4e-6 / axis.y.abs());
        let per = 23.4e-6 / axis.y.abs();
        let fit = fit_tip_end(&observations, &line, &visual_tip, &model, 0.3, (per + r, 2.0 * per + 2.0 * r), 1e-6, r).unwrap();
        let err = (fit.pose.tip - truth.pose.tip).norm();
        println!("silhouette fit: tip error {:.2} µm, roll {:.1}°", err * 1e6, fit.roll.to_degrees());
        assert!(err < 2e-6, "{} µm", err * 1e6);
    }

    /// The section's extent by brute force: the mantle's boundary in the plane y = c sampled
    /// finely, a point counted when the needle's own solid (`PosedNeedle::signed_distance`) holds
    /// it and its normal faces the microscope by at least the visibility's cosine, and the bevel
    /// chord's ends (where the boundary leaves the solid) when the face is seen.
    fn brute_force_extent(needle: &PosedNeedle, c: f64, visibility: Visibility) -> Option<(f64, f64)> {
        const STEPS: usize = 20_000;
        let n = needle.pose.axis;
        let (a, b) = (needle.e_t, n.cross(&needle.e_t));
        let point = |theta: f64| {
            let u = a * theta.cos() + b * theta.sin();
            let on_mantle = needle.axis_origin + u * needle.r_tip;
            (on_mantle - n * ((on_mantle.y - c) / n.y), u)
        };
        let bevel_normal = (n * needle.tan_bevel - needle.e_t).normalize();
        let bevel_seen = visibility.sees(-bevel_normal.z);
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        let mut was_inside = needle.signed_distance(&point(-std::f64::consts::TAU / STEPS as f64).0) <= 1e-10;
        for k in 0..STEPS {
            let (p, u) = point(k as f64 * std::f64::consts::TAU / STEPS as f64);
            let inside = needle.signed_distance(&p) <= 1e-10;
            if (inside && visibility.sees(-u.z)) || (inside != was_inside && bevel_seen) {
                lo = lo.min(p.x);
                hi = hi.max(p.x);
            }
            was_inside = inside;
        }
        (lo <= hi).then_some((lo, hi))
    }

    fn posed(elevation_deg: f64, yaw_deg: f64, roll: f64, bevel_deg: f64) -> PosedNeedle {
        let model = NeedleModel { bevel_deg, ..NeedleModel::builtin("30g").unwrap() };
        let (e, w) = (elevation_deg.to_radians(), yaw_deg.to_radians());
        let axis = Vector3::new(w.sin() * e.cos(), -w.cos() * e.cos(), e.sin());
        PosedNeedle::new(&model, NeedlePose { tip: Vector3::new(1.5e-3, 1.5e-3, 1.0e-3), axis, roll })
    }

    proptest::proptest! {
        /// The exact extent (roots and stationary points of the boundary's sinusoids) is the one
        /// the needle's solid and the visibility rule give point by point.
        #[test]
        fn the_visible_extent_is_that_of_the_boundary_points_seen(
            elevation in 10.0f64..65.0, yaw in -30.0f64..30.0, roll in 0.0f64..std::f64::consts::TAU, bevel in 10.0f64..30.0,
            behind in 0.0f64..1.6e-3, min_facing in proptest::option::of(0.0f64..0.9),
        ) {
            let needle = posed(elevation, yaw, roll, bevel);
            let visibility = min_facing.map_or(Visibility::WHOLE, |min_facing| Visibility { min_facing });
            let c = needle.pose.tip.y - needle.pose.axis.y * behind;
            let exact = visible_section_extent(&needle, c, visibility).map(|(lo, hi, _)| (lo, hi));
            let brute = brute_force_extent(&needle, c, visibility);
            match (exact, brute) {
                (Some(e), Some(b)) => proptest::prop_assert!((e.0 - b.0).abs() < 0.2e-6 && (e.1 - b.1).abs() < 0.2e-6, "{e:?} {b:?}"),
                // A sliver thinner than the sampling may show in one and not the other.
                (Some(e), None) | (None, Some(e)) => proptest::prop_assert!(e.1 - e.0 < 0.5e-6, "{exact:?} {brute:?}"),
                (None, None) => {}
            }
        }

        /// The visibility from a half-width gives the full section that half-width.
        #[test]
        fn a_visibility_from_a_half_width_shows_that_half_width(
            elevation in 10.0f64..65.0, yaw in -30.0f64..30.0, roll in 0.0f64..std::f64::consts::TAU, share in 0.1f64..0.95,
        ) {
            let needle = posed(elevation, yaw, roll, 15.0);
            let c = needle.pose.tip.y - needle.pose.axis.y * 2.5e-3;
            let upper = visible_section_extent(&needle, c, Visibility { min_facing: 0.0 }).unwrap();
            let half_width = share * 0.5 * (upper.1 - upper.0);
            let visibility = Visibility::from_half_width(&needle.pose.axis, needle.r_tip, half_width);
            let (lo, hi, _) = visible_section_extent(&needle, c, visibility).unwrap();
            proptest::prop_assert!((0.5 * (hi - lo) - half_width).abs() < 0.05e-6, "{} against {}", 0.5 * (hi - lo), half_width);
        }
    }

    /// A needle whose bevel is turned sideways, seen whole (as a renderer without oblique
    /// falloff shows it), sections narrower than the detection limit unseen: started from a
    /// visual tip two B-scans behind and a roll a quarter turn off, the fit on the sections seen
    /// recovers the tip.
    #[test]
    fn tip_end_silhouette_recovers_a_sideways_bevel_seen_whole() {
        let model = NeedleModel { bevel_deg: 14.0, ..NeedleModel::builtin("30g").unwrap() };
        let truth = posed(42.0, 8.0, 0.5 * std::f64::consts::PI + 0.2, 14.0);
        let axis = truth.pose.axis;
        let (sy, min_width) = (30e-6, 20e-6);
        let observations: Vec<SectionObservation> = (0..12)
            .map(|k| {
                let y = truth.pose.tip.y - 90e-6 + k as f64 * sy;
                let extent = section_extent(&truth, y).map(|(a, b, _)| (a, b)).filter(|(a, b)| b - a >= min_width);
                SectionObservation { y, extent }
            })
            .collect();
        let per = sy / axis.y.abs();
        let visual_tip = truth.pose.tip - axis * (2.0 * per);
        let line = Line3 { point: truth.axis_origin, direction: axis };
        let r = 0.5 * model.tip_diameter();
        let fit = fit_tip_end(&observations, &line, &visual_tip, &model, 0.0, (per + r, 2.0 * per + 2.0 * r), min_width, f64::INFINITY).unwrap();
        let err = (fit.pose.tip - truth.pose.tip).norm();
        println!("sideways silhouette fit: tip error {:.2} µm, roll {:.1}°", err * 1e6, fit.roll.to_degrees());
        assert!(err < 3e-6, "{} µm", err * 1e6);
    }
}
