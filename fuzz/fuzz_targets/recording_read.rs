//! The MCAP recording reader (`subretinal::recording::read_recording`, behind `replay` and the
//! evidence report) on arbitrary files, and the replay text of whatever it recovers: damaged,
//! truncated or foreign data must give a typed error or partial contents, never a panic or an
//! unbounded allocation.
#![no_main]

#[path = "shared/scratch.rs"]
mod scratch;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = scratch::write_scratch("input.mcap", data);
    if let Ok(contents) = subretinal::recording::read_recording(&path) {
        let _ = subretinal::recording::replay_text(&contents);
        let _ = contents.phases();
    }
});
