//! The registration's two stages: the coarse search of lateral shifts and the robust
//! Levenberg–Marquardt refinement with its covariance (see the parent module).

use super::{condition_number, solve3, solve6, CellChange, ReferenceSurface, RegistrationError, RegistrationOptions, ReliefMotion, SurfaceRegistration};
use nalgebra::{Matrix3, Matrix6, Vector2, Vector3, Vector6};

/// The lateral shift, on a square of shifts around `start`'s, whose residuals — the current relief
/// minus the reference's shifted, their least-squares plane removed — have the least
/// variance; the plane is the returned start's. `start` itself when no shift has enough cells.
pub(super) fn coarse_search(cells: &[CellChange], reference: &ReferenceSurface, start: &ReliefMotion, options: &RegistrationOptions) -> ReliefMotion {
    let stride = options.search_stride.max(1);
    let cell = reference.cell();
    let on_stride = |v: f64| ((v / cell) as usize).is_multiple_of(stride);
    let sub: Vec<&CellChange> = cells.iter().filter(|c| on_stride(c.x) && on_stride(c.y)).collect();
    let needed = (options.min_cells / (stride * stride)).max(sub.len() / 2).max(4);
    let centre = reference.centre();
    let steps = if options.search_step > 0.0 { (options.search_radius / options.search_step).floor().clamp(0.0, 100.0) as i64 } else { 0 };
    let mut best: Option<(f64, Vector2<f64>, Vector3<f64>)> = None;
    for iy in -steps..=steps {
        for ix in -steps..=steps {
            let d = start.shift + Vector2::new(ix as f64, iy as f64) * options.search_step;
            let (mut a, mut b, mut rr, mut n) = (Matrix3::zeros(), Vector3::zeros(), 0.0, 0usize);
            for c in &sub {
                let Some((relief, _, _)) = reference.relief_at(c.x - d.x, c.y - d.y) else {
                    continue;
                };
                let r = c.value - relief;
                let phi = Vector3::new(1.0, c.x - centre.x, c.y - centre.y);
                a += phi * phi.transpose();
                b += phi * r;
                rr += r * r;
                n += 1;
            }
            if n < needed {
                continue;
            }
            let Some(coef) = solve3(&a, &b) else {
                continue;
            };
            let cost = (rr - coef.dot(&b)).max(0.0) / (n - 3) as f64;
            if best.as_ref().is_none_or(|(c, _, _)| cost < *c) {
                best = Some((cost, d, coef));
            }
        }
    }
    match best {
        Some((_, shift, plane)) => ReliefMotion { shift, twist: start.twist, plane },
        None => *start,
    }
}

/// One cell's residual and its Jacobian row in (d_x, d_y, φ, a, b, e).
struct Term {
    /// The current cell's index in the grid.
    cell: usize,
    r: f64,
    j: Vector6<f64>,
}

/// Residuals of every cell whose shifted place has a relief (module docs of the parent):
/// u = R_z(−φ)(x − c − d) + c, r = S[h − q](x) − ρ(u) − a − b·(x − c)_x − e·(x − c)_y.
fn evaluate(cells: &[CellChange], reference: &ReferenceSurface, m: &ReliefMotion) -> Vec<Term> {
    let c = reference.centre();
    let (sin, cos) = m.twist.sin_cos();
    cells
        .iter()
        .filter_map(|q| {
            let (px, py) = (q.x - c.x, q.y - c.y);
            let (wx, wy) = (px - m.shift.x, py - m.shift.y);
            let (ux, uy) = (cos * wx + sin * wy + c.x, -sin * wx + cos * wy + c.y);
            let (relief, gx, gy) = reference.relief_at(ux, uy)?;
            let r = q.value - relief - m.plane.x - m.plane.y * px - m.plane.z * py;
            // ∂r/∂d = ∇ρᵀ·R_z(−φ); ∂r/∂φ = −∇ρ·∂u/∂φ, ∂u/∂φ = (−sin·w_x + cos·w_y, −cos·w_x − sin·w_y).
            let jd = (gx * cos - gy * sin, gx * sin + gy * cos);
            let jphi = -(gx * (-sin * wx + cos * wy) + gy * (-cos * wx - sin * wy));
            Some(Term { cell: q.index, r, j: Vector6::new(jd.0, jd.1, jphi, -1.0, -px, -py) })
        })
        .collect()
}

