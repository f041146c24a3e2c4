//! Eq. 4.1 and its inverse, and the calibration from a flat slide.

use super::*;
use crate::synthetic::{Background, Scene};

#[test]
fn correct_and_distort_are_inverse() {
    let d = Distortion::THESIS;
    for p in [Vector3::new(0.0, 0.0, 0.0), Vector3::new(3e-3, 1e-3, 2e-3), Vector3::new(0.2e-3, 2.9e-3, 0.7e-3)] {
        let back = correct(&d, &distort(&d, &p));
        assert!((back - p).norm() < 1e-12, "{p} {back}");
    }
    // A flat true surface appears deeper at the edges of the field (concave-up arc).
    let centre = distort(&d, &Vector3::new(d.x_c, d.y_c, 1e-3));
    let edge = distort(&d, &Vector3::new(0.0, d.y_c, 1e-3));
    assert!(edge.z - centre.z > 5e-6, "{}", edge.z - centre.z);
}

#[test]
fn calibrate_from_flat_slide_recovers_pivots() {
    let scene = Scene {
        background: Background::FlatSlide { depth: 0.8e-3 },
        needle: None,
        distortion: Some(Distortion::THESIS),
        ..Scene::needle_above_retina([256, 64, 1024], 11)
    };
    let (volume, _) = scene.render();
    let d = calibrate_distortion(&volume).unwrap();
    let t = Distortion::THESIS;
    assert!((d.x_c - t.x_c).abs() < 0.1e-3, "{d:?}");
    assert!((d.z_xc / t.z_xc - 1.0).abs() < 0.15, "{d:?}");
    assert!((d.y_c - t.y_c).abs() < 0.3e-3, "{d:?}");
    assert!((d.z_yc / t.z_yc - 1.0).abs() < 0.4, "{d:?}");
    // What matters: correcting with the calibration flattens the slide to within a few µm.
    let mut worst: f64 = 0.0;
    for (x, y) in [(0.1e-3, 0.1e-3), (2.9e-3, 2.9e-3), (1.5e-3, 1.5e-3), (0.1e-3, 2.9e-3)] {
        let raw = distort(&t, &Vector3::new(x, y, 0.8e-3));
        worst = worst.max((correct(&d, &raw).z - 0.8e-3).abs());
    }
    assert!(worst < 3e-6, "{worst}");
}

#[test]
fn blank_volume_gives_typed_error() {
    let scene = Scene { background: Background::Empty, needle: None, ..Scene::needle_above_retina([64, 16, 128], 1) };
    let (volume, _) = scene.render();
    assert!(calibrate_distortion(&volume).is_err());
}
