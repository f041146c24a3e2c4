//! The robot link's decoder on arbitrary datagrams: framing, CRC, every payload parser and the
//! tag check must return an error or a message, never panic. Inputs whose CRC happens to hold
//! are rare, so a second pass re-frames the input with a valid CRC to reach the payload parsers.
#![no_main]

use devices::link::protocol::{decode_any, HEADER_LEN, TAG_LEN, VERSION};
use devices::link::LinkKey;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let key = LinkKey::from_bytes(&[0x5a; 32]).expect("32 bytes").derive_session(1, &[1; 16], &[2; 16]);
    let _ = decode_any(data, &key);
    if let Some((&kind, payload)) = data.split_first() {
        let mut framed = Vec::with_capacity(HEADER_LEN + payload.len() + 4 + TAG_LEN);
        framed.extend_from_slice(&[b'S', b'R', VERSION, kind % 6]);
        framed.extend_from_slice(&[0u8; 24]);
        framed.extend_from_slice(&(payload.len().min(u16::MAX as usize) as u16).to_le_bytes());
        framed.extend_from_slice(payload);
        let crc = crc32(&framed);
        framed.extend_from_slice(&crc.to_le_bytes());
        framed.extend_from_slice(&[0u8; TAG_LEN]);
        let _ = decode_any(&framed, &key);
    }
});

/// CRC-32 (IEEE), bitwise: the fuzz crate needs no dependency for it.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}
