//! The OCT engine's scan configuration (SPEC §3): dimensions, scan range, A-scan rate and the pose
//! `T_WO` of the volume frame O in the eye frame W.

use super::{check_range, GalvoDistortion, OctError};
use crate::eye::EyeModel;
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A-scan rate of the simulated engine (SPEC §3: 27,000 A-scans/s, so a 512 × 128 volume takes
/// 2.43 s; the thesis's RESCAN 700 ran 54,000/s with two passes).
pub const A_SCAN_RATE_HZ: f64 = 27_000.0;

/// 3 × 3 × 2 mm (x, y, z), the thesis's field for Ch. 3, 4 and 6.
pub const SCAN_RANGE_3MM: [f64; 3] = [3.0e-3, 3.0e-3, 2.0e-3];

/// 4 × 4 × 2 mm, the field of the Ch. 5 microcannula experiments.
pub const SCAN_RANGE_4MM: [f64; 3] = [4.0e-3, 4.0e-3, 2.0e-3];

/// Standard volume sizes (nx A-scans per B-scan, ny B-scans, nz pixels per A-scan).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OctResolution {
    /// 512 × 128 × 1024, the thesis's highest resolution.
    Full,
    /// 256 × 64 × 512.
    Half,
    /// 128 × 32 × 256, for fast tests and campaigns.
    Quarter,
}

impl OctResolution {
    pub fn dims(self) -> [usize; 3] {
        match self {
            OctResolution::Full => [512, 128, 1024],
            OctResolution::Half => [256, 64, 512],
            OctResolution::Quarter => [128, 32, 256],
        }
    }
}

/// The scan configuration. Voxel size is `scan_range / dims` per axis; voxel (0,0,0)'s centre is
/// O's origin.
#[derive(Debug, Clone, PartialEq)]
pub struct OctScanner {
    /// (nx, ny, nz): A-scans per B-scan, B-scans, pixels per A-scan.
    pub dims: [usize; 3],
    /// Scan range (x, y, z) in metres.
    pub scan_range: [f64; 3],
    /// A-scans per second.
    pub a_scan_rate: f64,
    /// `T_WO`: pose of frame O in frame W (known only to the simulator).
    pub pose_wo: Isometry3<f64>,
}

impl OctScanner {
    /// A scanner with an explicit pose. Dimensions must be ≥ 4 laterally and ≥ 16 in depth (the
    /// speckle filter and the layer model need room), at most 4096 per axis.
    pub fn new(dims: [usize; 3], scan_range: [f64; 3], pose_wo: Isometry3<f64>) -> Result<Self, OctError> {
        let scanner = Self { dims, scan_range, a_scan_rate: A_SCAN_RATE_HZ, pose_wo };
        scanner.validate()?;
        Ok(scanner)
    }

    /// Check dimensions, ranges, rate and pose.
    pub fn validate(&self) -> Result<(), OctError> {
        let [nx, ny, nz] = self.dims;
        if nx < 4 || ny < 1 || nz < 16 || nx > 4096 || ny > 4096 || nz > 4096 {
            return Err(OctError::InvalidDims { dims: self.dims, reason: "need 4..=4096 A-scans, 1..=4096 B-scans, 16..=4096 pixels per A-scan".into() });
        }
        if nx * ny * nz > 1 << 31 {
            return Err(OctError::InvalidDims { dims: self.dims, reason: "more than 2^31 voxels".into() });
        }
        check_range("scan_range.x", self.scan_range[0], 0.1e-3, 20e-3, "m")?;
        check_range("scan_range.y", self.scan_range[1], 0.0, 20e-3, "m")?;
        check_range("scan_range.z", self.scan_range[2], 0.1e-3, 10e-3, "m")?;
        check_range("a_scan_rate", self.a_scan_rate, 1.0, 1e7, "A-scans/s")?;
        let t = self.pose_wo.translation.vector;
        let q = self.pose_wo.rotation.coords;
        if !(t.iter().all(|v| v.is_finite()) && q.iter().all(|v| v.is_finite())) {
            return Err(OctError::NonFinite { what: "scanner pose T_WO" });
        }
        Ok(())
    }

    /// A scanner looking straight down the microscope axis (O.z = −W.z, O.x = W.x, O.y = −W.y)
    /// whose field is centred laterally on `target_w` (a point on the retina, frame W) with the
    /// target at one third of the depth range — where a surgeon puts the ILM so the needle above
    /// it and the RPE below it both stay in range.
    pub fn centred_on(target_w: &Vector3<f64>, dims: [usize; 3], scan_range: [f64; 3]) -> Result<Self, OctError> {
        Self::centred_on_looking(target_w, &Vector3::new(0.0, 0.0, -1.0), &Vector3::new(1.0, 0.0, 0.0), dims, scan_range)
    }

