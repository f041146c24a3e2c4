//! `subretinal sim-volume` and `subretinal perceive` (issue 5). Placeholder: filled in by the
//! perception integration.

use anyhow::{bail, Result};
use std::path::PathBuf;

#[derive(Debug, Clone, clap::Args)]
pub struct SimVolumeArgs {
    #[arg(long)]
    pub scenario: Option<String>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Clone, clap::Args)]
pub struct PerceiveArgs {
    pub file: PathBuf,
    #[arg(long)]
    pub needle: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

pub fn sim_volume_cli(_args: &SimVolumeArgs) -> Result<()> {
    bail!("sim-volume is not implemented yet")
}

pub fn perceive_cli(_args: &PerceiveArgs) -> Result<()> {
    bail!("perceive is not implemented yet")
}
