//! Error kinds of the engine: plan errors (user mistakes found before reading data), stage
//! errors (found while running), and engine errors (bugs in a stage's contract with the engine).

use thiserror::Error;

/// A problem found while planning a stage. `param` names the parameter whose value caused it,
/// so the CLI can point at that value in the pipeline file.
#[derive(Debug, Clone, Error)]
pub enum PlanError {
    #[error("missing column `{column}` (available: {})", available.join(", "))]
    MissingColumn {
        column: String,
        available: Vec<String>,
    },
    #[error("column `{column}` has type {found}, expected {expected}")]
    WrongType {
        column: String,
        found: String,
        expected: String,
    },
    #[error("column `{column}` has unit `{found}`, expected {expected}")]
    WrongUnit {
        column: String,
        found: String,
        expected: String,
    },
    #[error("{message}")]
    Invalid { message: String },
    #[error("{inner}")]
    AtParam {
        inner: Box<PlanError>,
        param: String,
    },
    #[error("{}", .0.iter().map(ToString::to_string).collect::<Vec<_>>().join("; "))]
    Many(Vec<PlanError>),
}

impl PlanError {
    pub fn invalid(message: impl Into<String>) -> Self {
        Self::Invalid {
            message: message.into(),
        }
    }

    /// Attaches the parameter path that caused the error (no-op for `None`).
    #[must_use]
    pub fn at_param(self, param: Option<&str>) -> Self {
        match param {
            Some(p) => Self::AtParam {
                inner: Box::new(self),
                param: p.to_owned(),
            },
            None => self,
        }
    }

    /// The parameter path attached to the error, if any.
    pub fn param(&self) -> Option<&str> {
        match self {
            Self::AtParam { param, .. } => Some(param),
            _ => None,
        }
    }

    /// Flattens nested `Many` into a list of single errors.
    pub fn flatten(self) -> Vec<PlanError> {
        match self {
            Self::Many(v) => v.into_iter().flat_map(PlanError::flatten).collect(),
            other => vec![other],
        }
    }

    /// Combines collected errors: `Ok(())` when there are none.
    pub fn collect(errors: Vec<PlanError>) -> Result<(), PlanError> {
        match errors.len() {
            0 => Ok(()),
            1 => Err(errors.into_iter().next().expect("one error")),
            _ => Err(Self::Many(errors)),
        }
    }
}

/// A problem with a stage's parameters, found when the stage is created.
#[derive(Debug, Clone, Error)]
#[error("{message}")]
pub struct ParamError {
    /// Path of the offending value (`columns[1]`, `taus`); empty for the whole table.
    pub path: String,
    pub message: String,
}

impl ParamError {
    pub fn new(path: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            path: path.into(),
            message: message.into(),
        }
    }
}

/// A problem found while a stage runs on data.
#[derive(Debug, Error)]
pub enum StageError {
    /// The data are not what the method needs (a gap, a non-finite value, too short a record).
    #[error("{0}")]
    Data(String),
    /// Reading or writing a file failed.
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error(transparent)]
    Arrow(#[from] arrow::error::ArrowError),
    #[error(transparent)]
    Parquet(#[from] parquet::errors::ParquetError),
    /// A bug: the stage broke its own plan or an engine invariant.
    #[error("internal error: {0}")]
    Internal(String),
}

impl StageError {
    pub fn data(message: impl Into<String>) -> Self {
        Self::Data(message.into())
    }

    pub fn io(path: impl std::fmt::Display, message: impl std::fmt::Display) -> Self {
        Self::Io {
            path: path.to_string(),
            message: message.to_string(),
        }
    }
}

/// A failed run: the stage id and what went wrong.
#[derive(Debug, Error)]
pub enum RunError {
    #[error("stage `{stage}` failed: {source}")]
    Stage {
        stage: String,
        #[source]
        source: StageError,
    },
    #[error("stage `{stage}` panicked: {message}")]
    Panic { stage: String, message: String },
    #[error("writing results to {path}: {message}")]
    Output { path: String, message: String },
    #[error("internal error in stage `{stage}`: {message}")]
    Contract { stage: String, message: String },
}
