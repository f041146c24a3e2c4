//! Needle axis from the bounding boxes (thesis Eq. 3.2) and a RANSAC line (0.05 mm threshold).
//!
//! The top border's middle point p_i of each box lies straight above the cross-section's centre
//! e_i; the vertical distance is the half-height of the cylinder's cross-section by the B-scan
//! plane. The thesis writes it d/(2 cos θ) (axis in the YZ plane); for a general unit axis
//! n = (n_x, n_y, n_z) it is (d/2)·√(1 − n_x²)/|n_y|, which reduces to the thesis's form when
//! n_x = 0. As n is what we are estimating, the centres are computed with the thesis's form first
//! and once more with the fitted axis.

use crate::distortion;
use crate::geometry::{fit_line, ransac_line, Line3};
use crate::segmentation::BoundingBox;
use crate::volume::Distortion;
use nalgebra::Vector3;

/// The fitted axis.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisEstimate {
    /// Line through the cross-section centres; `direction` is unit, base → tip.
    pub line: Line3,
    /// Cross-section centres e_i (frame O, corrected), and whether each is an inlier.
    pub centres: Vec<Vector3<f64>>,
    pub inliers: Vec<bool>,
    /// RMS distance of the inlier centres to the line (m).
    pub rms: f64,
}

/// Half-height of the cylinder's cross-section by a plane y = const.
pub fn cross_section_half_height(radius: f64, axis: &Vector3<f64>) -> f64 {
    radius * (1.0 - axis.x * axis.x).max(0.0).sqrt() / axis.y.abs().max(0.05)
}

/// Fit the axis to boxes of a needle part of diameter `diameter`. `tip_at_low_y` orients the
/// direction (base → tip). `threshold` is the RANSAC inlier distance (thesis: 0.05 mm).
pub fn needle_axis(
    boxes: &[BoundingBox],
    diameter: f64,
    distortion: Option<&Distortion>,
    tip_at_low_y: bool,
    threshold: f64,
    seed: u64,
) -> Option<AxisEstimate> {
    if boxes.len() < 3 {
        return None;
    }
    let centres_for = |axis: Option<&Vector3<f64>>| -> Vec<Vector3<f64>> {
        boxes
            .iter()
            .map(|b| {
                let h = match axis {
                    Some(n) => cross_section_half_height(diameter / 2.0, n),
                    None => diameter / 2.0,
                };
                let raw = b.top_middle() + Vector3::new(0.0, 0.0, h);
                match distortion {
                    Some(d) => distortion::correct(d, &raw),
                    None => raw,
                }
            })
            .collect()
    };
    let mut centres = centres_for(None);
    let (mut line, _) = ransac_line(&centres, threshold, 200, seed)?;
    for _ in 0..2 {
        centres = centres_for(Some(&line.direction));
        line = ransac_line(&centres, threshold, 200, seed)?.0;
    }
    // Tighten: refit on the centres within 3 × the robust spread (boxes cut by the bevel sit
    // slightly off the cylinder's line but within the RANSAC threshold).
    let mut d: Vec<f64> = centres.iter().map(|c| line.distance(c)).collect();
    let median = crate::stats::upper_median_in_place(&mut d.clone()).unwrap_or(0.0);
    let tight = (3.0 * 1.4826 * median).max(5e-6).min(threshold);
    let inner: Vec<Vector3<f64>> = centres.iter().zip(&d).filter(|(_, &e)| e <= tight).map(|(c, _)| *c).collect();
    if inner.len() >= 3 {
        line = fit_line(&inner).unwrap_or(line);
    }
    if (line.direction.y < 0.0) != tip_at_low_y {
        line.direction = -line.direction;
    }
    d = centres.iter().map(|c| line.distance(c)).collect();
    let inliers: Vec<bool> = d.iter().map(|e| *e <= threshold).collect();
    let n_in = inliers.iter().filter(|i| **i).count().max(1);
    let rms = (d.iter().zip(&inliers).filter(|(_, i)| **i).map(|(e, _)| e * e).sum::<f64>() / n_in as f64).sqrt();
    Some(AxisEstimate { line, centres, inliers, rms })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::segmentation::{bscan_stats, segment, SegmentationOptions};
    use crate::synthetic::Scene;

    #[test]
    fn half_height_matches_thesis_form_in_yz_plane() {
        let theta: f64 = 0.3;
        let n = Vector3::new(0.0, -theta.cos(), theta.sin());
        assert!((cross_section_half_height(1.0, &n) - 1.0 / theta.cos()).abs() < 1e-12);
    }

    #[test]
    fn axis_angle_error_is_small() {
        let scene = Scene::needle_above_retina([512, 96, 512], 21);
        let (volume, truth) = scene.render();
        let truth = truth.unwrap();
        let opts = SegmentationOptions::for_needle(0.31e-3, 0.31e-3);
        let stats: Vec<_> = (0..96).map(|y| bscan_stats(volume.bscan(y), 512, &opts)).collect();
        let seg = segment(&volume, &stats, &opts);
        let axis = needle_axis(&seg.boxes, 0.31e-3, None, seg.tip_at_low_y, 0.05e-3, 1).unwrap();
        let angle = axis.line.direction.dot(&truth.axis).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(angle < 0.5, "axis angle error {angle}°");
        // The true axis passes within a few µm of the fitted line near the tip.
        let axis_point = truth.tip - crate::shape::tip_direction(&truth.axis, truth.roll) * 0.155e-3;
        let miss = axis.line.distance(&axis_point);
        assert!(miss < 10e-6, "axis offset {} µm", miss * 1e6);
    }
}
