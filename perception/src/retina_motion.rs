//! The retina's rigid motion under the OCT: the ILM surface of one volume registered against the
//! ILM surface of a reference volume (both [`SurfaceGrid`]s, thesis §5.4.3).
//!
//! The OCT and the robot are fixed in the room, so a retina that moves in the volume frame is eye
//! motion; SR-CONSIST turns its lateral part into the trocar's displacement by an eye rotation.
//!
//! Why not a rigid fit of the height maps: the retina is nearly a sphere about the eye centre, and
//! a rotation of the globe about that centre maps the sphere onto itself — its height map does not
//! change where it is a sphere; only its relief (the ILM's bumps) slides. And the ILM is detected
//! to whole voxels, so the heights carry a quantisation pattern fixed to the OCT's voxel grid: it
//! stays where it is while the relief slides. A rigid fit of the current heights to the
//! reference's, shifted, compares that pattern with a shifted copy of itself and prefers no
//! motion (measured on rendered volumes: 0.5° read as 4–48 µm instead of 94 µm).
//!
//! Model: the current surface's relief is the reference's relief slid, plus a plane,
//!
//!   S[h − q](x) = ρ(u) + a + b·(x − c)_x + e·(x − c)_y,   u = R_z(−φ)·(x − c − d) + c,
//!
//! with q the reference's static part — its least-squares sphere, then a quadric of the rest (the
//! sphere's own higher orders are static under a rotation and must not be read as relief) —, S a
//! Gaussian smoothing, ρ = S[h₀ − q] the reference's relief, d the lateral displacement of the
//! relief at the centre c of the reference's usable cells, φ the twist about the viewing axis and
//! the plane (a, b, e) the axial shift and the tilts. A quadric shifted is the same quadric plus a
//! plane, so an eye translation fits the same model as a rotation: either way d is measured by the
//! relief, the only part of the surface that a rotation moves. At no motion both sides are the
//! same numbers cell by cell, quantisation and all (where the needle's footprints agree). Both
//! reliefs are smoothed alike, so the smoothing does not bias the slide, and neither surface's
//! noise enters both sides of a residual (which would pull the fit toward no motion). The six
//! parameters minimise Σ ρ_Huber(r) by Levenberg–Marquardt (iteratively reweighted), with ρ and its
//! gradient interpolated bilinearly. The reported z is the retinal point's own axial motion,
//! a + ∇q(c)·d (it slides along the static part).
//!
//! Robustness: cells under and near the needle (its tip's dimple on the ILM before puncture and its
//! shadow behind the tip, [`NeedleFootprint`]) are excluded in both surfaces, outliers are
//! down-weighted (Huber) and dropped beyond a multiple of the robust residual scale. A shift larger
//! than the relief's basin is found first by a coarse search of lateral shifts (the residuals'
//! plane removed at each).
//!
//! Uncertainty: σ̂²·(JᵀWJ)⁻¹ with σ̂ the weighted residual scale (at least the heights'
//! quantisation σ), inflated by the residuals' measured spatial correlation between neighbouring
//! cells (the smoothing's and any other: an effective-sample-size factor from a Gaussian-shaped
//! correlation fitted to the lag-one correlations). It comes from the data alone; the lateral part
//! of JᵀWJ is the relief's slope. Refused ([`RegistrationError`]): too few cells, a relief whose
//! slope is mostly its own noise (it would read every slide short), residuals with more structure
//! than the smoothing explains, an ill-conditioned normal matrix. The covariance treats the errors
//! left as independent; on rendered volumes (BENCHMARKS.md) it understated the error 2–5×, most
//! for slides under 0.5° of eye rotation, which it reads short: the ILM's voxel quantisation
//! changes little while its weak relief slides a little. On synthetic surfaces it reads slides about 1.3σ
//! long: the smoothing's windows are one-sided at the field's edges and read the relief inward of
//! the cell, which cancels at no motion and not across a slide. A local linear smoothing (a plane
//! per window) removes that there, but on rendered volumes it left out half the cells (the rims
//! of the needle's footprint) and read ±2° slides worse (BENCHMARKS.md), so the mean is kept.

use crate::surface::SurfaceGrid;
use nalgebra::{Matrix2, Matrix3, Matrix6, Vector2, Vector3, Vector6};

mod fit;

