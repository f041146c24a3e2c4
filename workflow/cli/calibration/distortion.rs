//! `subretinal calibrate-oct`: the galvanometer distortion of Eq. 4.1 from a flat glass-slide
//! scan (a NIfTI file, or a simulated slide whose pivots are known, so the error is reported too).

use super::*;
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateOctArgs {
    /// Raw NIfTI scans of a flat glass slide: one (single-scan calibration) or four, in the
    /// reversal orientations (as placed, turned 180° about z, turned over about y, turned over
    /// about x). Without files a simulated slide is rendered.
    pub files: Vec<PathBuf>,
    #[arg(long)]
    pub json: bool,
    /// Seed of the simulated slide's speckle and flatness error.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Simulated slide: scan it in the four reversal orientations and calibrate from all four
    /// (cancels the slide's own ±3 µm form; needed for pivots within 1 %).
    #[arg(long)]
    pub reversal: bool,
    /// Simulated slide: lateral scan range, 3 or 4 mm.
    #[arg(long, default_value_t = 3)]
    pub field_mm: u8,
}

/// The result of a distortion calibration (mm, µm and % at the edges only).
#[derive(Debug, Clone, Serialize)]
pub struct OctCalibrationReport {
    pub source: String,
    /// Number of slide scans used (1, or 4 for the reversal calibration).
    pub scans: usize,
    pub x_c_mm: f64,
    pub z_xc_mm: f64,
    pub y_c_mm: f64,
    pub z_yc_mm: f64,
    /// Only for a simulated slide: |estimate − truth| / truth per parameter (%).
    pub error_pct: Option<[f64; 4]>,
    /// Apparent curvature of the slide (peak-to-valley of the quadratic part of a quadric fitted
    /// to the detected top surface over the field), raw and after Eq. 4.1 with the calibration
    /// (first scan).
    pub curvature_pv_before_um: f64,
    pub curvature_pv_after_um: f64,
    /// Only for a simulated slide: peak-to-valley of an ideally flat plane seen through the
    /// true distortion and corrected with the estimated one (the model's residual).
    pub model_flatness_pv_um: Option<f64>,
    pub wall_ms: f64,
}

/// Raw top surface of a slide per A-scan (sub-voxel line fit), as raw positions.
fn slide_surface_raw(volume: &Volume) -> Vec<Vector3<f64>> {
    detect_slide_surface(volume)
}

/// Peak-to-valley (m) over the points' lateral extent of the quadratic part of the quadric
/// z = c0 + c1 x + c2 y + c3 x² + c4 y² + c5 xy fitted by least squares.
fn curvature_pv(points: &[Vector3<f64>]) -> Option<f64> {
    if points.len() < 12 {
        return None;
    }
    let n = points.len() as f64;
    let (mx, my) = (points.iter().map(|p| p.x).sum::<f64>() / n, points.iter().map(|p| p.y).sum::<f64>() / n);
    let row = |p: &Vector3<f64>| {
        let (x, y) = ((p.x - mx) * 1e3, (p.y - my) * 1e3);
        SVector::<f64, 6>::from([1.0, x, y, x * x, y * y, x * y])
    };
    let mut ata = SMatrix::<f64, 6, 6>::zeros();
    let mut atb = SVector::<f64, 6>::zeros();
    for p in points {
        let r = row(p);
        ata += r * r.transpose();
        atb += r * p.z;
    }
    let c = ata.lu().solve(&atb)?;
    let (lo, hi) = points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
        let r = row(p);
        let q = c[3] * r[3] + c[4] * r[4] + c[5] * r[5];
        (lo.min(q), hi.max(q))
    });
    Some(hi - lo)
}

/// Calibrate the distortion of a slide volume and measure the curvature before and after.
pub fn calibrate_slide(volume: &Volume, truth: Option<&Distortion>, source: &str) -> Result<OctCalibrationReport> {
    let t0 = Instant::now();
    let d = calibrate_distortion(volume).context("distortion calibration failed")?;
    let wall_ms = t0.elapsed().as_secs_f64() * 1e3;
    report(volume, 1, d, truth, source, wall_ms)
}

/// Calibrate from four slide scans in the reversal orientations
/// ([`perception::distortion::calibrate_distortion_reversal`]); curvature on the first scan.
pub fn calibrate_slide_reversal(volumes: &[Volume], truth: Option<&Distortion>, source: &str) -> Result<OctCalibrationReport> {
    let t0 = Instant::now();
    let d = calibrate_distortion_reversal(volumes).context("reversal distortion calibration failed")?;
    let wall_ms = t0.elapsed().as_secs_f64() * 1e3;
    let first = volumes.first().context("no slide scans")?;
    report(first, volumes.len(), d, truth, source, wall_ms)
}

