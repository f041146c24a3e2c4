//! Volume files (SPEC §3): NIfTI-1 (`.nii`, `.nii.gz`) of u8 with array axes (x, y, z) as in
//! frame O and the voxel size in mm in `pixdim`, plus a sidecar `<name>.json` holding the
//! `VolumeMeta`; and raw Zeiss-Cirrus-style `.img` (u8, dimensions given by the caller).
//!
//! The NIfTI-1 header is read and written directly (348 bytes + 4 extension bytes, single-file
//! `n+1` form, either byte order on reading): only u8 volumes are needed, and doing it here lets
//! every malformed, truncated or mismatched file give a typed error naming the file and what is
//! wrong.
//!
//! `.img` layout: B-scan after B-scan (y slowest), each B-scan depth row after depth row (z),
//! each row the A-scans' samples across x (x fastest) — "128 × 1024 × 512" as the Cirrus export
//! lists it. No flips are applied.

use crate::volume::{Volume, VolumeMeta};
use flate2::read::GzDecoder;
use flate2::write::GzEncoder;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum VolumeIoError {
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: not gzip data or corrupt: {message}")]
    Gzip { file: PathBuf, message: String },
    #[error("{file}: header is {len} bytes, a NIfTI-1 header needs 348")]
    HeaderTooShort { file: PathBuf, len: usize },
    #[error("{file}: not a NIfTI-1 file: {what}")]
    BadHeader { file: PathBuf, what: String },
    #[error("{file}: unsupported NIfTI volume: {what}")]
    Unsupported { file: PathBuf, what: String },
    #[error("{file}: truncated: {expected} bytes of voxel data expected, {actual} present")]
    Truncated { file: PathBuf, expected: usize, actual: usize },
    #[error("{file}: sidecar metadata unreadable: {message}")]
    Sidecar { file: PathBuf, message: String },
    #[error("{file}: inconsistent with its volume: {what}")]
    Mismatch { file: PathBuf, what: String },
    #[error("{file}: invalid request: {what}")]
    Invalid { file: PathBuf, what: String },
}

const HEADER: usize = 348;
const DATA_OFFSET: usize = 352;

/// `<name>.json` beside `vol.nii` / `vol.nii.gz` / `vol.img`.
pub fn sidecar_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let stem = name.strip_suffix(".nii.gz").or_else(|| name.strip_suffix(".nii")).or_else(|| name.strip_suffix(".img")).unwrap_or(&name);
    path.with_file_name(format!("{stem}.json"))
}

fn is_gz(path: &Path) -> bool {
    path.to_string_lossy().ends_with(".gz")
}

/// The largest volume a file may describe (voxels of one byte): 2 GiB, eight times a
/// 1024 × 1024 × 256 C-scan. A header claiming more is refused before anything is allocated.
pub const MAX_VOXELS: usize = 1 << 31;

/// The file's bytes through `limit` (decompressed for `.gz`), never more: a file that claims a
/// small volume and inflates to gigabytes is read only as far as its header says.
fn read_prefix(path: &Path, limit: usize) -> Result<Vec<u8>, VolumeIoError> {
    let io = |source| VolumeIoError::Io { file: path.to_path_buf(), source };
    let file = std::fs::File::open(path).map_err(io)?;
    let mut out = Vec::new();
    // Exactly what can arrive, so the buffer never doubles past it (a reservation the data does
    // not fill is never touched, so it costs no memory).
    let capacity_hint = if is_gz(path) { limit } else { limit.min(file.metadata().map_err(io)?.len() as usize) };
    out.try_reserve_exact(capacity_hint)
        .map_err(|e| VolumeIoError::Invalid { file: path.to_path_buf(), what: format!("cannot allocate {capacity_hint} bytes: {e}") })?;
    let result = if is_gz(path) {
        GzDecoder::new(std::io::BufReader::new(file)).take(limit as u64).read_to_end(&mut out)
    } else {
        file.take(limit as u64).read_to_end(&mut out)
    };
    result.map_err(|e| if is_gz(path) { VolumeIoError::Gzip { file: path.to_path_buf(), message: e.to_string() } } else { io(e) })?;
    Ok(out)
}