/// The part of the retina a needle disturbs in one volume: the ILM dimple around its tip (before
/// puncture the ILM indents under the tip over a few hundred µm) and its shadow along its xy
/// projection behind the tip, where the retina is not imaged (only interpolated).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedleFootprint {
    /// The tip's (x, y) in the grid's frame (m).
    pub tip: Vector2<f64>,
    /// Unit xy direction from the tip back toward the needle's base; `None` for a needle seen end
    /// on or of unknown direction (no shadow band, only the disc).
    pub back: Option<Vector2<f64>>,
    /// Radius of the disc around the tip left out (m).
    pub dimple_radius: f64,
    /// Half-width of the shadow band left out (m).
    pub shadow_half_width: f64,
}

impl NeedleFootprint {
    /// The dimple's default radius: the membrane spreads the push over a Gaussian of a few hundred
    /// µm (≈ 0.3 mm for a 30G needle), so 0.9 mm leaves out all but ~1 % of it.
    pub const DIMPLE_RADIUS: f64 = 0.9e-3;
    /// The shadow band's default half-width: a needle's radius with a margin for its axis's error.
    pub const SHADOW_HALF_WIDTH: f64 = 0.45e-3;

    /// A footprint of a tip (frame of the grid) and a needle axis (base → tip) with the default
    /// radii; an axis with no horizontal part gives no shadow band.
    pub fn new(tip: &Vector3<f64>, axis: Option<&Vector3<f64>>) -> Self {
        let back = axis.and_then(|a| Vector2::new(-a.x, -a.y).try_normalize(1e-6));
        Self { tip: Vector2::new(tip.x, tip.y), back, dimple_radius: Self::DIMPLE_RADIUS, shadow_half_width: Self::SHADOW_HALF_WIDTH }
    }

    /// Whether the point (x, y) lies in the footprint.
    pub fn covers(&self, x: f64, y: f64) -> bool {
        let d = Vector2::new(x, y) - self.tip;
        if !(d.norm() > self.dimple_radius) {
            return true;
        }
        self.back.is_some_and(|b| d.dot(&b) > 0.0 && (d.x * b.y - d.y * b.x).abs() < self.shadow_half_width)
    }
}

/// Tuning of the registration (metres, or multiples of the robust residual scale).
#[derive(Debug, Clone, PartialEq)]
pub struct RegistrationOptions {
    /// Fewest usable cells (of the current surface, each with a reference height and relief) to fit.
    pub min_cells: usize,
    /// Half-width of the square of lateral shifts tried by the coarse search around the initial
    /// guess, and its step.
    pub search_radius: f64,
    pub search_step: f64,
    /// The coarse search uses every n-th cell along each grid axis.
    pub search_stride: usize,
    /// Gaussian σ of the smoothing of both reliefs: well below the relief's own scale (bumps are
    /// ≥ 0.5 mm wide), enough to average the heights' quantisation out of the relief's gradient.
    pub smoothing: f64,
    /// Huber threshold and the cut-off beyond which a residual gets no weight (both × scale).
    pub huber: f64,
    pub reject_beyond: f64,
    /// Levenberg–Marquardt iterations and the step (m; the twist and the tilts × the cells'
    /// lever) that ends them.
    pub max_iterations: usize,
    pub tolerance: f64,
    /// Largest condition number of the normal matrix (twist and tilts scaled by the lever).
    pub max_condition: f64,
    /// The heights' quantum (m): the volume's axial voxel size. A surface detected to whole
    /// voxels gives the same heights in volumes of a retina at rest, so the residuals' scale can
    /// come out zero; it is taken as at least the quantisation's σ, quantum/√12.
    pub height_resolution: f64,
    /// Largest ratio of the residuals' correlation inflation to the one the smoothing alone gives:
    /// beyond it the residuals are structure the model does not explain (the surface changed
    /// otherwise, e.g. a segmentation that merged something into the ILM), not noise, and the
    /// fit is refused.
    pub max_residual_structure: f64,
    /// Least ratio of the reference relief's slope power to the power its noise alone would give
    /// it: below it the relief's gradient — the fit's only information about a slide — is mostly
    /// noise, and a slide would be underestimated by the factor snr/(1 + snr) or missed.
    pub min_relief_snr: f64,
}

