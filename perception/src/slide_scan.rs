//! Is a glass-slide scan usable for the distortion calibration (Eq. 4.1)? One pass over the
//! voxels, before the surface fits that take minutes on a scan without a surface: the slide's
//! top face must show as a bright, thin edge over a darker background, and not saturate.

use crate::Volume;

/// A scan whose voxels are more than this fraction at full scale is saturated: a slide's
/// surface line fills a few pixels of each A-scan (well under 1 % of the volume).
pub const MAX_SATURATED_FRACTION: f64 = 0.05;

/// The brightest voxel of a usable scan reaches at least this grey level (the surface edge
/// detector's own floor).
pub const MIN_PEAK: u8 = 100;

/// Why `volume` cannot show the slide surface, or `None` when it can.
pub fn unusable_slide_scan(volume: &Volume) -> Option<String> {
    let n = volume.data.len();
    if n == 0 {
        return Some("the volume is empty".into());
    }
    let mut histogram = [0u64; 256];
    for &v in &volume.data {
        histogram[v as usize] += 1;
    }
    let saturated = histogram[255] as f64 / n as f64;
    if saturated > MAX_SATURATED_FRACTION {
        return Some(format!(
            "{:.1} % of the voxels are saturated (grey level 255; a slide's surface fills well under {:.0} %): the detector is overexposed, lower the reference arm power or the gain",
            saturated * 100.0,
            MAX_SATURATED_FRACTION * 100.0
        ));
    }
    let peak = (0..256).rev().find(|&g| histogram[g] > 0).unwrap_or(0) as u8;
    if peak < MIN_PEAK {
        return Some(format!("no bright surface: the brightest voxel is {peak} (a slide's surface reaches at least {MIN_PEAK})"));
    }
    // The edge detector thresholds halfway between the peak and a dark background; a median
    // already at that level means there is no background to find an edge against.
    let threshold = (peak as u16 + 40) / 2;
    let mut seen = 0u64;
    let median = (0..256).find(|&g| {
        seen += histogram[g];
        2 * seen >= n as u64
    });
    let median = median.unwrap_or(255) as u16;
    if median >= threshold {
        return Some(format!(
            "no contrast: the median voxel ({median}) is as bright as the surface threshold ({threshold}, halfway to the brightest {peak}): no background to find the surface against"
        ));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::VolumeMeta;

    fn slide(dims: [usize; 3], background: u8, surface: u8) -> Volume {
        let meta = VolumeMeta { distortion: None, scan_range: [3e-3, 3e-3, 2e-3], acquired_at: 0.0, acquisition_time: 0.0, ground_truth: None };
        let mut v = Volume::zeros(dims, [3e-3 / dims[0] as f64, 3e-3 / dims[1] as f64, 2e-3 / dims[2] as f64], meta);
        let nz = dims[2];
        for (i, value) in v.data.iter_mut().enumerate() {
            let z = i % nz;
            *value = if (nz / 3..nz / 3 + 3).contains(&z) { surface } else { background.wrapping_add((i % 7) as u8) };
        }
        v
    }

    #[test]
    fn a_slide_with_a_bright_thin_surface_is_usable() {
        assert_eq!(unusable_slide_scan(&slide([32, 8, 256], 10, 220)), None);
    }

    #[test]
    fn saturated_dark_and_flat_scans_are_refused_with_their_reason() {
        let saturated = slide([32, 8, 256], 250, 255).data.iter().map(|v| v.saturating_mul(8)).collect::<Vec<_>>();
        let mut v = slide([32, 8, 256], 10, 220);
        v.data = saturated;
        assert!(unusable_slide_scan(&v).is_some_and(|r| r.contains("saturated")), "{:?}", unusable_slide_scan(&v));
        let dark = slide([32, 8, 256], 5, 60);
        assert!(unusable_slide_scan(&dark).is_some_and(|r| r.contains("no bright surface")));
        let flat = slide([32, 8, 256], 180, 200);
        assert!(unusable_slide_scan(&flat).is_some_and(|r| r.contains("no contrast")));
    }
}
