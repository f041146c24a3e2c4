//! The sidecar JSON (`<name>.json` beside a volume, `VolumeMeta`) on arbitrary text: it is read
//! beside a fixed, valid 8 × 4 × 16 `.img`, so every input reaches the sidecar parser and its
//! scan-range check. Never a panic; a volume read with a sidecar keeps the sidecar's scan range
//! within the check's tolerance.
#![no_main]

#[path = "shared/scratch.rs"]
mod scratch;

use libfuzzer_sys::fuzz_target;

const DIMS: [usize; 3] = [8, 4, 16];
const SCAN_RANGE: [f64; 3] = [4e-3, 2e-3, 2e-3];

fuzz_target!(|data: &[u8]| {
    let image = scratch::scratch_path("volume.img");
    if !image.exists() {
        let voxels: Vec<u8> = (0..DIMS.iter().product::<usize>()).map(|i| (i * 37 % 251) as u8).collect();
        std::fs::write(&image, voxels).expect("write the fixed volume");
    }
    std::fs::write(perception::io::sidecar_path(&image), data).expect("write the sidecar input");
    if let Ok(volume) = perception::io::read_cirrus_img(&image, DIMS, SCAN_RANGE) {
        for axis in 0..3 {
            assert!((volume.meta.scan_range[axis] - SCAN_RANGE[axis]).abs() <= 1e-3 * SCAN_RANGE[axis] + 1e-9);
        }
    }
});
