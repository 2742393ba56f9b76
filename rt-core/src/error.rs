//! The crate's error type at its boundary: what is wrong with an experiment description.

/// Why an experiment description was refused. The message names the offending field by its dotted
/// path (`controller.kp`) and says what was expected, in the units the description uses.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    /// Not JSON, a wrong type, an unknown key or kind, or a number JSON cannot hold.
    #[error("invalid experiment description: {0}")]
    Json(#[from] serde_json::Error),
    /// Well-formed but not acceptable: out of range, non-finite, inconsistent.
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
}

impl SpecError {
    pub(crate) fn invalid(field: impl Into<String>, message: impl Into<String>) -> SpecError {
        SpecError::Invalid { field: field.into(), message: message.into() }
    }

    /// The dotted path of the offending field, when the error names one.
    pub fn field(&self) -> Option<&str> {
        match self {
            SpecError::Invalid { field, .. } => Some(field),
            SpecError::Json(_) => None,
        }
    }

    /// The same error with its field placed inside `parent` (`kd_nm_per_rad` → `plant.kd_nm_per_rad`).
    pub(crate) fn within(self, parent: &str) -> SpecError {
        match self {
            SpecError::Invalid { field, message } => SpecError::Invalid { field: format!("{parent}.{field}"), message },
            json => json,
        }
    }
}

/// Why a rig file was refused. Every message names the offending key by its dotted path
/// (`envelope.max_pressure_psi`) and starts with `rig file:`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RigFileError {
    /// Not TOML, a wrong type, an unknown key or kind (toml's own message, which names the key).
    #[error("rig file: {0}")]
    Toml(String),
    /// Well-formed but unsafe or inconsistent: out of range, wider than the preset, a channel twice.
    #[error("rig file: {message}")]
    Invalid { key: String, message: String },
}

impl RigFileError {
    /// The dotted key the error is about, when it names one.
    pub fn key(&self) -> Option<&str> {
        match self {
            RigFileError::Invalid { key, .. } => Some(key),
            RigFileError::Toml(_) => None,
        }
    }
}
