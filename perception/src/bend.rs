//! A flexible needle's tip under the retina from the deformed-needle detections (thesis Ch. 6,
//! SPEC §5 step 8): how far the 41G has bent away from its straight line.
//!
//! The encoders say how far the needle has advanced along its own axis; a rigid needle's tip is
//! then known (the image estimator's prediction), a flexible one's is not: in the tissue it bends
//! (thesis §6.1). The ROI detector ([`crate::deformed`]) boxes the needle's cross-section in each
//! B-scan, above the retina (NAR) and under it (NUR). This stage compares those boxes with the
//! boxes the CAD needle gives at the predicted pose ([`needle_boxes`]: the tube's cut by each
//! B-scan, the bevel cut away), bent by thesis Eq. 6.1's second order: the centre line leaves the
//! straight line tangentially where it enters the ILM and is displaced by `C·(u_in − u)²` for
//! `u < u_in` (u the distance behind the tip, u_in the length under the ILM, C a displacement per
//! m² perpendicular to the axis), and fits C and a constant offset by Gauss–Newton. The boxes
//! behind the entry measure the prediction's own offset (pose and detector bias), the boxes under
//! the retina the bend; the deepest NUR box must lie where the prediction puts the tip. The tip
//! is the prediction moved by `C·u_in²` where the boxes show that bend beyond their own scatter
//! (95 %, from the fit's residuals) and in at least two boxes under the retina (one alone
//! determines it with nothing to check it by), else the prediction itself: a bend smaller than
//! the boxes resolve is not taken for one.
//!
//! Everything here is in the volume's frame: the prediction, axis and ILM in true (distortion
//! corrected) metres, the detections in raw pixels, compared in raw pixels.

use crate::deformed::{Detection, PixelBox, RoiClass};
use crate::distortion;
use crate::needle::NeedleModel;
use crate::volume::Volume;
use nalgebra::{Matrix4, Vector3, Vector4};

/// Why the detections gave no bent tip.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BendError {
    #[error("the predicted needle does not enter the retina inside the field")]
    NotInTissue,
    #[error("the needle runs across the B-scans too little (|axis·y| = {0:.2}) to be boxed per B-scan")]
    AlongBscans(f64),
    #[error("{found} boxes under the retina and {reference} behind the entry; {} and {} needed", needed[0], needed[1])]
    TooFewBoxes { found: usize, reference: usize, needed: [usize; 2] },
    #[error("the deepest needle-under-retina box is {distance_um:.0} µm from the predicted tip along the needle, more than {allowed_um:.0} µm")]
    DeepestBoxOffTip { distance_um: f64, allowed_um: f64 },
    #[error("the bend fit is degenerate")]
    Degenerate,
}

/// What the straight CAD needle shows in one B-scan at the predicted pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpectedBox {
    pub bscan: usize,
    /// Distance behind the sharp point of the centre line's crossing with the B-scan (m).
    pub u: f64,
    /// The box of the needle's cut by the B-scan (raw pixels).
    pub bbox: PixelBox,
}

/// A needle as [`needle_boxes`] draws it: the CAD needle with its sharp point at `tip`, unit
/// axis `axis` (base → tip) and roll `roll` (0: the bevel face toward the microscope, −z; the
/// convention of [`crate::PerceptionResult::roll`]), its centre line displaced by
/// `bend·(u_in − u)²` for `u < u_in` (and the bevel with the tip), over `length` behind the tip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedleShape {
    pub tip: Vector3<f64>,
    pub axis: Vector3<f64>,
    pub roll: f64,
    pub bend: Vector3<f64>,
    pub length_in_tissue: f64,
    pub length: f64,
}

