//! The needle as the OCT sees it: a bevelled tube (or microcannula with taper) from
//! [`perception::NeedleModel`], optionally bent in tissue (41G, thesis Ch. 6), and its contact with
//! the ILM (indentation before puncture, SPEC §3).

use super::OctError;
use crate::eye::EyeModel;
use nalgebra::Vector3;
use perception::{NeedleKind, NeedleModel};

/// Length of needle modelled behind the tip: far more than any field of view (the shaft leaves
/// the volume through its top, where the mirror artefact appears).
const MODELLED_LENGTH: f64 = 20e-3;

/// Chords that approximate the bent part of the needle.
const BEND_CHORDS: usize = 8;

/// Gaussian width of the ILM dimple beyond the needle radius: the membrane spreads the push of
/// the tip over a few hundred micrometres.
pub(crate) const DIMPLE_SIGMA_BASE: f64 = 150e-6;

/// Bending of the needle's part inside the tissue (thesis Ch. 6: the 41G flexible needle bends;
/// Eq. 6.1 fits a second-order polynomial to it). The centre line is displaced sideways by
/// `δ(u) = ½·curvature·(u_in − u)²` for `u < u_in`, where `u` is the distance behind the tip and
/// `u_in` the length of needle under the ILM (capped at the flexible length), so the bend starts
/// tangentially where the needle enters the retina and the tip moves by `½·curvature·u_in²`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NeedleBend {
    /// 1/m; 0 is straight (the default).
    pub curvature: f64,
    /// Direction of the deflection about the needle axis (rad), measured like the roll from the
    /// microscope direction (0: toward the microscope, π: away from it).
    pub direction: f64,
}

/// Where the simulator puts the needle, in frame W.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedleState {
    /// The sharp point of the bevel (the first point to touch the retina) of the straight needle.
    pub tip: Vector3<f64>,
    /// Unit direction of the shaft, base → tip (normalised on use).
    pub axis: Vector3<f64>,
    /// Roll about the axis (rad): 0 puts the bevel face toward the microscope (sharp point
    /// underneath); the reference is the microscope direction −O.z projected perpendicular to the
    /// axis, so the value means the same to perception in frame O.
    pub roll: f64,
    pub bend: NeedleBend,
    /// Whether the tip has punctured the ILM; `None` lets the contact model decide (punctured
    /// once the tip is `max_indentation` below the undeformed ILM). The workflow may pin it to
    /// keep the hysteresis of a real membrane (once punctured, it stays open).
    pub punctured: Option<bool>,
}

impl NeedleState {
    /// A straight needle with roll `roll`.
    pub fn new(tip: Vector3<f64>, axis: Vector3<f64>, roll: f64) -> Self {
        Self { tip, axis, roll, bend: NeedleBend::default(), punctured: None }
    }

    pub fn with_bend(mut self, bend: NeedleBend) -> Self {
        self.bend = bend;
        self
    }

    pub(crate) fn validate(&self) -> Result<Vector3<f64>, OctError> {
        if !(self.tip.iter().all(|v| v.is_finite()) && self.roll.is_finite() && self.bend.curvature.is_finite() && self.bend.direction.is_finite()) {
            return Err(OctError::NonFinite { what: "needle tip, roll or bend" });
        }
        if !self.axis.iter().all(|v| v.is_finite()) {
            return Err(OctError::ZeroNeedleAxis);
        }
        super::check_range("bend.curvature", self.bend.curvature, -5000.0, 5000.0, "1/m")?;
        self.axis.try_normalize(1e-12).ok_or(OctError::ZeroNeedleAxis)
    }
}

/// The needle's interaction with the ILM (SPEC §3: the ILM indents under the needle before it
/// punctures, up to `max_indentation`; then the tip enters and the tissue closes back).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedleContact {
    /// Signed depth of the (straight) tip below the undeformed ILM (m, positive under it).
    pub depth: f64,
    /// Depth of the ILM dimple at the tip (m, ≥ 0); 0 after puncture.
    pub indentation: f64,
    pub punctured: bool,
    /// Length of needle under the ILM, behind the tip (m); 0 before puncture.
    pub length_in_tissue: f64,
}