/// Read a NIfTI-1 u8 volume and its sidecar (if present; without one, the metadata is derived
/// from the header: no distortion, no ground truth).
pub fn read_nifti(path: &Path) -> Result<Volume, VolumeIoError> {
    let file = || path.to_path_buf();
    let header = read_prefix(path, DATA_OFFSET)?;
    let (dims, voxel_size, offset) = parse_header(path, &header)?;
    let Some(n) = dims[0].checked_mul(dims[1]).and_then(|xy| xy.checked_mul(dims[2])).filter(|&n| n <= MAX_VOXELS) else {
        return Err(VolumeIoError::Unsupported { file: file(), what: format!("dimensions {dims:?}: more than {MAX_VOXELS} voxels") });
    };
    // Header, extensions and exactly the voxels the header describes; what follows is not read.
    let bytes = read_prefix(path, offset + n)?;
    let actual = bytes.len().saturating_sub(offset);
    if actual < n {
        return Err(VolumeIoError::Truncated { file: file(), expected: n, actual });
    }
    let data = nifti_to_ascan_major(&bytes[offset..offset + n], dims);
    drop(bytes);
    let meta = read_sidecar(path, dims, voxel_size)?;
    Ok(Volume { dims, voxel_size, data, meta })
}

/// NIfTI stores x fastest; [`Volume`] stores z fastest (A-scan major).
fn nifti_to_ascan_major(src: &[u8], [nx, ny, nz]: [usize; 3]) -> Vec<u8> {
    let mut data = vec![0u8; src.len()];
    for y in 0..ny {
        for_each_in_tiles(nz, nx, |z, x| data[(y * nx + x) * nz + z] = src[(z * ny + y) * nx + x]);
    }
    data
}

/// Every (z, x) of an nz × nx slice, tile by tile: a transpose between x-fastest and z-fastest
/// order then touches a few cache lines per tile on both sides, not one per voxel on one side
/// (a full-resolution volume's transpose goes from about 300 ms to a few tens).
fn for_each_in_tiles(nz: usize, nx: usize, mut f: impl FnMut(usize, usize)) {
    const TILE: usize = 32;
    for z0 in (0..nz).step_by(TILE) {
        for x0 in (0..nx).step_by(TILE) {
            for z in z0..(z0 + TILE).min(nz) {
                for x in x0..(x0 + TILE).min(nx) {
                    f(z, x);
                }
            }
        }
    }
}