/// The boxes of `shape` per B-scan of `volume`: the tube's cut by each B-scan (where 72 lines
/// along its surface cross it, sampled every 2 µm), less what the bevel (the plane through the
/// sharp point, `2r/tan β` long) cuts away, inside the image; `u` is where the centre line
/// crosses the B-scan.
pub fn needle_boxes(volume: &Volume, model: &NeedleModel, shape: &NeedleShape) -> Vec<ExpectedBox> {
    const STEP: f64 = 2e-6;
    const LINES: usize = 72;
    let a = shape.axis.normalize();
    let up = Vector3::new(0.0, 0.0, -1.0);
    let reference = (up - a * a.dot(&up)).try_normalize(1e-9).unwrap_or_else(Vector3::x);
    let side = a.cross(&reference);
    let face = reference * shape.roll.cos() + side * shape.roll.sin();
    let r = model.radius_at(0.0);
    let u_in = shape.length_in_tissue;
    let centre = |u: f64| shape.tip + face * r - a * u + shape.bend * (u_in - u).max(0.0).powi(2);
    let bevel_centre = centre(0.0);
    let bevel_normal = face + a * model.bevel_deg.to_radians().tan();
    let kept = |p: &Vector3<f64>| bevel_normal.dot(&(p - bevel_centre)) <= -r;
    let [sx, sy, sz] = volume.voxel_size;
    let raw_px = |p: &Vector3<f64>| {
        let raw = volume.meta.distortion.as_ref().map_or(*p, |d| distortion::distort(d, p));
        Vector3::new(raw.x / sx, raw.y / sy, raw.z / sz)
    };
    let samples = (shape.length.max(0.0) / STEP) as usize + 2;
    let centreline: Vec<Vector3<f64>> = (0..samples).map(|i| raw_px(&centre(i as f64 * STEP))).collect();
    let lines: Vec<Vec<(Vector3<f64>, bool)>> = (0..LINES)
        .map(|k| {
            let (sin, cos) = (k as f64 * std::f64::consts::TAU / LINES as f64).sin_cos();
            (0..samples)
                .map(|i| {
                    let u = i as f64 * STEP;
                    let p = centre(u) + (face * cos + side * sin) * model.radius_at(u);
                    (raw_px(&p), kept(&p))
                })
                .collect()
        })
        .collect();
    let crosses = |w0: &Vector3<f64>, w1: &Vector3<f64>, y: f64| (w0.y - y) * (w1.y - y) <= 0.0 && w0.y != w1.y;
    let (nx, nz) = (volume.dims[0] as f64, volume.dims[2] as f64);
    (0..volume.dims[1])
        .filter_map(|iy| {
            let y = iy as f64;
            let i = centreline.windows(2).position(|w| crosses(&w[0], &w[1], y))?;
            let u = (i as f64 + (y - centreline[i].y) / (centreline[i + 1].y - centreline[i].y)) * STEP;
            let cut: Vec<Vector3<f64>> = lines
                .iter()
                .filter_map(|line| {
                    let j = line.windows(2).position(|w| crosses(&w[0].0, &w[1].0, y))?;
                    let ((p0, k0), (p1, k1)) = (line[j], line[j + 1]);
                    (k0 && k1).then(|| p0 + (p1 - p0) * ((y - p0.y) / (p1.y - p0.y)))
                })
                .filter(|v| v.x >= 0.0 && v.x < nx && v.z >= 0.0 && v.z < nz)
                .collect();
            if cut.is_empty() {
                return None;
            }
            let lo = |f: fn(&Vector3<f64>) -> f64| cut.iter().map(f).fold(f64::INFINITY, f64::min);
            let hi = |f: fn(&Vector3<f64>) -> f64| cut.iter().map(f).fold(f64::NEG_INFINITY, f64::max);
            Some(ExpectedBox { bscan: iy, u, bbox: [lo(|v| v.x), lo(|v| v.z), hi(|v| v.x), hi(|v| v.z)] })
        })
        .collect()
}

/// The straight prediction a bend is measured against (frame of the volume, true metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StraightPrediction {
    /// The sharp point the encoders predict.
    pub tip: Vector3<f64>,
    /// Unit axis, base → tip, as the volume shows it above the retina.
    pub axis: Vector3<f64>,
    /// The bevel's roll (see [`NeedleShape`]).
    pub roll: f64,
}

/// Parameters of the bend fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BendOptions {
    /// Boxes needed under the retina (each gives the two components of the bend) and behind the
    /// entry (for the prediction's own offset).
    pub min_boxes_under: usize,
    pub min_boxes_behind: usize,
    /// Boxes farther behind the entry than this do not enter the offset (m).
    pub reference_length: f64,
}

impl Default for BendOptions {
    fn default() -> Self {
        Self { min_boxes_under: 1, min_boxes_behind: 3, reference_length: 1.0e-3 }
    }
}

