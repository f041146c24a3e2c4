//! The readers under test take a path, so each input is written to a file first: one directory
//! per fuzzing process (under `TMPDIR`; `/dev/shm` keeps it off the disk), reused input after input.
use std::path::PathBuf;
use std::sync::OnceLock;

/// `name` inside this process's scratch directory (created on first use).
pub fn scratch_path(name: &str) -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    let dir = DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("subretinal-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("scratch directory for fuzz inputs");
        dir
    });
    dir.join(name)
}

/// Write `bytes` to `name` in the scratch directory and return its path.
pub fn write_scratch(name: &str, bytes: &[u8]) -> PathBuf {
    let path = scratch_path(name);
    std::fs::write(&path, bytes).expect("write a fuzz input to the scratch directory");
    path
}