/// 1.4826 × the median absolute residual, at least the heights' quantisation σ and a nanometre
/// (noise-free data).
fn robust_scale(terms: &[Term], cell: f64, options: &RegistrationOptions) -> f64 {
    let floor = quantisation_sigma(cell, options);
    let mut a: Vec<f64> = terms.iter().map(|t| t.r.abs()).collect();
    if a.is_empty() {
        return f64::NAN;
    }
    let median = crate::stats::upper_median_in_place(&mut a).unwrap_or(f64::NAN);
    (1.4826 * median).max(floor).max(1e-9)
}

/// The heights' quantisation σ, quantum/√12, after the smoothing (which averages it over about
/// 4π·s² cells, s the smoothing's σ in cells of size `cell`).
fn quantisation_sigma(cell: f64, options: &RegistrationOptions) -> f64 {
    let cells = (options.smoothing / cell).max(0.0);
    options.height_resolution / 12f64.sqrt() / (4.0 * std::f64::consts::PI * cells * cells).max(1.0).sqrt()
}

/// Huber weight of a residual at `scale`, none beyond the cut-off.
fn weight(r: f64, scale: f64, options: &RegistrationOptions) -> f64 {
    let x = (r / scale).abs();
    if x <= options.huber {
        1.0
    } else if x <= options.reject_beyond {
        options.huber / x
    } else {
        0.0
    }
}

/// Mean Huber loss (constant beyond the cut-off) of the residuals at `scale`.
fn cost(terms: &[Term], scale: f64, options: &RegistrationOptions) -> f64 {
    let k = options.huber;
    let rho = |x: f64| if x <= k { 0.5 * x * x } else { k * x - 0.5 * k * k };
    let cap = rho(options.reject_beyond);
    let sum: f64 = terms.iter().map(|t| rho((t.r / scale).abs()).min(cap)).sum();
    sum / terms.len().max(1) as f64
}

fn normal_equations(terms: &[Term], scale: f64, options: &RegistrationOptions) -> (Matrix6<f64>, Vector6<f64>) {
    let (mut h, mut g) = (Matrix6::zeros(), Vector6::zeros());
    for t in terms {
        let w = weight(t.r, scale, options);
        if w > 0.0 {
            h += w * t.j * t.j.transpose();
            g += w * t.r * t.j;
        }
    }
    (h, g)
}

fn apply(m: &ReliefMotion, delta: &Vector6<f64>) -> ReliefMotion {
    ReliefMotion::from_vector(&(m.to_vector() + delta))
}

/// Robust Levenberg–Marquardt from `start`, then the covariance (module docs).
pub(super) fn refine(
    cells: &[CellChange],
    reference: &ReferenceSurface,
    start: ReliefMotion,
    options: &RegistrationOptions,
) -> Result<SurfaceRegistration, RegistrationError> {
    let centre = reference.centre();
    let needed = options.min_cells;
    let spread = cells.iter().map(|q| (q.x - centre.x).powi(2) + (q.y - centre.y).powi(2)).sum::<f64>() / cells.len().max(1) as f64;
    let lever = spread.sqrt().max(1e-4);
    let (mut m, mut terms) = (start, evaluate(cells, reference, &start));
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let mut converged = false;
    while iterations < options.max_iterations {
        iterations += 1;
        if terms.len() < needed {
            return Err(RegistrationError::TooFewCells { found: terms.len(), needed });
        }
        let scale = robust_scale(&terms, reference.cell(), options);
        let (h, g) = normal_equations(&terms, scale, options);
        let current = cost(&terms, scale, options);
        let mut step = None;
        for _ in 0..10 {
            let mut damped = h;
            for k in 0..6 {
                damped[(k, k)] += lambda * h[(k, k)].max(1e-30);
            }
            let Some(delta) = solve6(&damped, &(-g)) else {
                lambda *= 10.0;
                continue;
            };
            let candidate = apply(&m, &delta);
            let next = evaluate(cells, reference, &candidate);
            if next.len() >= needed && cost(&next, scale, options) <= current {
                (m, terms) = (candidate, next);
                lambda = (lambda / 3.0).max(1e-12);
                step = Some(delta[0].hypot(delta[1]) + delta[3].abs() + (delta[2].abs() + delta[4].abs() + delta[5].abs()) * lever);
                break;
            }
            lambda *= 4.0;
        }
        // No step lowers the cost: at its minimum (to the damping's resolution).
        if step.is_none_or(|s| s < options.tolerance) {
            converged = true;
            break;
        }
    }
    if !converged {
        return Err(RegistrationError::NotConverged(iterations));
    }
    covariance(&terms, reference, m, lever, iterations, options)
}