/// The bent tip the detections show.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BentTip {
    /// The tip (true metres, frame of the volume).
    pub tip: Vector3<f64>,
    /// Its displacement from the straight prediction (m): the measured `C·u_in²` where two or
    /// more boxes under the retina show a bend at 95 % (Mahalanobis distance² of C ≥ χ²₂), else
    /// zero.
    pub bend: Vector3<f64>,
    /// The measured `C·u_in²`, significant or not, and its Mahalanobis distance².
    pub measured: Vector3<f64>,
    pub significance: f64,
    /// Length of needle under the ILM (m).
    pub length_in_tissue: f64,
    /// Boxes fitted under the retina and behind the entry, and the rms residual (raw pixels).
    pub boxes_under: usize,
    pub boxes_behind: usize,
    pub residual_px: f64,
}

/// One detected box and the straight needle's in its B-scan.
#[derive(Debug, Clone, Copy)]
struct BoxPair {
    bscan: usize,
    /// The detected box's centre (raw pixels; y unused).
    detected: Vector3<f64>,
    /// Where the straight centre line crosses the B-scan, behind the tip (m), and the bend's
    /// weight there, `(u_in − u)²₊`.
    u: f64,
    w: f64,
    class: RoiClass,
}

fn box_centre(b: &PixelBox) -> Vector3<f64> {
    Vector3::new(0.5 * (b[0] + b[2]), 0.0, 0.5 * (b[1] + b[3]))
}

/// Least squares of the kept boxes' `offsets` (raw pixels) on the model `b + J·c` in the
/// unknowns (bx, bz, c1, c2), `J` each box's centre derivative by the two bend components
/// (`jacobians`): the solution and (AᵀA)⁻¹.
fn solve(offsets: &[Vector3<f64>], jacobians: &[[Vector3<f64>; 2]], kept: &[bool]) -> Option<(Vector4<f64>, Matrix4<f64>)> {
    let mut ata = Matrix4::zeros();
    let mut atb = Vector4::zeros();
    for ((offset, [j1, j2]), _) in offsets.iter().zip(jacobians).zip(kept).filter(|(_, &k)| k) {
        let rows = [(Vector4::new(1.0, 0.0, j1.x, j2.x), offset.x), (Vector4::new(0.0, 1.0, j1.z, j2.z), offset.z)];
        for (row, value) in rows {
            ata += row * row.transpose();
            atb += row * value;
        }
    }
    ata.try_inverse().map(|inv| (inv * atb, inv))
}

