//! The fault catalogue of `specs/faults.toml` (or a file of the same schema): every entry's
//! parameters built and checked against its ranges when the catalogue loads.

use super::params::{FaultParams, ParamError, ParamRange, ParamRules};
use super::{link_chaos_action, FaultError, FaultKind};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

pub const FAULTS_TOML: &str = include_str!("../../../specs/faults.toml");

/// The name of the built-in catalogue in errors.
const BUILTIN_FILE: &str = "specs/faults.toml";

/// One catalogue entry.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultDefinition {
    pub id: FaultKind,
    pub description: String,
    /// The default of every parameter by catalogue name, as the file writes them: a fault spec's
    /// values by name override these.
    pub params: BTreeMap<String, f64>,
    /// The defaults, typed.
    pub defaults: FaultParams,
    /// Requirements expected to detect it (first = primary); empty: mitigated by design.
    pub detected_by: Vec<safety::RequirementId>,
    pub max_latency_ms: f64,
    pub phases: Vec<String>,
    /// A fault of the network link to a robot server (datagrams, the server process): it exists
    /// only in a run over the link with a chaos proxy in front of the server (a campaign case
    /// over the loopback link), so the all-faults expansion over the in-process robot skips it.
    pub link: bool,
    /// The allowed range of every parameter.
    pub ranges: BTreeMap<String, ParamRange>,
    /// Parameters of which at least one must be non-zero (all zero would inject nothing).
    pub any_nonzero: Vec<String>,
}

impl FaultDefinition {
    /// The checks a value of this fault's parameters must pass.
    pub fn rules(&self) -> ParamRules<'_> {
        ParamRules { ranges: &self.ranges, any_nonzero: &self.any_nonzero }
    }
}

/// One `[[fault]]` table as the file writes it.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CatalogueEntry {
    id: FaultKind,
    description: String,
    params: BTreeMap<String, f64>,
    detected_by: Vec<safety::RequirementId>,
    max_latency_ms: f64,
    phases: Vec<String>,
    #[serde(default)]
    link: bool,
    #[serde(default)]
    ranges: BTreeMap<String, ParamRange>,
    #[serde(default)]
    any_nonzero: Vec<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CatalogueFile {
    fault: Vec<CatalogueEntry>,
}

/// What is wrong with a catalogue (the file is named by [`FaultError::Catalogue`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CatalogueError {
    #[error("{0}")]
    Read(String),
    #[error("{0}")]
    Toml(String),
    #[error("fault `{0}` is listed twice")]
    ListedTwice(FaultKind),
    #[error("fault `{0}`: marked `link = true` but no link fault of that id is implemented")]
    NoLinkFault(FaultKind),
    #[error("fault `{id}`: `ranges.{name}` is not one of its parameters")]
    RangeOfNoParam { id: FaultKind, name: String },
    #[error("fault `{id}`: `any_nonzero` names `{name}`, not one of its parameters")]
    AnyNonzeroOfNoParam { id: FaultKind, name: String },
    #[error("fault `{id}`: {problem}")]
    Param { id: FaultKind, problem: ParamError },
}

#[derive(Debug, Clone, PartialEq)]
pub struct FaultCatalogue {
    pub fault: Vec<FaultDefinition>,
}

impl FaultCatalogue {
    pub fn builtin() -> Self {
        Self::from_toml_str(FAULTS_TOML).expect("the embedded specs/faults.toml is valid (checked by tests)")
    }

    /// The catalogue in `text`, named `specs/faults.toml` in errors.
    pub fn from_toml_str(text: &str) -> Result<Self, FaultError> {
        Self::from_file_text(BUILTIN_FILE, text)
    }

    /// The catalogue in `text`, read from `file` (named in errors).
    pub fn from_file_text(file: &str, text: &str) -> Result<Self, FaultError> {
        let in_file = |problem| FaultError::Catalogue { file: file.to_string(), problem };
        let parsed: CatalogueFile = toml::from_str(text).map_err(|e| in_file(CatalogueError::Toml(e.to_string())))?;
        let mut fault: Vec<FaultDefinition> = Vec::with_capacity(parsed.fault.len());
        for entry in parsed.fault {
            if fault.iter().any(|other| other.id == entry.id) {
                return Err(in_file(CatalogueError::ListedTwice(entry.id)));
            }
            fault.push(definition(entry).map_err(in_file)?);
        }
        Ok(Self { fault })
    }

    /// The entry of catalogue id `id`.
    pub fn get(&self, id: &str) -> Option<&FaultDefinition> {
        self.fault.iter().find(|f| f.id.as_str() == id)
    }

    /// The entry of `kind`.
    pub fn definition(&self, kind: FaultKind) -> Option<&FaultDefinition> {
        self.fault.iter().find(|f| f.id == kind)
    }
}

/// `entry` checked: a link fault that exists, ranges and `any_nonzero` naming its parameters,
/// and its defaults complete and in range.
fn definition(entry: CatalogueEntry) -> Result<FaultDefinition, CatalogueError> {
    let id = entry.id;
    if entry.link && link_chaos_action(id).is_none() && id != FaultKind::ServerKill {
        return Err(CatalogueError::NoLinkFault(id));
    }
    if let Some(name) = entry.ranges.keys().find(|k| !entry.params.contains_key(*k)) {
        return Err(CatalogueError::RangeOfNoParam { id, name: name.clone() });
    }
    if let Some(name) = entry.any_nonzero.iter().find(|k| !entry.params.contains_key(*k)) {
        return Err(CatalogueError::AnyNonzeroOfNoParam { id, name: name.clone() });
    }
    let rules = ParamRules { ranges: &entry.ranges, any_nonzero: &entry.any_nonzero };
    let defaults = FaultParams::build(id, &entry.params, &rules).map_err(|problem| CatalogueError::Param { id, problem })?;
    Ok(FaultDefinition {
        id,
        description: entry.description,
        params: entry.params,
        defaults,
        detected_by: entry.detected_by,
        max_latency_ms: entry.max_latency_ms,
        phases: entry.phases,
        link: entry.link,
        ranges: entry.ranges,
        any_nonzero: entry.any_nonzero,
    })
}

/// Load an external catalogue (same schema), with the file in errors.
pub fn load_catalogue(path: &Path) -> Result<FaultCatalogue, FaultError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| FaultError::Catalogue { file: file.clone(), problem: CatalogueError::Read(e.to_string()) })?;
    FaultCatalogue::from_file_text(&file, &text)
}