/// Contact state of `state` against `eye`'s undeformed ILM.
pub fn needle_contact(eye: &EyeModel, state: &NeedleState) -> Result<NeedleContact, OctError> {
    let axis = state.validate()?;
    let depth = eye.depth_below_ilm(&state.tip);
    let max_indentation = eye.params.retina.max_indentation;
    let punctured = state.punctured.unwrap_or(depth >= max_indentation && depth > 0.0) && depth > 0.0;
    let indentation = if !punctured && depth > 0.0 { depth.min(max_indentation) } else { 0.0 };
    let length_in_tissue = if punctured { length_below_ilm(eye, &state.tip, &axis) } else { 0.0 };
    Ok(NeedleContact { depth, indentation, punctured, length_in_tissue })
}

/// Distance behind the tip along the shaft at which the shaft crosses the undeformed ILM.
fn length_below_ilm(eye: &EyeModel, tip: &Vector3<f64>, axis: &Vector3<f64>) -> f64 {
    let depth_at = |u: f64| eye.depth_below_ilm(&(tip - axis * u));
    if depth_at(0.0) <= 0.0 {
        return 0.0;
    }
    let mut hi = 0.5e-3;
    while depth_at(hi) > 0.0 {
        hi *= 2.0;
        if hi > MODELLED_LENGTH {
            return MODELLED_LENGTH;
        }
    }
    let mut lo = 0.0;
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if depth_at(mid) > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Length of needle that bends: the part under the ILM, up to the flexible length.
fn bent_length(model: &NeedleModel, state: &NeedleState, length_in_tissue: f64) -> f64 {
    let flexible_length = match model.kind {
        NeedleKind::Straight => MODELLED_LENGTH,
        _ => model.thin_length.unwrap_or(MODELLED_LENGTH),
    };
    if state.bend.curvature != 0.0 {
        length_in_tissue.clamp(0.0, flexible_length)
    } else {
        0.0
    }
}

/// Where the sharp tip of `state` really is (frame W): the straight needle's tip moved by the
/// bend, `½·curvature·u_in²` toward the bend direction (the deflection at the tip of
/// [`NeedleBend`]); `up_w` is the microscope direction (the roll reference). The same tip the
/// rendered geometry has ([`NeedleGeometry::tip`]), without building it: no allocation.
pub fn bent_tip(eye: &EyeModel, model: &NeedleModel, state: &NeedleState, up_w: &Vector3<f64>) -> Result<Vector3<f64>, OctError> {
    if state.bend.curvature == 0.0 {
        state.validate()?;
        return Ok(state.tip);
    }
    let contact = needle_contact(eye, state)?;
    bent_tip_in_tissue(model, state, up_w, contact.length_in_tissue)
}

/// [`bent_tip`] for a caller that has the needle's [`needle_contact`] already:
/// `length_in_tissue` is its length under the ILM.
pub fn bent_tip_in_tissue(model: &NeedleModel, state: &NeedleState, up_w: &Vector3<f64>, length_in_tissue: f64) -> Result<Vector3<f64>, OctError> {
    let axis = state.validate()?;
    let (reference, side) = roll_frame(&axis, up_w);
    let bend_dir = reference * state.bend.direction.cos() + side * state.bend.direction.sin();
    let u_in = bent_length(model, state, length_in_tissue);
    Ok(state.tip + bend_dir * (0.5 * state.bend.curvature * u_in * u_in))
}

/// A truncated cone (or cylinder) of the needle: axis from `start` along unit `dir` (pointing
/// away from the tip) for `length`, radius `r0` → `r1`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Piece {
    start: Vector3<f64>,
    dir: Vector3<f64>,
    length: f64,
    r0: f64,
    slope: f64,
    bevelled: bool,
}

/// The bevel half-space `(p − c)·m + r − ((p − c)·e)·tan β ≤ 0` (solid side), with `c` the axis
/// point at the tip, `e` the backward axis, `m` the bevel face direction.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Bevel {
    centre: Vector3<f64>,
    face: Vector3<f64>,
    back: Vector3<f64>,
    radius: f64,
    tan_angle: f64,
    normal: Vector3<f64>,
}