/// Fit the bend (see the module doc) to `detections` of `volume` against the straight
/// `prediction`; `ilm_z(x, y)` is the undeformed ILM's depth (true metres) where known.
pub fn bent_tip(
    volume: &Volume,
    model: &NeedleModel,
    detections: &[Detection],
    prediction: &StraightPrediction,
    ilm_z: impl Fn(f64, f64) -> Option<f64>,
    options: &BendOptions,
) -> Result<BentTip, BendError> {
    let a = prediction.axis.normalize();
    if a.y.abs() < 0.2 {
        return Err(BendError::AlongBscans(a.y.abs()));
    }
    let u_in = length_under_ilm(&prediction.tip, &a, &ilm_z).ok_or(BendError::NotInTissue)?;
    let length = u_in + options.reference_length + 0.5e-3;
    let shape = |bend: Vector3<f64>| NeedleShape { tip: prediction.tip, axis: a, roll: prediction.roll, bend, length_in_tissue: u_in, length };
    let straight = needle_boxes(volume, model, &shape(Vector3::zeros()));
    let pairs: Vec<BoxPair> = detections
        .iter()
        .filter(|d| d.class != RoiClass::Nn)
        .filter_map(|d| {
            let e = straight.iter().find(|e| e.bscan == d.roi.bscan)?;
            Some(BoxPair { bscan: e.bscan, detected: box_centre(&d.bbox?), u: e.u, w: (u_in - e.u).max(0.0).powi(2), class: d.class })
        })
        .filter(|p| p.u <= u_in + options.reference_length)
        .collect();
    let under = pairs.iter().filter(|p| p.w > 0.0).count();
    let behind = pairs.len() - under;
    let spacing_along = volume.voxel_size[1] / a.y.abs();
    let zero = Vector3::zeros();
    if under == 0 && u_in < spacing_along {
        // Less needle in the tissue than lies between two B-scans: no B-scan can show its bend.
        return Ok(BentTip {
            tip: prediction.tip,
            bend: zero,
            measured: zero,
            significance: 0.0,
            length_in_tissue: u_in,
            boxes_under: 0,
            boxes_behind: behind,
            residual_px: 0.0,
        });
    }
    let too_few = |found, reference| BendError::TooFewBoxes { found, reference, needed: [options.min_boxes_under, options.min_boxes_behind] };
    if under < options.min_boxes_under || behind < options.min_boxes_behind {
        return Err(too_few(under, behind));
    }
    // The deepest NUR box must lie on the predicted needle near its tip: within the bevel (whose
    // sliver near the point may be too small to box) and one B-scan's worth of needle.
    let deepest_u = pairs.iter().filter(|p| p.class == RoiClass::Nur).map(|p| p.u).fold(f64::INFINITY, f64::min);
    let allowed = model.bevel_length() + spacing_along;
    if deepest_u > allowed {
        return Err(BendError::DeepestBoxOffTip { distance_um: deepest_u * 1e6, allowed_um: allowed * 1e6 });
    }
    let fit = BendFit::new(volume, model, &pairs, &straight, &shape, &a);
    let (_, _, last) = fit.refine(&vec![true; pairs.len()])?;
    // Without the outliers: the boxes behind the entry hardly depend on the bend, their scatter
    // is the detector's own, and a box beyond three of its robust sigmas is an outlier.
    let behind_norms: Vec<f64> = pairs.iter().zip(&last).filter(|(p, _)| p.w == 0.0).map(|(_, r)| r.norm()).collect();
    let bound = (3.0 * 1.4826 * crate::stats::median(&behind_norms).unwrap_or(0.0)).max(1.0);
    let kept: Vec<bool> = last.iter().map(|r| r.norm() <= bound).collect();
    let counts = pairs.iter().zip(&kept).filter(|(_, &k)| k).fold((0, 0), |(u, b), (p, _)| if p.w > 0.0 { (u + 1, b) } else { (u, b + 1) });
    if counts.0 < options.min_boxes_under || counts.1 < options.min_boxes_behind {
        return Err(too_few(counts.0, counts.1));
    }
    let (x, inverse, last) = fit.refine(&kept)?;
    let squares: f64 = last.iter().zip(&kept).filter(|(_, &k)| k).map(|(r, _)| r.x * r.x + r.z * r.z).sum();
    let equations = 2 * (counts.0 + counts.1);
    let residual_px = (squares / equations as f64).sqrt();
    // The bend's significance: its two coefficients against their covariance σ²(AᵀA)⁻¹ (σ from
    // the residuals), Mahalanobis distance² against χ²₂ at 95 %. One box under the retina
    // determines the two exactly, with nothing left to check them against: a bend needs two.
    let variance = squares / equations.saturating_sub(4).max(1) as f64;
    let c = nalgebra::Vector2::new(x[2], x[3]);
    let covariance = inverse.fixed_view::<2, 2>(2, 2) * variance;
    let distance2 = covariance.try_inverse().map_or(0.0, |inv| (c.transpose() * inv * c)[0]);
    let significant = distance2 >= CHI2_2DOF_95 && counts.0 >= 2;
    let measured = fit.bend_of(x[2], x[3]) * u_in.powi(2);
    let bend = if significant { measured } else { zero };
    Ok(BentTip {
        tip: prediction.tip + bend,
        bend,
        measured,
        significance: distance2,
        length_in_tissue: u_in,
        boxes_under: counts.0,
        boxes_behind: counts.1,
        residual_px,
    })
}

/// The unknowns (bx, bz, c1, c2), (AᵀA)⁻¹ of the last step, and each box's residual.
type Refined = (Vector4<f64>, Matrix4<f64>, Vec<Vector3<f64>>);

/// The bend's least-squares problem: the boxes, the straight needle's, and the bend's
/// perpendicular basis `e1`, `e2` with their images `p1`, `p2` in a B-scan (a displacement v of
/// the centre line moves its crossing with the B-scan plane by v − (v.y / a.y)·a).
struct BendFit<'a, S: Fn(Vector3<f64>) -> NeedleShape> {
    volume: &'a Volume,
    model: &'a NeedleModel,
    pairs: &'a [BoxPair],
    straight: &'a [ExpectedBox],
    shape: &'a S,
    basis: [Vector3<f64>; 2],
    images: [Vector3<f64>; 2],
}

impl<'a, S: Fn(Vector3<f64>) -> NeedleShape> BendFit<'a, S> {
    /// Rounds of refinement against the bent needle's own boxes.
    const REFINEMENTS: usize = 5;