/// The dimensions, voxel size (m) and data offset of a NIfTI-1 header of a u8 3-D volume.
fn parse_header(path: &Path, bytes: &[u8]) -> Result<([usize; 3], [f64; 3], usize), VolumeIoError> {
    let file = || path.to_path_buf();
    if bytes.len() < HEADER {
        return Err(VolumeIoError::HeaderTooShort { file: file(), len: bytes.len() });
    }
    let le = i32::from_le_bytes(bytes[0..4].try_into().unwrap_or([0; 4]));
    let be = i32::from_be_bytes(bytes[0..4].try_into().unwrap_or([0; 4]));
    let little = match (le, be) {
        (348, _) => true,
        (_, 348) => false,
        _ => return Err(VolumeIoError::BadHeader { file: file(), what: format!("sizeof_hdr is {le}, expected 348") }),
    };
    let i16_at = |o: usize| {
        let b = [bytes[o], bytes[o + 1]];
        if little {
            i16::from_le_bytes(b)
        } else {
            i16::from_be_bytes(b)
        }
    };
    let f32_at = |o: usize| {
        let b = [bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]];
        if little {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        }
    };
    let magic = &bytes[344..348];
    if magic != b"n+1\0" {
        return Err(VolumeIoError::BadHeader {
            file: file(),
            what: format!("magic {:?}, expected \"n+1\" (single-file NIfTI-1)", String::from_utf8_lossy(magic)),
        });
    }
    let ndim = i16_at(40);
    let dim: Vec<i16> = (0..8).map(|i| i16_at(40 + 2 * i)).collect();
    if !(3..=7).contains(&ndim) || dim[4..=(ndim as usize)].iter().any(|&d| d != 1) {
        return Err(VolumeIoError::Unsupported { file: file(), what: format!("dim = {:?}: a 3-D volume is required", &dim[..=(ndim.clamp(0, 7) as usize)]) });
    }
    if dim[1..4].iter().any(|&d| d <= 0) {
        return Err(VolumeIoError::Unsupported { file: file(), what: format!("non-positive dimension in {:?}", &dim[1..4]) });
    }
    let (datatype, bitpix) = (i16_at(70), i16_at(72));
    if datatype != 2 || bitpix != 8 {
        return Err(VolumeIoError::Unsupported {
            file: file(),
            what: format!("datatype {datatype} / bitpix {bitpix}: only unsigned 8-bit (datatype 2) volumes are read"),
        });
    }
    let unit_to_m = match bytes[123] & 0x07 {
        1 => 1.0,
        2 | 0 => 1e-3, // mm (0 = unknown: SPEC's files are in mm)
        3 => 1e-6,
        u => return Err(VolumeIoError::Unsupported { file: file(), what: format!("spatial unit code {u}") }),
    };
    let voxel_size = [f32_at(80) as f64 * unit_to_m, f32_at(84) as f64 * unit_to_m, f32_at(88) as f64 * unit_to_m];
    if !voxel_size.iter().all(|v| v.is_finite() && *v > 0.0) {
        return Err(VolumeIoError::BadHeader { file: file(), what: format!("pixdim {:?} is not a positive voxel size", &voxel_size) });
    }
    let offset = f32_at(108);
    if !(offset.is_finite() && offset >= DATA_OFFSET as f32) {
        return Err(VolumeIoError::BadHeader { file: file(), what: format!("vox_offset {offset} (must be ≥ 352)") });
    }
    // Extensions between the header and the data are at most 64 KiB here: a larger offset is
    // not a volume this reader takes.
    if offset > (DATA_OFFSET + (1 << 16)) as f32 {
        return Err(VolumeIoError::Unsupported { file: file(), what: format!("vox_offset {offset}: header extensions over 64 KiB") });
    }
    let offset = offset as usize;
    let dims = [dim[1] as usize, dim[2] as usize, dim[3] as usize];
    Ok((dims, voxel_size, offset))
}

/// The keys of a sidecar (all required).
const SIDECAR_KEYS: [&str; 5] = ["distortion", "scan_range", "acquired_at", "acquisition_time", "ground_truth"];

/// Why a galvanometer distortion (Eq. 4.1) cannot describe a scanner of this scan range: the
/// pivot distances must be finite, positive and longer than the scan is deep (Eq. 4.1 divides by
/// them; the thesis's are 152 and 429 mm), the pivot centres within one scan width of the field.
fn distortion_refusal(d: &crate::Distortion, scan_range: &[f64; 3]) -> Option<String> {
    let [sx, sy, sz] = *scan_range;
    for (key, z) in [("distortion.z_xc", d.z_xc), ("distortion.z_yc", d.z_yc)] {
        if !(z.is_finite() && z > sz && z <= 10.0) {
            return Some(format!("`{key}` = {z} m: a pivot distance must be in ({sz} m (the scan depth), 10 m]"));
        }
    }
    for (key, c, width) in [("distortion.x_c", d.x_c, sx), ("distortion.y_c", d.y_c, sy)] {
        if !(c.is_finite() && c >= -width && c <= 2.0 * width) {
            return Some(format!("`{key}` = {c} m: the pivot centre must lie within one scan width of the field, [{}, {}] m", -width, 2.0 * width));
        }
    }
    None
}