/// σ̂²·(JᵀWJ)⁻¹ at the solution, inflated by the residuals' spatial correlation.
fn covariance(
    terms: &[Term],
    reference: &ReferenceSurface,
    motion: ReliefMotion,
    lever: f64,
    iterations: usize,
    options: &RegistrationOptions,
) -> Result<SurfaceRegistration, RegistrationError> {
    let scale = robust_scale(terms, reference.cell(), options);
    let (h, _) = normal_equations(terms, scale, options);
    let (mut sw, mut swrr, mut fitted) = (0.0, 0.0, 0usize);
    for t in terms {
        let w = weight(t.r, scale, options);
        sw += w;
        swrr += w * t.r * t.r;
        fitted += usize::from(w > 0.0);
    }
    if fitted < options.min_cells || !(sw > 6.0) {
        return Err(RegistrationError::TooFewCells { found: fitted, needed: options.min_cells });
    }
    let scaling = Matrix6::from_diagonal(&Vector6::new(1.0, 1.0, 1.0 / lever, 1.0, 1.0 / lever, 1.0 / lever));
    let condition = condition_number(&(scaling * h * scaling));
    if !(condition <= options.max_condition) {
        return Err(RegistrationError::IllConditioned(condition));
    }
    let Some(inverse) = h.try_inverse() else {
        return Err(RegistrationError::IllConditioned(f64::INFINITY));
    };
    let sigma2 = (swrr / (sw - 6.0)).max(quantisation_sigma(reference.cell(), options).powi(2));
    let (inflation, structure) = correlation_inflation(terms, reference, scale, options);
    if !(structure <= options.max_residual_structure) {
        return Err(RegistrationError::StructuredResiduals(structure));
    }
    Ok(SurfaceRegistration {
        motion,
        centre: reference.centre(),
        translation: Vector3::new(motion.shift.x, motion.shift.y, motion.plane.x),
        covariance: inverse * (sigma2 * inflation),
        residual_sigma: sigma2.sqrt(),
        correlation_inflation: inflation,
        cells: fitted,
        iterations,
    })
}

/// The variance inflation of the fit over a field whose neighbouring cells' residuals correlate
/// with ρ_x, ρ_y (lag one along each grid axis, from the residuals clipped at the Huber threshold):
/// for a Gaussian-shaped correlation exp(−δ²/(4s²)) — what smoothing white noise with a Gaussian of
/// σ = s cells gives — the fit's variance is 4π·s_x·s_y times that of independent cells, with
/// s² = −1/(4 ln ρ); at least 1. Returns the factor and its ratio to the factor the smoothing
/// alone explains (`smoothing_cells`: the smoothing's σ in cells), the residuals' structure.
fn correlation_inflation(terms: &[Term], reference: &ReferenceSurface, scale: f64, options: &RegistrationOptions) -> (f64, f64) {
    let smoothing_cells = options.smoothing / reference.cell();
    let (nx, ny) = reference.dims();
    let mut field = vec![f64::NAN; nx * ny];
    let clip = options.huber * scale;
    for t in terms {
        if weight(t.r, scale, options) > 0.0 {
            if let Some(v) = field.get_mut(t.cell) {
                *v = t.r.clamp(-clip, clip);
            }
        }
    }
    let lag = |dx: usize, dy: usize| -> f64 {
        let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
        for y in 0..ny.saturating_sub(dy) {
            for x in 0..nx.saturating_sub(dx) {
                let (a, b) = (field[y * nx + x], field[(y + dy) * nx + x + dx]);
                if a.is_finite() && b.is_finite() {
                    sab += a * b;
                    saa += a * a;
                    sbb += b * b;
                }
            }
        }
        if saa > 0.0 && sbb > 0.0 {
            (sab / (saa * sbb).sqrt()).clamp(1e-6, 0.9999)
        } else {
            0.0
        }
    };
    let (rx, ry) = (lag(1, 0), lag(0, 1));
    let length2 = |rho: f64| -1.0 / (4.0 * rho.ln());
    let factor = (4.0 * std::f64::consts::PI * (length2(rx) * length2(ry)).sqrt()).max(1.0);
    let explained = (4.0 * std::f64::consts::PI * smoothing_cells * smoothing_cells).max(1.0);
    (factor, factor / explained)
}
