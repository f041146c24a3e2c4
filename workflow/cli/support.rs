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