fn default_meta(dims: [usize; 3], voxel_size: [f64; 3]) -> VolumeMeta {
    VolumeMeta {
        distortion: None,
        scan_range: [dims[0] as f64 * voxel_size[0], dims[1] as f64 * voxel_size[1], dims[2] as f64 * voxel_size[2]],
        acquired_at: 0.0,
        acquisition_time: 0.0,
        ground_truth: None,
    }
}

fn read_sidecar(path: &Path, dims: [usize; 3], voxel_size: [f64; 3]) -> Result<VolumeMeta, VolumeIoError> {
    let side = sidecar_path(path);
    let text = match std::fs::read_to_string(&side) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(default_meta(dims, voxel_size)),
        Err(source) => return Err(VolumeIoError::Io { file: side, source }),
    };
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| VolumeIoError::Sidecar { file: side.clone(), message: e.to_string() })?;
    // Every key is required (null where there is nothing, e.g. no distortion): a missing key
    // must not silently mean "none".
    let Some(object) = value.as_object() else {
        return Err(VolumeIoError::Sidecar { file: side, message: "expected a JSON object".into() });
    };
    for key in SIDECAR_KEYS {
        if !object.contains_key(key) {
            return Err(VolumeIoError::Sidecar {
                file: side,
                message: format!("missing key `{key}` (write null for none; keys: {})", SIDECAR_KEYS.join(", ")),
            });
        }
    }
    if let Some(key) = object.keys().find(|k| !SIDECAR_KEYS.contains(&k.as_str())) {
        return Err(VolumeIoError::Sidecar { file: side, message: format!("unknown key `{key}` (keys: {})", SIDECAR_KEYS.join(", ")) });
    }
    let meta: VolumeMeta = serde_json::from_value(value).map_err(|e| VolumeIoError::Sidecar { file: side.clone(), message: e.to_string() })?;
    if let Some(d) = &meta.distortion {
        if let Some(what) = distortion_refusal(d, &meta.scan_range) {
            return Err(VolumeIoError::Sidecar { file: side, message: what });
        }
    }
    for (key, v) in [("acquired_at", meta.acquired_at), ("acquisition_time", meta.acquisition_time)] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(VolumeIoError::Sidecar { file: side, message: format!("`{key}` = {v}: must be a finite time >= 0 s") });
        }
    }
    for axis in 0..3 {
        let expected = dims[axis] as f64 * voxel_size[axis];
        if (meta.scan_range[axis] - expected).abs() > 1e-3 * expected + 1e-9 {
            return Err(VolumeIoError::Mismatch {
                file: side,
                what: format!(
                    "scan_range[{axis}] = {:.6} mm but the volume spans {} voxels × {:.6} mm = {:.6} mm",
                    meta.scan_range[axis] * 1e3,
                    dims[axis],
                    voxel_size[axis] * 1e3,
                    expected * 1e3
                ),
            });
        }
    }
    Ok(meta)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), VolumeIoError> {
    let io = |source| VolumeIoError::Io { file: path.to_path_buf(), source };
    if is_gz(path) {
        let f = std::fs::File::create(path).map_err(io)?;
        let mut enc = GzEncoder::new(std::io::BufWriter::new(f), flate2::Compression::fast());
        enc.write_all(bytes).map_err(io)?;
        enc.finish().map_err(io)?.flush().map_err(io)?;
        Ok(())
    } else {
        std::fs::write(path, bytes).map_err(io)
    }
}

fn write_sidecar(path: &Path, meta: &VolumeMeta) -> Result<(), VolumeIoError> {
    let side = sidecar_path(path);
    let text = serde_json::to_string_pretty(meta).map_err(|e| VolumeIoError::Sidecar { file: side.clone(), message: e.to_string() })?;
    std::fs::write(&side, text).map_err(|source| VolumeIoError::Io { file: side, source })
}