    fn new(volume: &'a Volume, model: &'a NeedleModel, pairs: &'a [BoxPair], straight: &'a [ExpectedBox], shape: &'a S, a: &Vector3<f64>) -> Self {
        let [sx, _, sz] = volume.voxel_size;
        let e1 = a.cross(&Vector3::z()).try_normalize(1e-9).unwrap_or_else(Vector3::x);
        let e2 = a.cross(&e1);
        let in_plane = |v: &Vector3<f64>| {
            let p = v - a * (v.y / a.y);
            Vector3::new(p.x / sx, 0.0, p.z / sz)
        };
        Self { volume, model, pairs, straight, shape, basis: [e1, e2], images: [in_plane(&e1), in_plane(&e2)] }
    }

    fn bend_of(&self, c1: f64, c2: f64) -> Vector3<f64> {
        self.basis[0] * c1 + self.basis[1] * c2
    }

    /// The centre each box has on the needle bent by (c1, c2) (its own boxes: the cut and the
    /// bevel follow the bend), or where that needle misses the B-scan, the straight one's moved
    /// by the linear model.
    fn centres(&self, c1: f64, c2: f64) -> Vec<Vector3<f64>> {
        let boxes = needle_boxes(self.volume, self.model, &(self.shape)(self.bend_of(c1, c2)));
        let [p1, p2] = self.images;
        self.pairs
            .iter()
            .map(|p| match boxes.iter().find(|e| e.bscan == p.bscan) {
                Some(e) => box_centre(&e.bbox),
                None => {
                    let straight = self.straight.iter().find(|e| e.bscan == p.bscan).map_or(p.detected, |e| box_centre(&e.bbox));
                    straight + (p1 * c1 + p2 * c2) * p.w
                }
            })
            .collect()
    }

    fn residuals(&self, x: &Vector4<f64>, centres: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
        self.pairs.iter().zip(centres).map(|(p, c)| p.detected - c - Vector3::new(x[0], 0.0, x[1])).collect()
    }

    /// Gauss–Newton from the straight needle on the `kept` boxes: the first step with the linear
    /// model's Jacobian, the others with the bent needle's own (finite differences of its boxes).
    fn refine(&self, kept: &[bool]) -> Result<Refined, BendError> {
        let [p1, p2] = self.images;
        let mut jacobians: Vec<[Vector3<f64>; 2]> = self.pairs.iter().map(|p| [p1 * p.w, p2 * p.w]).collect();
        let mut x: Vector4<f64> = Vector4::zeros();
        let mut at_x = self.centres(0.0, 0.0);
        let mut inverse = Matrix4::zeros();
        for round in 0..=Self::REFINEMENTS {
            if round > 0 {
                let h = 1e-3 * (x[2].abs() + x[3].abs()) + 10.0;
                let (d1, d2) = (self.centres(x[2] + h, x[3]), self.centres(x[2], x[3] + h));
                jacobians = (0..self.pairs.len()).map(|i| [(d1[i] - at_x[i]) / h, (d2[i] - at_x[i]) / h]).collect();
            }
            let (step, inv) = solve(&self.residuals(&x, &at_x), &jacobians, kept).ok_or(BendError::Degenerate)?;
            x += step;
            inverse = inv;
            at_x = self.centres(x[2], x[3]);
        }
        Ok((x, inverse, self.residuals(&x, &at_x)))
    }
}

/// χ² with two degrees of freedom at 95 %.
const CHI2_2DOF_95: f64 = 5.991;

/// Distance behind `tip` along `-axis` at which the straight needle crosses the ILM (m), or
/// `None` when the tip is not under it.
fn length_under_ilm(tip: &Vector3<f64>, axis: &Vector3<f64>, ilm_z: &impl Fn(f64, f64) -> Option<f64>) -> Option<f64> {
    const STEP: f64 = 2e-6;
    let under = |u: f64| {
        let p = tip - axis * u;
        ilm_z(p.x, p.y).map(|z| p.z > z)
    };
    if under(0.0) != Some(true) {
        return None;
    }
    let outside = (1..2000).map(|i| i as f64 * STEP).find(|&u| under(u) == Some(false))?;
    // Bisect the last step down to a nanometre.
    let (mut lo, mut hi) = (outside - STEP, outside);
    while hi - lo > 1e-9 {
        let mid = 0.5 * (lo + hi);
        if under(mid) == Some(false) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Some(0.5 * (lo + hi))
}