impl Default for RegistrationOptions {
    fn default() -> Self {
        Self {
            min_cells: 300,
            search_radius: 0.6e-3,
            search_step: 100e-6,
            search_stride: 3,
            smoothing: 120e-6,
            huber: 1.345,
            reject_beyond: 6.0,
            max_iterations: 40,
            tolerance: 1e-7,
            max_condition: 1e10,
            height_resolution: 0.0,
            max_residual_structure: 4.0,
            min_relief_snr: 4.0,
        }
    }
}

/// Why two surfaces were not registered.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RegistrationError {
    #[error("the surfaces' grids differ (cell size or dimensions)")]
    GridMismatch,
    #[error("{found} usable cells, at least {needed} needed")]
    TooFewCells { found: usize, needed: usize },
    #[error("the fit is ill-conditioned (condition number {0:.2e})")]
    IllConditioned(f64),
    #[error("the reference's relief is too flat to measure a slide (its slope's power is {0:.1}× its noise's)")]
    FlatRelief(f64),
    #[error("the fit did not converge in {0} iterations")]
    NotConverged(usize),
    #[error("the residuals are structured ({0:.1}× the correlation the smoothing explains): the surface changed in a way a slide does not explain")]
    StructuredResiduals(f64),
}

/// The fitted parameters: the relief's lateral displacement `shift` at the reference's centre, the
/// `twist` about z, and the plane (offset at the centre, slopes along x and y) the current relief
/// stands above the slid reference's.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReliefMotion {
    pub shift: Vector2<f64>,
    pub twist: f64,
    pub plane: Vector3<f64>,
}

impl ReliefMotion {
    fn to_vector(self) -> Vector6<f64> {
        Vector6::new(self.shift.x, self.shift.y, self.twist, self.plane.x, self.plane.y, self.plane.z)
    }

    fn from_vector(v: &Vector6<f64>) -> Self {
        Self { shift: Vector2::new(v[0], v[1]), twist: v[2], plane: Vector3::new(v[3], v[4], v[5]) }
    }
}

/// One registration: the motion of the current surface against the reference, with its covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct SurfaceRegistration {
    pub motion: ReliefMotion,
    /// The retinal point the motion is measured at (on the reference ILM, grid frame).
    pub centre: Vector3<f64>,
    /// That point's displacement (m): `shift` laterally, axially the plane's offset plus its slide
    /// along the reference's quadric.
    pub translation: Vector3<f64>,
    /// Covariance of (d_x, d_y, φ, a, b, e) (m², rad², m², —).
    pub covariance: Matrix6<f64>,
    /// The weighted residual scale σ̂ (m) and the inflation for the residuals' spatial correlation.
    pub residual_sigma: f64,
    pub correlation_inflation: f64,
    /// Cells fitted (with a weight) and iterations run.
    pub cells: usize,
    pub iterations: usize,
}

impl SurfaceRegistration {
    /// One standard deviation of the lateral shift along its worst direction (m).
    pub fn lateral_sigma(&self) -> f64 {
        let block: Matrix2<f64> = self.covariance.fixed_view::<2, 2>(0, 0).into_owned();
        block.symmetric_eigen().eigenvalues.max().max(0.0).sqrt()
    }

    /// The rotation about the viewing axis z (rad).
    pub fn twist(&self) -> f64 {
        self.motion.twist
    }

    /// One standard deviation of the twist (rad).
    pub fn twist_sigma(&self) -> f64 {
        self.covariance[(2, 2)].max(0.0).sqrt()
    }
}

/// A reference ILM prepared for registration: its heights at the usable cells (the measured ones
/// off the needle's footprint, and the interpolated ones between them), its relief (heights minus
/// their sphere and a quadric of the rest, smoothed) with the relief's gradient, the static
/// part's slope at the centre and the cells' centre.
#[derive(Debug, Clone)]
pub struct ReferenceSurface {
    cell: f64,
    nx: usize,
    ny: usize,
    /// The static part (sphere and quadric) the relief is measured from.
    sphere: Option<Sphere>,
    quadric: Quadric,
    /// Relief and its gradient per cell; NaN where unusable.
    relief: Vec<f64>,
    gx: Vec<f64>,
    gy: Vec<f64>,
    centre: Vector3<f64>,
    /// The relief's slope power against its noise's (see `RegistrationOptions::min_relief_snr`).
    snr: f64,
    /// The static part's gradient at the centre.
    slope: Vector2<f64>,
    usable: usize,
}