/// Write a NIfTI-1 u8 volume (`.nii` or, by the extension, `.nii.gz`) and its sidecar JSON.
pub fn write_nifti(path: &Path, volume: &Volume) -> Result<(), VolumeIoError> {
    let [nx, ny, nz] = volume.dims;
    let n = nx * ny * nz;
    if volume.data.len() != n || volume.dims.iter().any(|&d| d == 0 || d > i16::MAX as usize) {
        return Err(VolumeIoError::Invalid {
            file: path.to_path_buf(),
            what: format!("volume {nx}×{ny}×{nz} with {} bytes cannot be written as NIfTI-1", volume.data.len()),
        });
    }
    let mut h = vec![0u8; DATA_OFFSET + n];
    let put_i16 = |h: &mut Vec<u8>, o: usize, v: i16| h[o..o + 2].copy_from_slice(&v.to_le_bytes());
    let put_f32 = |h: &mut Vec<u8>, o: usize, v: f32| h[o..o + 4].copy_from_slice(&v.to_le_bytes());
    h[0..4].copy_from_slice(&348i32.to_le_bytes());
    h[38] = b'r';
    for (i, d) in [3, nx, ny, nz, 1, 1, 1, 1].iter().enumerate() {
        put_i16(&mut h, 40 + 2 * i, *d as i16);
    }
    put_i16(&mut h, 70, 2); // DT_UINT8
    put_i16(&mut h, 72, 8);
    put_f32(&mut h, 76, 1.0);
    for axis in 0..3 {
        put_f32(&mut h, 80 + 4 * axis, (volume.voxel_size[axis] * 1e3) as f32);
    }
    put_f32(&mut h, 108, DATA_OFFSET as f32);
    put_f32(&mut h, 112, 1.0); // scl_slope
    h[123] = 2 | 8; // mm, s
    let descrip = b"subretinal OCT volume, frame O";
    h[148..148 + descrip.len()].copy_from_slice(descrip);
    put_i16(&mut h, 254, 1); // sform: scanner-anat-like, voxel centre (0,0,0) at the origin
    for axis in 0..3 {
        put_f32(&mut h, 280 + 16 * axis + 4 * axis, (volume.voxel_size[axis] * 1e3) as f32);
    }
    h[344..348].copy_from_slice(b"n+1\0");
    let out = &mut h[DATA_OFFSET..];
    for y in 0..ny {
        for_each_in_tiles(nz, nx, |z, x| out[(z * ny + y) * nx + x] = volume.data[(y * nx + x) * nz + z]);
    }
    write_file(path, &h)?;
    write_sidecar(path, &volume.meta)
}

/// Read a raw Cirrus-style `.img` of `dims` = (nx, ny, nz) (e.g. 512 × 128 × 1024) covering
/// `scan_range` (m). The sidecar, if present, supplies the rest of the metadata.
pub fn read_cirrus_img(path: &Path, dims: [usize; 3], scan_range: [f64; 3]) -> Result<Volume, VolumeIoError> {
    let [nx, ny, nz] = dims;
    if dims.contains(&0) || !scan_range.iter().all(|r| r.is_finite() && *r > 0.0) {
        return Err(VolumeIoError::Invalid { file: path.to_path_buf(), what: format!("dimensions {dims:?} and scan range {scan_range:?} must be positive") });
    }
    let Some(n) = nx.checked_mul(ny).and_then(|p| p.checked_mul(nz)) else {
        return Err(VolumeIoError::Invalid { file: path.to_path_buf(), what: format!("dimensions {nx}×{ny}×{nz} overflow a voxel count") });
    };
    // The file's size is checked before it is read: a wrong `dims` never costs a large read.
    let size = std::fs::metadata(path).map_err(|source| VolumeIoError::Io { file: path.to_path_buf(), source })?.len();
    if size != n as u64 {
        let actual = usize::try_from(size).unwrap_or(usize::MAX);
        return Err(if actual < n {
            VolumeIoError::Truncated { file: path.to_path_buf(), expected: n, actual }
        } else {
            VolumeIoError::Mismatch { file: path.to_path_buf(), what: format!("{size} bytes but {nx}×{ny}×{nz} = {n} expected: wrong dimensions?") }
        });
    }
    let bytes = std::fs::read(path).map_err(|source| VolumeIoError::Io { file: path.to_path_buf(), source })?;
    if bytes.len() != n {
        return Err(if bytes.len() < n {
            VolumeIoError::Truncated { file: path.to_path_buf(), expected: n, actual: bytes.len() }
        } else {
            VolumeIoError::Mismatch { file: path.to_path_buf(), what: format!("{} bytes but {nx}×{ny}×{nz} = {n} expected: wrong dimensions?", bytes.len()) }
        });
    }
    let mut data = vec![0u8; n];
    for y in 0..ny {
        for z in 0..nz {
            let row = &bytes[(y * nz + z) * nx..(y * nz + z + 1) * nx];
            for (x, &v) in row.iter().enumerate() {
                data[(y * nx + x) * nz + z] = v;
            }
        }
    }
    let voxel_size = [scan_range[0] / nx as f64, scan_range[1] / ny as f64, scan_range[2] / nz as f64];
    let meta = read_sidecar(path, dims, voxel_size)?;
    Ok(Volume { dims, voxel_size, data, meta })
}