fn report(volume: &Volume, scans: usize, d: Distortion, truth: Option<&Distortion>, source: &str, wall_ms: f64) -> Result<OctCalibrationReport> {
    let raw = slide_surface_raw(volume);
    let corrected: Vec<Vector3<f64>> = raw.iter().map(|p| correct(&d, p)).collect();
    let before = curvature_pv(&raw).context("too few slide surface points to measure the curvature")?;
    let after = curvature_pv(&corrected).context("too few slide surface points to measure the curvature")?;
    let (error_pct, model_flatness_pv_um) = match truth {
        Some(t) => {
            let pct = |e: f64, t: f64| (e - t).abs() / t.abs() * 100.0;
            let g = GalvoDistortion::new(*t);
            let [nx, ny, _] = volume.dims;
            let [sx, sy, _] = volume.voxel_size;
            let depth = 0.3e-3;
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for iy in (0..ny).step_by(4) {
                for ix in (0..nx).step_by(4) {
                    let raw = g.raw_from_true(&Vector3::new(ix as f64 * sx, iy as f64 * sy, depth));
                    let z = correct(&d, &raw).z;
                    lo = lo.min(z);
                    hi = hi.max(z);
                }
            }
            (Some([pct(d.x_c, t.x_c), pct(d.z_xc, t.z_xc), pct(d.y_c, t.y_c), pct(d.z_yc, t.z_yc)]), Some((hi - lo) * 1e6))
        }
        None => (None, None),
    };
    Ok(OctCalibrationReport {
        source: source.to_string(),
        scans,
        x_c_mm: d.x_c * 1e3,
        z_xc_mm: d.z_xc * 1e3,
        y_c_mm: d.y_c * 1e3,
        z_yc_mm: d.z_yc * 1e3,
        error_pct,
        curvature_pv_before_um: before * 1e6,
        curvature_pv_after_um: after * 1e6,
        model_flatness_pv_um,
        wall_ms,
    })
}

/// Render the simulated glass slide (26 × 76 × 1 mm, ±3 µm flatness, thesis §4.3.1) through the
/// Table 4.1 distortion, over the 3 × 3 mm field.
pub fn simulated_slide(dims: [usize; 3], seed: u64) -> Result<(Volume, Distortion)> {
    let (mut volumes, truth) = simulated_slides(dims, SCAN_RANGE_3MM, &[SlideOrientation::AsPlaced], seed)?;
    Ok((volumes.remove(0), truth))
}

/// The simulated slide scanned once per orientation (`SlideOrientation::REVERSAL` for the
/// reversal calibration) over `scan_range` (3 or 4 mm; the pivots keep their place relative to
/// the field centre, `GalvoDistortion::thesis_for_field`). Each scan has its own speckle seed.
pub fn simulated_slides(dims: [usize; 3], scan_range: [f64; 3], orientations: &[SlideOrientation], seed: u64) -> Result<(Vec<Volume>, Distortion)> {
    let scanner = OctScanner::new(dims, scan_range, Isometry3::identity())?;
    let galvo = GalvoDistortion::thesis_for_field(scan_range);
    let options = RenderOptions { distortion: Some(galvo), ..RenderOptions::default() };
    let volumes = orientations
        .iter()
        .enumerate()
        .map(|(k, &orientation)| {
            let slide = GlassSlide { seed, orientation, ..GlassSlide::default() };
            render_glass_slide(&slide, &scanner, &options, seed ^ ((k as u64) << 32))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((volumes, galvo.params))
}

pub fn calibrate_oct_cli(args: &CalibrateOctArgs) -> Result<()> {
    let report = match args.files.len() {
        1 => {
            let path = &args.files[0];
            let volume = perception::io::read_nifti(path).with_context(|| format!("reading {}", path.display()))?;
            calibrate_slide(&volume, None, &path.display().to_string())?
        }
        4 => {
            let volumes = args
                .files
                .iter()
                .map(|path| perception::io::read_nifti(path).with_context(|| format!("reading {}", path.display())))
                .collect::<Result<Vec<_>>>()?;
            calibrate_slide_reversal(&volumes, None, &format!("{} reversal scans", volumes.len()))?
        }
        0 => {
            let range = match args.field_mm {
                3 => SCAN_RANGE_3MM,
                4 => SCAN_RANGE_4MM,
                other => crate::bail_input!("--field-mm must be 3 or 4, not {other}"),
            };
            let dims = [256, if args.reversal { 128 } else { 64 }, 1024];
            let source = format!("simulated glass slide (±3 µm flatness, Table 4.1 pivots, {} mm field)", args.field_mm);
            if args.reversal {
                let (volumes, truth) = simulated_slides(dims, range, &SlideOrientation::REVERSAL, args.seed)?;
                calibrate_slide_reversal(&volumes, Some(&truth), &format!("{source}, 4 reversal scans"))?
            } else {
                let (volumes, truth) = simulated_slides(dims, range, &[SlideOrientation::AsPlaced], args.seed)?;
                calibrate_slide(&volumes[0], Some(&truth), &source)?
            }
        }
        n => crate::bail_input!("calibrate-oct takes one slide scan or four reversal scans, not {n}"),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!("distortion calibration from {} ({} scan{})", report.source, report.scans, if report.scans == 1 { "" } else { "s" });
    println!("  x_c  = {:9.3} mm", report.x_c_mm);
    println!("  z_xc = {:9.3} mm", report.z_xc_mm);
    println!("  y_c  = {:9.3} mm", report.y_c_mm);
    println!("  z_yc = {:9.3} mm", report.z_yc_mm);
    if let Some(e) = report.error_pct {
        println!("  error vs simulated pivots: x_c {:.2} %, z_xc {:.2} %, y_c {:.2} %, z_yc {:.2} %", e[0], e[1], e[2], e[3]);
    }
    println!("  apparent curvature p-v: {:.2} µm raw → {:.2} µm corrected", report.curvature_pv_before_um, report.curvature_pv_after_um);
    if let Some(f) = report.model_flatness_pv_um {
        println!("  ideal flat plane corrected with the estimate: {f:.2} µm p-v");
    }
    println!("  calibration wall time {:.1} ms", report.wall_ms);
    Ok(())
}