impl ReferenceSurface {
    /// Prepare `grid` as the reference, leaving out the cells in `footprints`.
    pub fn new(grid: &SurfaceGrid, footprints: &[NeedleFootprint], options: &RegistrationOptions) -> Result<Self, RegistrationError> {
        let (nx, ny, cell) = (grid.nx, grid.ny, grid.cell);
        if grid.z.len() != nx * ny || grid.measured.len() != nx * ny || !(cell > 0.0) {
            return Err(RegistrationError::GridMismatch);
        }
        let cells = usable_cells(grid, footprints);
        let needed = options.min_cells.max(6);
        if cells.len() < needed {
            return Err(RegistrationError::TooFewCells { found: cells.len(), needed });
        }
        let n = cells.len() as f64;
        let mean = cells.iter().fold(Vector3::zeros(), |acc, c| acc + Vector3::new(c[0], c[1], c[2])) / n;
        // The static part: the sphere through the cells (the retina about the eye centre), then a
        // quadric of what is left; the relief is the rest.
        let sphere = Sphere::fit(&cells, &mean);
        let base = |x: f64, y: f64| sphere.as_ref().map_or(0.0, |s| s.height(x, y));
        let off_sphere: Vec<[f64; 3]> = cells.iter().map(|c| [c[0], c[1], c[2] - base(c[0], c[1])]).collect();
        let quadric = fit_quadric(&off_sphere, &Vector2::new(mean.x, mean.y)).ok_or(RegistrationError::IllConditioned(f64::INFINITY))?;
        let detrended: Vec<[f64; 3]> = off_sphere.iter().map(|c| [c[0], c[1], c[2] - quadric.at(c[0], c[1])]).collect();
        let relief = smooth(nx, ny, cell, &detrended, options.smoothing);
        let (gx, gy) = gradient(&relief, nx, ny, cell);
        let usable = relief.iter().filter(|v| v.is_finite()).count();
        let centre = Vector3::new(mean.x, mean.y, base(mean.x, mean.y) + quadric.at(mean.x, mean.y));
        let h = 1e-6;
        let sphere_slope = Vector2::new(base(mean.x + h, mean.y) - base(mean.x - h, mean.y), base(mean.x, mean.y + h) - base(mean.x, mean.y - h)) / (2.0 * h);
        let slope = sphere_slope + quadric.gradient_at_origin();
        let snr = relief_snr(&detrended, &relief, &gx, &gy, nx, cell, options.smoothing);
        Ok(Self { cell, nx, ny, sphere, quadric, relief, gx, gy, centre, snr, slope, usable })
    }

    /// The point the registrations' motions are measured at (grid frame, m).
    pub fn centre(&self) -> Vector3<f64> {
        self.centre
    }

    /// The relief's slope power against its noise's.
    pub fn relief_snr(&self) -> f64 {
        self.snr
    }

    /// Cells with a usable relief.
    pub fn usable_cells(&self) -> usize {
        self.usable
    }

    /// The static part's height at (x, y).
    fn static_height(&self, x: f64, y: f64) -> f64 {
        self.sphere.as_ref().map_or(0.0, |s| s.height(x, y)) + self.quadric.at(x, y)
    }

    /// A surface's relief against this reference's static part, smoothed as the reference's own:
    /// (x, y, relief, grid index) of every cell where it is defined.
    fn relief_of(&self, grid: &SurfaceGrid, footprints: &[NeedleFootprint], sigma: f64) -> Vec<CellChange> {
        let detrended: Vec<[f64; 3]> = usable_cells(grid, footprints).into_iter().map(|c| [c[0], c[1], c[2] - self.static_height(c[0], c[1])]).collect();
        let smoothed = smooth(self.nx, self.ny, self.cell, &detrended, sigma);
        (0..self.nx * self.ny)
            .filter(|&i| smoothed[i].is_finite())
            .map(|i| CellChange { x: ((i % self.nx) as f64 + 0.5) * self.cell, y: ((i / self.nx) as f64 + 0.5) * self.cell, value: smoothed[i], index: i })
            .collect()
    }