impl Bevel {
    fn value(&self, p: &Vector3<f64>) -> f64 {
        let w = p - self.centre;
        w.dot(&self.face) + self.radius - w.dot(&self.back) * self.tan_angle
    }
}

/// Where an A-scan ray first meets the needle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedleHit {
    /// Path length along the ray (m; negative above the top of the imaging range).
    pub t: f64,
    /// Outward unit surface normal at the hit.
    pub normal: Vector3<f64>,
}

/// The rendered needle: pieces in frame W.
#[derive(Debug, Clone, PartialEq)]
pub struct NeedleGeometry {
    pieces: Vec<Piece>,
    bevel: Option<Bevel>,
    /// Actual sharp tip (bent if bent), frame W.
    pub tip: Vector3<f64>,
    /// Unit shaft axis, base → tip, frame W.
    pub axis: Vector3<f64>,
    /// Radius of the part that enters the tissue.
    pub tip_radius: f64,
}

/// Unit vectors perpendicular to `axis`: the microscope direction projected (roll reference) and
/// `axis × that`.
fn roll_frame(axis: &Vector3<f64>, up: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let projected = up - axis * axis.dot(up);
    let reference = projected.try_normalize(1e-9).unwrap_or_else(|| {
        // Needle along the microscope axis: any perpendicular will do.
        let helper = if axis.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
        (helper - axis * axis.dot(&helper)).normalize()
    });
    (reference, axis.cross(&reference))
}

impl NeedleGeometry {
    /// Build the geometry of `model` at `state`; `up_w` is the microscope direction in W (the roll
    /// reference), `length_in_tissue` the part that may bend (from [`needle_contact`]).
    pub fn build(model: &NeedleModel, state: &NeedleState, up_w: &Vector3<f64>, length_in_tissue: f64) -> Result<Self, OctError> {
        let axis = state.validate()?;
        let back = -axis;
        let (reference, side) = roll_frame(&axis, up_w);
        let face = reference * state.roll.cos() + side * state.roll.sin();
        let bend_dir = reference * state.bend.direction.cos() + side * state.bend.direction.sin();
        let tip_radius = model.radius_at(0.0);
        let axis_at_tip = state.tip + face * tip_radius;
        let bent_length = bent_length(model, state, length_in_tissue);
        let deflection = |u: f64| if u < bent_length { 0.5 * state.bend.curvature * (bent_length - u).powi(2) } else { 0.0 };
        let centre = |u: f64| axis_at_tip + back * u + bend_dir * deflection(u);

        let mut breaks: Vec<f64> = vec![0.0, MODELLED_LENGTH];
        if model.kind == NeedleKind::Microcannula {
            let thin = model.thin_length.unwrap_or(0.0);
            breaks.push(thin);
            breaks.push(thin + model.taper_length.unwrap_or(0.5e-3));
        }
        if bent_length > 0.0 {
            breaks.extend((1..=BEND_CHORDS).map(|i| bent_length * i as f64 / BEND_CHORDS as f64));
        }
        breaks.retain(|u| (0.0..=MODELLED_LENGTH).contains(u));
        breaks.sort_by(f64::total_cmp);
        breaks.dedup_by(|a, b| (*a - *b).abs() < 1e-9);

        let bevel_deg = model.bevel_deg;
        let bevel = if bevel_deg < 89.9 {
            let tan_angle = bevel_deg.to_radians().tan();
            let normal = (face - back * tan_angle).normalize();
            Some(Bevel { centre: axis_at_tip + bend_dir * deflection(0.0), face, back, radius: tip_radius, tan_angle, normal })
        } else {
            None
        };
        let bevel_length = bevel.map(|b| 2.0 * tip_radius / b.tan_angle).unwrap_or(0.0);

        let pieces = breaks
            .windows(2)
            .filter_map(|w| {
                let (u0, u1) = (w[0], w[1]);
                let (a, b) = (centre(u0), centre(u1));
                let span = b - a;
                let length = span.norm();
                let dir = span.try_normalize(1e-15)?;
                let r0 = model.radius_at(u0);
                let r1 = if model.kind == NeedleKind::Microcannula { model.radius_at(u1) } else { r0 };
                Some(Piece { start: a, dir, length, r0, slope: (r1 - r0) / length, bevelled: bevel.is_some() && u0 < bevel_length })
            })
            .collect();
        Ok(Self { pieces, bevel, tip: state.tip + bend_dir * deflection(0.0), axis, tip_radius })
    }

