//! The NIfTI-1 reader (`perception::io::read_nifti`) on arbitrary files: header, dimensions,
//! datatype, offset and truncation checks must give a typed error or a volume whose data
//! matches its dimensions, never a panic or an unbounded allocation. Inputs that start with the
//! gzip magic are read as `.nii.gz`, the rest as `.nii`; no sidecar is present.
#![no_main]

#[path = "shared/scratch.rs"]
mod scratch;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let name = if data.starts_with(&[0x1f, 0x8b]) { "input.nii.gz" } else { "input.nii" };
    let path = scratch::write_scratch(name, data);
    if let Ok(volume) = perception::io::read_nifti(&path) {
        assert_eq!(volume.data.len(), volume.dims.iter().product::<usize>());
        assert!(volume.voxel_size.iter().all(|v| v.is_finite() && *v > 0.0));
    }
});