    /// Relief and its gradient (∂/∂x, ∂/∂y) at (x, y), bilinear between the four cell centres
    /// around it; `None` where any of them is unusable or outside the grid.
    pub(crate) fn relief_at(&self, x: f64, y: f64) -> Option<(f64, f64, f64)> {
        let fx = x / self.cell - 0.5;
        let fy = y / self.cell - 0.5;
        if !(fx >= 0.0 && fy >= 0.0) {
            return None;
        }
        let (ix, iy) = (fx.floor() as usize, fy.floor() as usize);
        if ix + 1 >= self.nx || iy + 1 >= self.ny {
            return None;
        }
        let (ax, ay) = (fx - ix as f64, fy - iy as f64);
        let i = iy * self.nx + ix;
        let corners = [i, i + 1, i + self.nx, i + self.nx + 1];
        let weights = [(1.0 - ax) * (1.0 - ay), ax * (1.0 - ay), (1.0 - ax) * ay, ax * ay];
        let mut out = (0.0, 0.0, 0.0);
        for (&c, &w) in corners.iter().zip(&weights) {
            out.0 += w * self.relief[c];
            out.1 += w * self.gx[c];
            out.2 += w * self.gy[c];
        }
        (out.0.is_finite() && out.1.is_finite() && out.2.is_finite()).then_some(out)
    }
}

/// A sphere seen from its inside (the retina from the vitreous): the height z of its far cap over
/// (x, y).
#[derive(Debug, Clone)]
struct Sphere {
    centre: Vector3<f64>,
    radius: f64,
    /// +1 when the cells lie on the cap of larger z, −1 otherwise.
    side: f64,
}

impl Sphere {
    /// Algebraic least-squares sphere |p|² = a·x + b·y + c·z + d (mm about `origin`); `None` when
    /// degenerate or when some cell's column misses it.
    fn fit(cells: &[[f64; 3]], origin: &Vector3<f64>) -> Option<Self> {
        let (mut m, mut v) = (nalgebra::Matrix4::<f64>::zeros(), nalgebra::Vector4::<f64>::zeros());
        for c in cells {
            let p = (Vector3::new(c[0], c[1], c[2]) - origin) * 1e3;
            let row = nalgebra::Vector4::new(p.x, p.y, p.z, 1.0);
            m += row * row.transpose();
            v += row * p.norm_squared();
        }
        let q = m.cholesky()?.solve(&v);
        let centre_mm = Vector3::new(q[0], q[1], q[2]) / 2.0;
        let radius_mm = (q[3] + centre_mm.norm_squared()).sqrt();
        if !radius_mm.is_finite() {
            return None;
        }
        let side = if origin.z >= origin.z + centre_mm.z * 1e-3 { 1.0 } else { -1.0 };
        let sphere = Self { centre: origin + centre_mm * 1e-3, radius: radius_mm * 1e-3, side };
        cells.iter().all(|c| sphere.height(c[0], c[1]).is_finite()).then_some(sphere)
    }

    fn height(&self, x: f64, y: f64) -> f64 {
        let r2 = self.radius * self.radius - (x - self.centre.x).powi(2) - (y - self.centre.y).powi(2);
        self.centre.z + self.side * r2.sqrt()
    }
}

/// A quadric z = q·(1, x, y, x², xy, y²) in coordinates about `origin`.
#[derive(Debug, Clone)]
struct Quadric {
    origin: Vector2<f64>,
    q: Vector6<f64>,
}

impl Quadric {
    fn at(&self, x: f64, y: f64) -> f64 {
        let (u, v) = ((x - self.origin.x) * 1e3, (y - self.origin.y) * 1e3);
        self.q.dot(&Vector6::new(1.0, u, v, u * u, u * v, v * v))
    }

    /// ∂z/∂x, ∂z/∂y at the origin (the fit is in mm).
    fn gradient_at_origin(&self) -> Vector2<f64> {
        Vector2::new(self.q[1], self.q[2]) * 1e3
    }
}

/// Least-squares quadric of the cells (coordinates in mm about `origin` for conditioning).
fn fit_quadric(cells: &[[f64; 3]], origin: &Vector2<f64>) -> Option<Quadric> {
    let (mut a, mut b) = (Matrix6::zeros(), Vector6::zeros());
    for c in cells {
        let (u, v) = ((c[0] - origin.x) * 1e3, (c[1] - origin.y) * 1e3);
        let phi = Vector6::new(1.0, u, v, u * u, u * v, v * v);
        a += phi * phi.transpose();
        b += phi * c[2];
    }
    solve6(&a, &b).map(|q| Quadric { origin: *origin, q })
}

