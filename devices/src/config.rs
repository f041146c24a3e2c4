//! Loading and validating TOML configuration files from `specs/`.
//!
//! Every default of the system lives in a TOML file; a value outside its physical range is
//! rejected at load time (SR-CONFIG) with the file, the dotted key and the allowed range.

use std::path::{Path, PathBuf};

/// A configuration file that could not be read, parsed or validated.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: {message}")]
    Parse { file: PathBuf, message: String },
    #[error("{file}: `{key}` = {value}: {reason}")]
    Invalid { file: PathBuf, key: String, value: String, reason: String },
}

impl ConfigError {
    /// The dotted key the error is about, when there is one.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::Invalid { key, .. } => Some(key),
            _ => None,
        }
    }
}

/// Read and deserialize a TOML file; unknown keys are rejected by the target type
/// (`#[serde(deny_unknown_fields)]`).
pub fn load_toml<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io { file: path.to_path_buf(), source })?;
    parse_toml(path, &text)
}

/// Deserialize TOML text that came from `path` (used for embedded defaults too).
pub fn parse_toml<T: serde::de::DeserializeOwned>(path: &Path, text: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::Parse { file: path.to_path_buf(), message: e.to_string().trim_end().replace('\n', " ") })
}

/// Collects range checks for one file so each rule is one line at the call site.
pub struct Validator<'a> {
    file: &'a Path,
}

impl<'a> Validator<'a> {
    pub fn new(file: &'a Path) -> Self {
        Self { file }
    }

    pub fn file(&self) -> &Path {
        self.file
    }

    /// `value` must be finite and lie in `[min, max]`; `unit` labels the range in the message.
    pub fn range(&self, key: &str, value: f64, min: f64, max: f64, unit: &str) -> Result<(), ConfigError> {
        if value.is_finite() && value >= min && value <= max {
            Ok(())
        } else {
            Err(self.invalid(key, value, format!("must be in [{min}, {max}] {unit}").trim_end().to_string()))
        }
    }

    /// `value` must be finite and lie in `(min, max]` (strictly positive quantities).
    pub fn positive(&self, key: &str, value: f64, max: f64, unit: &str) -> Result<(), ConfigError> {
        if value.is_finite() && value > 0.0 && value <= max {
            Ok(())
        } else {
            Err(self.invalid(key, value, format!("must be in (0, {max}] {unit}").trim_end().to_string()))
        }
    }

    /// A relation between two values that a single range cannot state.
    pub fn require(&self, ok: bool, key: &str, value: impl std::fmt::Display, reason: impl Into<String>) -> Result<(), ConfigError> {
        if ok {
            Ok(())
        } else {
            Err(self.invalid(key, value, reason.into()))
        }
    }

    pub fn invalid(&self, key: &str, value: impl std::fmt::Display, reason: String) -> ConfigError {
        ConfigError::Invalid { file: self.file.to_path_buf(), key: key.to_string(), value: value.to_string(), reason }
    }
}
