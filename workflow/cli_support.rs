//! Small helpers shared by the CLI subcommands.

use crate::bail_input;
use anyhow::Result;
use std::path::Path;

/// The robot parameters from `path`, or the built-in default.
pub fn load_robot(path: Option<&Path>) -> Result<devices::RobotParams> {
    Ok(match path {
        Some(p) => devices::RobotParams::load(p)?,
        None => devices::RobotParams::builtin(),
    })
}

/// The limits from `path`, or the built-in default.
pub fn load_limits(path: Option<&Path>) -> Result<safety::Limits> {
    Ok(match path {
        Some(p) => safety::Limits::load(p)?,
        None => safety::Limits::builtin(),
    })
}

/// Parse "a,b,c" into exactly N finite numbers.
pub fn parse_vector<const N: usize>(text: &str) -> Result<[f64; N]> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != N {
        bail_input!("expected {N} comma-separated numbers, got {} in {text:?}", parts.len());
    }
    let mut out = [0.0; N];
    for (slot, part) in out.iter_mut().zip(parts) {
        let Ok(v) = part.parse::<f64>() else { bail_input!("{part:?} is not a number") };
        if !v.is_finite() {
            bail_input!("{part:?} is not a finite number");
        }
        *slot = v;
    }
    Ok(out)
}

/// The commit this binary's tree is at (`git rev-parse HEAD`, "-dirty" if modified), or
/// "unknown" outside a git checkout. Cached: it is asked once per process.
pub fn commit_id() -> String {
    static COMMIT: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    COMMIT
        .get_or_init(|| {
            let head = std::process::Command::new("git")
                .args(["rev-parse", "HEAD"])
                .output()
                .ok()
                .filter(|o| o.status.success())
                .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
            let Some(head) = head else { return "unknown".to_string() };
            let dirty =
                std::process::Command::new("git").args(["status", "--porcelain", "--untracked-files=no"]).output().ok().is_some_and(|o| !o.stdout.is_empty());
            if dirty {
                format!("{head}-dirty")
            } else {
                head
            }
        })
        .clone()
}