/// The measured, finite cells of `grid` off every footprint, as (x, y, z) of their centres.
pub fn usable_cells(grid: &SurfaceGrid, footprints: &[NeedleFootprint]) -> Vec<[f64; 3]> {
    (0..grid.nx * grid.ny)
        .filter(|&i| grid.measured.get(i).copied().unwrap_or(false) && grid.z.get(i).is_some_and(|z| z.is_finite()))
        .map(|i| [((i % grid.nx) as f64 + 0.5) * grid.cell, ((i / grid.nx) as f64 + 0.5) * grid.cell, grid.z[i]])
        .filter(|c| !footprints.iter().any(|f| f.covers(c[0], c[1])))
        .collect()
}

/// Normalised Gaussian smoothing of the cells' values over a 2σ window; a cell gets a value where
/// the cells around it carry at least half of the window's weight (so the gaps between B-scans
/// fill, the needle's footprint and large holes do not). (A stricter threshold, against the
/// one-sided windows at edges, lost a third of the cells and measured worse on rendered volumes.)
fn smooth(nx: usize, ny: usize, cell: f64, cells: &[[f64; 3]], sigma: f64) -> Vec<f64> {
    let mut raw = vec![f64::NAN; nx * ny];
    for c in cells {
        raw[(c[1] / cell) as usize * nx + (c[0] / cell) as usize] = c[2];
    }
    let s = (sigma / cell).max(1e-3);
    let reach = (2.0 * s).ceil() as usize;
    let taps: Vec<f64> = (0..=reach).map(|d| (-((d * d) as f64) / (2.0 * s * s)).exp()).collect();
    // Separable: along x, then along y, carrying the weights so the normalisation stays exact.
    let pass = |values: &[f64], weights: &[f64], along_x: bool| -> (Vec<f64>, Vec<f64>) {
        let (mut v_out, mut w_out) = (vec![0.0; nx * ny], vec![0.0; nx * ny]);
        for iy in 0..ny {
            for ix in 0..nx {
                let (mut sv, mut sw) = (0.0, 0.0);
                let (pos, len) = if along_x { (ix, nx) } else { (iy, ny) };
                for j in pos.saturating_sub(reach)..(pos + reach + 1).min(len) {
                    let k = if along_x { iy * nx + j } else { j * nx + ix };
                    let t = taps[j.abs_diff(pos)];
                    sv += t * values[k];
                    sw += t * weights[k];
                }
                v_out[iy * nx + ix] = sv;
                w_out[iy * nx + ix] = sw;
            }
        }
        (v_out, w_out)
    };
    let weights: Vec<f64> = raw.iter().map(|v| if v.is_finite() { 1.0 } else { 0.0 }).collect();
    let values: Vec<f64> = raw.iter().map(|v| if v.is_finite() { *v } else { 0.0 }).collect();
    let (vx, wx) = pass(&values, &weights, true);
    let (vy, wy) = pass(&vx, &wx, false);
    let full: f64 = taps.iter().skip(1).fold(taps[0], |acc, t| acc + 2.0 * t).powi(2);
    vy.iter().zip(&wy).map(|(v, w)| if *w >= 0.5 * full { v / w } else { f64::NAN }).collect()
}

/// The relief's mean squared slope over the power that smoothing the cells' own noise alone gives
/// it: the noise σ_n per cell from the robust spread of the cells about the smoothed relief, and
/// a Gaussian smoothing of s cells gives white noise a slope variance σ_n²/(8π·s⁴·cell²) per axis.
fn relief_snr(cells: &[[f64; 3]], relief: &[f64], gx: &[f64], gy: &[f64], nx: usize, cell: f64, sigma: f64) -> f64 {
    let mut spread: Vec<f64> = cells
        .iter()
        .filter_map(|c| relief.get((c[1] / cell) as usize * nx + (c[0] / cell) as usize).map(|r| (c[2] - r).abs()))
        .filter(|d| d.is_finite())
        .collect();
    let slopes: Vec<f64> = gx.iter().zip(gy).map(|(x, y)| x * x + y * y).filter(|p| p.is_finite()).collect();
    if spread.is_empty() || slopes.is_empty() {
        return 0.0;
    }
    let noise = 1.4826 * crate::stats::upper_median_in_place(&mut spread).unwrap_or(0.0);
    let s = (sigma / cell).max(0.5);
    let noise_power = 2.0 * noise * noise / (8.0 * std::f64::consts::PI * s.powi(4) * cell * cell);
    let power = slopes.iter().sum::<f64>() / slopes.len() as f64;
    if noise_power > 0.0 {
        power / noise_power
    } else {
        f64::INFINITY
    }
}

