//! The Cirrus `.img` reader (`perception::io::read_cirrus_img`) with caller-given dimensions:
//! the first bytes of the input choose the dimensions and scan range, the rest is the file.
//! Mode byte even: three small dimensions (1..=256 each), so the size check can pass and the
//! reordering runs; odd: three arbitrary `u64` dimensions and raw scan-range bits, so overflowing
//! products, zero and non-finite ranges are reached. Never a panic or an unbounded allocation.
#![no_main]

#[path = "shared/scratch.rs"]
mod scratch;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    let (dims, scan_range, body) = if mode % 2 == 0 {
        if rest.len() < 3 {
            return;
        }
        let dims = [rest[0] as usize + 1, rest[1] as usize + 1, rest[2] as usize + 1];
        (dims, [6e-3, 6e-3, 2e-3], &rest[3..])
    } else {
        if rest.len() < 48 {
            return;
        }
        let word = |i: usize| u64::from_le_bytes(rest[8 * i..8 * i + 8].try_into().expect("8 bytes"));
        let dims = [word(0) as usize, word(1) as usize, word(2) as usize];
        let range = [f64::from_bits(word(3)), f64::from_bits(word(4)), f64::from_bits(word(5))];
        (dims, range, &rest[48..])
    };
    let path = scratch::write_scratch("input.img", body);
    if let Ok(volume) = perception::io::read_cirrus_img(&path, dims, scan_range) {
        assert_eq!(volume.dims, dims);
        assert_eq!(volume.data.len(), body.len());
    }
});
