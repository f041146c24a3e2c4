//! An OCT volume in frame O (SPEC §1, §3) and the metadata that travels with it.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Galvanometer pivot parameters of Eq. 4.1 (thesis Table 4.1), in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Distortion {
    pub x_c: f64,
    pub z_xc: f64,
    pub y_c: f64,
    pub z_yc: f64,
}

impl Distortion {
    /// Table 4.1: x_c 1.489, z_xc 151.563, y_c 1.068, z_yc 428.541 (mm).
    pub const THESIS: Distortion = Distortion { x_c: 1.489e-3, z_xc: 151.563e-3, y_c: 1.068e-3, z_yc: 428.541e-3 };
}

/// Ground truth the simulator attaches to each volume it renders, in frame O (metres).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    /// Needle tip.
    pub tip: Vector3<f64>,
    /// Unit needle axis, base → tip.
    pub axis: Vector3<f64>,
    /// Needle roll about its axis (rad).
    pub roll: f64,
    /// z of the undeformed ILM directly at the tip's (x, y).
    pub ilm_z_at_tip: f64,
    /// Signed tip depth below the ILM (positive under the ILM).
    pub depth: f64,
    /// Distance from the tip down to the RPE (positive while above it).
    pub rpe_margin: f64,
    /// Whether a needle is in the field at all.
    pub needle_visible: bool,
    /// Needle model name (specs/needles/NAME.toml).
    pub needle: String,
}

/// Acquisition metadata (the sidecar JSON of SPEC §3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VolumeMeta {
    /// Galvanometer distortion present in the data (None: already corrected / none).
    pub distortion: Option<Distortion>,
    /// Scan range (x, y, z) in metres.
    pub scan_range: [f64; 3],
    /// Acquisition start time (s, run clock) and duration (s).
    pub acquired_at: f64,
    pub acquisition_time: f64,
    pub ground_truth: Option<GroundTruth>,
}

/// A C-scan of u8 intensities. Array axes (x, y, z) as in frame O; storage is A-scan major:
/// `data[(y * nx + x) * nz + z]`, so each A-scan (fixed x, y) and each B-scan (fixed y) is
/// contiguous.
#[derive(Debug, Clone, PartialEq)]
pub struct Volume {
    /// (nx, ny, nz): A-scans per B-scan, B-scans, pixels per A-scan.
    pub dims: [usize; 3],
    /// Voxel size (x, y, z) in metres.
    pub voxel_size: [f64; 3],
    pub data: Vec<u8>,
    pub meta: VolumeMeta,
}

impl Volume {
    pub fn zeros(dims: [usize; 3], voxel_size: [f64; 3], meta: VolumeMeta) -> Self {
        Self { dims, voxel_size, data: vec![0; dims[0] * dims[1] * dims[2]], meta }
    }

    #[inline]
    pub fn index(&self, x: usize, y: usize, z: usize) -> usize {
        (y * self.dims[0] + x) * self.dims[2] + z
    }

    #[inline]
    pub fn get(&self, x: usize, y: usize, z: usize) -> u8 {
        self.data[self.index(x, y, z)]
    }

    /// One B-scan (fixed y) as a slice of nx A-scans of nz pixels each.
    pub fn bscan(&self, y: usize) -> &[u8] {
        let n = self.dims[0] * self.dims[2];
        &self.data[y * n..(y + 1) * n]
    }

    /// Centre of voxel (x, y, z) in frame O (metres).
    pub fn voxel_position(&self, x: f64, y: f64, z: f64) -> Vector3<f64> {
        Vector3::new(x * self.voxel_size[0], y * self.voxel_size[1], z * self.voxel_size[2])
    }
}