/// Central differences of `z` (one-sided at a missing neighbour; NaN with neither).
fn gradient(z: &[f64], nx: usize, ny: usize, cell: f64) -> (Vec<f64>, Vec<f64>) {
    let at = |x: isize, y: isize| -> f64 {
        if x < 0 || y < 0 || x as usize >= nx || y as usize >= ny {
            f64::NAN
        } else {
            z[y as usize * nx + x as usize]
        }
    };
    let diff = |minus: f64, centre: f64, plus: f64| -> f64 {
        if plus.is_finite() && minus.is_finite() {
            (plus - minus) / (2.0 * cell)
        } else if plus.is_finite() {
            (plus - centre) / cell
        } else {
            (centre - minus) / cell
        }
    };
    let mut gx = vec![f64::NAN; nx * ny];
    let mut gy = vec![f64::NAN; nx * ny];
    for y in 0..ny as isize {
        for x in 0..nx as isize {
            let c = at(x, y);
            if c.is_finite() {
                let i = y as usize * nx + x as usize;
                gx[i] = diff(at(x - 1, y), c, at(x + 1, y));
                gy[i] = diff(at(x, y - 1), c, at(x, y + 1));
            }
        }
    }
    (gx, gy)
}

/// One current cell prepared for the fit: its centre, the current surface's relief there
/// (against the reference's static part, smoothed as the reference's relief) and its grid index.
pub(crate) struct CellChange {
    pub x: f64,
    pub y: f64,
    pub value: f64,
    pub index: usize,
}

/// Register `current` (leaving out `footprints`, its own needle's) against `reference`, starting
/// from `initial` (e.g. the previous volume's motion; `None`: no motion). See the module docs.
pub fn register(
    current: &SurfaceGrid,
    footprints: &[NeedleFootprint],
    reference: &ReferenceSurface,
    initial: Option<&ReliefMotion>,
    options: &RegistrationOptions,
) -> Result<SurfaceRegistration, RegistrationError> {
    if current.nx != reference.nx || current.ny != reference.ny || (current.cell - reference.cell).abs() > 1e-12 {
        return Err(RegistrationError::GridMismatch);
    }
    if !(reference.snr >= options.min_relief_snr) {
        return Err(RegistrationError::FlatRelief(reference.snr));
    }
    let cells = reference.relief_of(current, footprints, options.smoothing);
    let needed = options.min_cells.max(7);
    if cells.len() < needed {
        return Err(RegistrationError::TooFewCells { found: cells.len(), needed });
    }
    let start = fit::coarse_search(&cells, reference, &initial.copied().unwrap_or_default(), options);
    let mut registration = fit::refine(&cells, reference, start, options)?;
    let d = registration.motion.shift;
    registration.translation = Vector3::new(d.x, d.y, registration.motion.plane.x + reference.slope.dot(&d));
    Ok(registration)
}

/// The parts of `ReferenceSurface` the fit needs.
impl ReferenceSurface {
    pub(crate) fn cell(&self) -> f64 {
        self.cell
    }

    pub(crate) fn dims(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }
}

/// Symmetric eigen-decomposition's condition number (∞ for a singular or indefinite matrix).
pub(crate) fn condition_number(m: &Matrix6<f64>) -> f64 {
    let e = m.symmetric_eigen().eigenvalues;
    let (lo, hi) = (e.min(), e.max());
    if lo > 0.0 {
        hi / lo
    } else {
        f64::INFINITY
    }
}

/// Solve a 3 × 3 system; `None` when singular.
pub(crate) fn solve3(a: &Matrix3<f64>, b: &Vector3<f64>) -> Option<Vector3<f64>> {
    a.lu().solve(b)
}

/// Solve a 6 × 6 system by Cholesky; `None` when not positive definite.
pub(crate) fn solve6(a: &Matrix6<f64>, b: &Vector6<f64>) -> Option<Vector6<f64>> {
    a.cholesky().map(|c| c.solve(b))
}