    /// As [`OctScanner::centred_on`] with the ILM of `eye` under the target's direction.
    pub fn centred_on_retina(eye: &EyeModel, dims: [usize; 3], scan_range: [f64; 3]) -> Result<Self, OctError> {
        Self::centred_on(&eye.target_on_ilm(), dims, scan_range)
    }

    /// General form: `view_dir_w` is O.z (depth, away from the microscope), `fast_axis_hint_w` is
    /// projected perpendicular to it to give O.x (the thesis aligns the B-scans with the
    /// insertion direction, §4.3.2, so a caller may pass the needle's direction here).
    pub fn centred_on_looking(
        target_w: &Vector3<f64>,
        view_dir_w: &Vector3<f64>,
        fast_axis_hint_w: &Vector3<f64>,
        dims: [usize; 3],
        scan_range: [f64; 3],
    ) -> Result<Self, OctError> {
        if !(target_w.iter().chain(view_dir_w.iter()).chain(fast_axis_hint_w.iter()).all(|v| v.is_finite())) {
            return Err(OctError::NonFinite { what: "target or view direction" });
        }
        let z = view_dir_w.try_normalize(1e-12).ok_or(OctError::InvalidParameter { name: "view_dir", value: 0.0, reason: "must be non-zero".into() })?;
        let x = (fast_axis_hint_w - z * z.dot(fast_axis_hint_w)).try_normalize(1e-9).ok_or(OctError::InvalidParameter {
            name: "fast_axis_hint",
            value: 0.0,
            reason: "must not be parallel to the view direction".into(),
        })?;
        let y = z.cross(&x);
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z])));
        let mut scanner = Self { dims, scan_range, a_scan_rate: A_SCAN_RATE_HZ, pose_wo: Isometry3::identity() };
        scanner.validate()?;
        let vs = scanner.voxel_size();
        // Target in O: lateral centre of the field, depth one third of the range.
        let target_o = Vector3::new((dims[0] as f64 - 1.0) / 2.0 * vs[0], (dims[1] as f64 - 1.0) / 2.0 * vs[1], dims[2] as f64 / 3.0 * vs[2]);
        let translation = target_w - rotation * target_o;
        scanner.pose_wo = Isometry3::from_parts(Translation3::from(translation), rotation);
        Ok(scanner)
    }

    /// Voxel size (x, y, z) in metres.
    pub fn voxel_size(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.scan_range[i] / self.dims[i] as f64)
    }

    /// Time to acquire one volume: nx·ny A-scans at the A-scan rate (2.43 s for 512 × 128).
    pub fn acquisition_time(&self) -> f64 {
        (self.dims[0] * self.dims[1]) as f64 / self.a_scan_rate
    }

    /// Number of voxels.
    pub fn voxel_count(&self) -> usize {
        self.dims.iter().product()
    }

    /// A point of frame W expressed in frame O.
    pub fn o_from_w(&self, p_w: &Vector3<f64>) -> Vector3<f64> {
        self.pose_wo.inverse_transform_point(&Point3::from(*p_w)).coords
    }

    /// A point of frame O expressed in frame W.
    pub fn w_from_o(&self, p_o: &Vector3<f64>) -> Vector3<f64> {
        self.pose_wo.transform_point(&Point3::from(*p_o)).coords
    }

    /// Fractional voxel indices (x, y, z) at which the frame-W point `p_w` appears in the raw
    /// volume, through the galvanometer distortion when there is one (inverse of Eq. 4.1).
    pub fn voxel_of_w(&self, p_w: &Vector3<f64>, distortion: Option<&GalvoDistortion>) -> Vector3<f64> {
        let p_o = self.o_from_w(p_w);
        let raw = distortion.map_or(p_o, |g| g.raw_from_true(&p_o));
        let vs = self.voxel_size();
        Vector3::new(raw.x / vs[0], raw.y / vs[1], raw.z / vs[2])
    }

    /// Microscope direction (toward the microscope, −O.z) in frame W: the reference of the needle
    /// roll angle.
    pub fn up_w(&self) -> Vector3<f64> {
        self.pose_wo.rotation * Vector3::new(0.0, 0.0, -1.0)
    }
}