/// Write a raw `.img` (layout as read by [`read_cirrus_img`]); no sidecar.
pub fn write_cirrus_img(path: &Path, volume: &Volume) -> Result<(), VolumeIoError> {
    let [nx, ny, nz] = volume.dims;
    if volume.data.len() != nx * ny * nz {
        return Err(VolumeIoError::Invalid { file: path.to_path_buf(), what: "data length does not match dims".into() });
    }
    let mut out = vec![0u8; nx * ny * nz];
    for y in 0..ny {
        for z in 0..nz {
            for x in 0..nx {
                out[(y * nz + z) * nx + x] = volume.data[(y * nx + x) * nz + z];
            }
        }
    }
    std::fs::write(path, out).map_err(|source| VolumeIoError::Io { file: path.to_path_buf(), source })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::Scene;

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("perception-io-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    fn small() -> Volume {
        Scene::needle_above_retina([64, 8, 128], 2).render().0
    }

    /// On disk x runs fastest, then y, then z (NIfTI-1); in memory z (A-scan major). Dimensions
    /// that are not multiples of the transpose's tile size check its edges.
    #[test]
    fn nifti_voxels_lie_x_fastest_on_disk() {
        let [nx, ny, nz] = [37, 5, 45];
        let mut volume = Scene::needle_above_retina([nx, ny, nz], 2).render().0;
        volume.data = (0..nx * ny * nz).map(|i| (i * 7 % 251) as u8).collect();
        let path = tmp("layout.nii");
        write_nifti(&path, &volume).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        for (x, y, z) in [(0, 0, 0), (36, 0, 0), (0, 4, 0), (0, 0, 44), (36, 4, 44), (17, 2, 33), (31, 1, 32), (32, 3, 31)] {
            assert_eq!(bytes[DATA_OFFSET + (z * ny + y) * nx + x], volume.data[(y * nx + x) * nz + z], "({x}, {y}, {z})");
        }
        assert_eq!(read_nifti(&path).unwrap().data, volume.data);
    }

    #[test]
    fn nifti_round_trips_plain_and_gz_with_sidecar() {
        let v = small();
        for name in ["a.nii", "a2.nii.gz"] {
            let p = tmp(name);
            write_nifti(&p, &v).unwrap();
            assert!(sidecar_path(&p).exists());
            let back = read_nifti(&p).unwrap();
            assert_eq!(back.dims, v.dims);
            assert_eq!(back.data, v.data);
            for a in 0..3 {
                assert!((back.voxel_size[a] - v.voxel_size[a]).abs() < 1e-9);
            }
            assert_eq!(back.meta, v.meta);
        }
        // Without a sidecar the metadata comes from the header.
        let p = tmp("nosidecar.nii");
        write_nifti(&p, &v).unwrap();
        std::fs::remove_file(sidecar_path(&p)).unwrap();
        let back = read_nifti(&p).unwrap();
        assert!(back.meta.ground_truth.is_none() && (back.meta.scan_range[0] - 3e-3).abs() < 1e-8);
    }

    fn err_of(p: &Path) -> String {
        read_nifti(p).unwrap_err().to_string()
    }

    #[test]
    fn malformed_nifti_files_give_typed_errors() {
        let v = small();
        let p = tmp("good.nii");
        write_nifti(&p, &v).unwrap();
        let good = std::fs::read(&p).unwrap();

        let short = tmp("short.nii");
        std::fs::write(&short, &good[..100]).unwrap();
        let e = err_of(&short);
        assert!(e.contains("short.nii") && e.contains("348"), "{e}");

        let mut bad = good.clone();
        bad[344..348].copy_from_slice(b"ni1\0");
        let magic = tmp("magic.nii");
        std::fs::write(&magic, &bad).unwrap();
        let e = err_of(&magic);
        assert!(e.contains("magic.nii") && e.contains("magic"), "{e}");

        let mut bad = good.clone();
        bad[70..72].copy_from_slice(&16i16.to_le_bytes());
        bad[72..74].copy_from_slice(&32i16.to_le_bytes());
        let dt = tmp("float.nii");
        std::fs::write(&dt, &bad).unwrap();
        std::fs::copy(sidecar_path(&p), sidecar_path(&dt)).unwrap();
        let e = err_of(&dt);
        assert!(e.contains("float.nii") && e.contains("datatype 16"), "{e}");

        let trunc = tmp("trunc.nii");
        std::fs::write(&trunc, &good[..good.len() - 10]).unwrap();
        let e = err_of(&trunc);
        assert!(e.contains("trunc.nii") && e.contains("truncated"), "{e}");

        let notgz = tmp("notgz.nii.gz");
        std::fs::write(&notgz, &good).unwrap();
        let e = err_of(&notgz);
        assert!(e.contains("notgz.nii.gz") && e.contains("gzip"), "{e}");

        let missing = tmp("missing.nii");
        let e = err_of(&missing);
        assert!(e.contains("missing.nii"), "{e}");
    }

    #[test]
    fn bad_or_mismatched_sidecar_is_an_error() {
        let v = small();
        let p = tmp("side.nii");
        write_nifti(&p, &v).unwrap();
        std::fs::write(sidecar_path(&p), "{ not json").unwrap();
        let e = err_of(&p);
        assert!(e.contains("side.json") && e.contains("sidecar"), "{e}");
        let mut meta = v.meta.clone();
        meta.scan_range[1] = 4e-3;
        std::fs::write(sidecar_path(&p), serde_json::to_string(&meta).unwrap()).unwrap();
        let e = err_of(&p);
        assert!(e.contains("side.json") && e.contains("scan_range[1]"), "{e}");
    }

    #[test]
    fn cirrus_img_round_trip_and_size_errors() {
        let v = small();
        let p = tmp("vol.img");
        write_cirrus_img(&p, &v).unwrap();
        let back = read_cirrus_img(&p, v.dims, v.meta.scan_range).unwrap();
        assert_eq!(back.data, v.data);
        let e = read_cirrus_img(&p, [64, 8, 256], v.meta.scan_range).unwrap_err().to_string();
        assert!(e.contains("vol.img") && e.contains("truncated"), "{e}");
        let e = read_cirrus_img(&p, [64, 4, 128], v.meta.scan_range).unwrap_err().to_string();
        assert!(e.contains("vol.img") && e.contains("wrong dimensions"), "{e}");
        let e = read_cirrus_img(&p, [0, 4, 128], v.meta.scan_range).unwrap_err().to_string();
        assert!(e.contains("vol.img") && e.contains("positive"), "{e}");
        let huge = 1usize << 32;
        let e = read_cirrus_img(&p, [huge, huge, 1], v.meta.scan_range).unwrap_err().to_string();
        assert!(e.contains("vol.img") && e.contains("overflow"), "{e}");
        let e = read_cirrus_img(&p, [1 << 20, 1 << 20, 1], v.meta.scan_range).unwrap_err().to_string();
        assert!(e.contains("vol.img") && e.contains("truncated"), "no read of a terabyte for {e}");
    }
}