    /// First point of the needle along `origin + t·dir` with `t` in `[t_min, t_max]`.
    pub fn first_hit(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, t_min: f64, t_max: f64) -> Option<NeedleHit> {
        self.pieces.iter().filter_map(|piece| self.piece_entry(piece, origin, dir, t_min, t_max)).min_by(|a, b| a.t.total_cmp(&b.t))
    }

    fn piece_entry(&self, piece: &Piece, origin: &Vector3<f64>, dir: &Vector3<f64>, t_min: f64, t_max: f64) -> Option<NeedleHit> {
        // Linear constraints: 0 ≤ s ≤ length (s along the piece axis) and the bevel.
        let w0 = origin - piece.start;
        let s0 = w0.dot(&piece.dir);
        let ds = dir.dot(&piece.dir);
        let (mut lo, mut hi) = (t_min, t_max);
        let mut lo_normal = -dir;
        let mut clip = |value0: f64, rate: f64, normal: Vector3<f64>| -> bool {
            // value0 + rate·t ≤ 0
            if rate.abs() < 1e-15 {
                return value0 <= 0.0;
            }
            let t = -value0 / rate;
            if rate > 0.0 {
                hi = hi.min(t);
            } else if t > lo {
                lo = t;
                lo_normal = normal;
            }
            true
        };
        // −s ≤ 0 and s − length ≤ 0.
        if !clip(-s0, -ds, -piece.dir) || !clip(s0 - piece.length, ds, piece.dir) {
            return None;
        }
        if piece.bevelled {
            if let Some(bevel) = &self.bevel {
                let g0 = bevel.value(origin);
                let g1 = bevel.value(&(origin + dir)) - g0;
                if !clip(g0, g1, bevel.normal) {
                    return None;
                }
            }
        }
        if lo > hi {
            return None;
        }
        // Lateral surface f(t) = |w|² − s² − (r0 + k s)² ≤ 0.
        let k = piece.slope;
        let rs0 = piece.r0 + k * s0;
        let a = 1.0 - ds * ds * (1.0 + k * k);
        let b = 2.0 * (w0.dot(dir) - s0 * ds - k * ds * rs0);
        let c = w0.norm_squared() - s0 * s0 - rs0 * rs0;
        let f = |t: f64| (a * t + b) * t + c;
        let lateral_normal = |t: f64| {
            let w = w0 + dir * t;
            let s = w.dot(&piece.dir);
            (w - piece.dir * s - piece.dir * (k * (piece.r0 + k * s))).normalize()
        };
        let hit = |t: f64, normal: Vector3<f64>| Some(NeedleHit { t, normal });
        if f(lo) <= 0.0 {
            return hit(lo, lo_normal);
        }
        // Outside at `lo`: the entry is the first root of f in (lo, hi].
        let scale = b.abs().max(c.abs().sqrt()).max(1e-30);
        if a.abs() < 1e-12 * scale.max(1.0) {
            if b.abs() < 1e-300 {
                return None;
            }
            let t = -c / b;
            return if t > lo && t <= hi && b < 0.0 { hit(t, lateral_normal(t)) } else { None };
        }
        let disc = b * b - 4.0 * a * c;
        if disc < 0.0 {
            return None;
        }
        let sq = disc.sqrt();
        // Numerically stable roots.
        let q = -0.5 * (b + b.signum() * sq);
        let (mut r1, mut r2) = (q / a, if q != 0.0 { c / q } else { q / a });
        if r1 > r2 {
            std::mem::swap(&mut r1, &mut r2);
        }
        // f > 0 at lo; with a > 0 the inside is [r1, r2], with a < 0 it is outside (r1, r2).
        let entry = if a > 0.0 { r1 } else { r2 };
        if entry > lo && entry <= hi {
            hit(entry, lateral_normal(entry))
        } else {
            None
        }
    }
}
