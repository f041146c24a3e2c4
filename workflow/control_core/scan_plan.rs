//! The OCT scan pattern the workflow asks for, from the plan (the trocar and the target on the
//! ILM) and where it placed the scan (`T_WO`).
//!
//! The thesis turns the B-scans so that the needle runs along the B-scan index (§3.3.1, §4.3.2:
//! "the B-scan direction can be adjusted … to match with the needle insertion direction", so the
//! tip lies in the first B-scan of the needle). The workflow does the same: it scans in a pattern
//! frame S, frame O turned about its depth axis through the field centre so that S's slow axis
//! runs from the tip back toward the trocar along the nominal approach direction. Depth (z) is
//! the same in S and O. (`crate::control_core::engine::oct_frame` already puts O.y toward the trocar, so S is
//! O up to rounding there.)

use devices::oct::SCAN_RANGE_3MM;
use devices::oct_device::ScanPattern;
use devices::EyeModel;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// The scan-pattern frame S in O: O turned about its z axis through the centre of the field so
/// that S.y runs along the horizontal part of `tip_to_base_o` (the needle's direction from its tip
/// back toward the trocar, frame O). Identity when that direction is vertical.
pub fn scan_pattern_in_o(tip_to_base_o: &Vector3<f64>, scan_range: [f64; 3]) -> Isometry3<f64> {
    let h = Vector3::new(tip_to_base_o.x, tip_to_base_o.y, 0.0);
    if h.norm() < 1e-9 {
        return Isometry3::identity();
    }
    // Rz(θ)·ŷ = (−sin θ, cos θ, 0) = ĥ.
    let theta = (-h.x).atan2(h.y);
    let rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta);
    let centre = Vector3::new(scan_range[0] / 2.0, scan_range[1] / 2.0, 0.0);
    Isometry3::from_parts(Translation3::from(centre - rotation * centre), rotation)
}

/// The nominal approach direction (W, unit, base → tip): from the trocar to the target on the
/// ILM, as the RCM phase aims the needle.
pub fn nominal_approach(eye: &EyeModel) -> Vector3<f64> {
    (eye.target_on_ilm() - eye.trocar()).normalize()
}

/// The scan of `dims` voxels over the 3 × 3 × 2 mm field of `t_wo`, turned along the planned
/// approach of the eye model `plan`.
pub fn planned_scan(plan: &EyeModel, t_wo: &Isometry3<f64>, dims: [usize; 3]) -> ScanPattern {
    let approach_o = t_wo.inverse_transform_vector(&nominal_approach(plan));
    ScanPattern { dims, scan_range: SCAN_RANGE_3MM, pattern_in_o: scan_pattern_in_o(&-approach_o, SCAN_RANGE_3MM) }
}
