//! The one error type of this crate.

use std::path::PathBuf;

/// Everything that can go wrong in `vip-nn` because of user input (files, shapes, configs).
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    /// A file could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said (shown in the message, so not chained as a source).
        error: std::io::Error,
    },
    /// A checkpoint lacks a tensor the model needs.
    #[error(
        "checkpoint has no tensor `{key}` (format {format}); is this the right model size/format?"
    )]
    MissingKey {
        /// The name the tensor should have in the file's own format.
        key: String,
        /// The detected checkpoint format.
        format: String,
    },
    /// A checkpoint tensor exists but has the wrong shape.
    #[error("checkpoint tensor `{key}` has shape {found:?}, the model expects {expected:?}")]
    ShapeMismatch {
        /// The tensor's name in the file.
        key: String,
        /// Shape the model needs.
        expected: Vec<usize>,
        /// Shape in the file.
        found: Vec<usize>,
    },
    /// The checkpoint file could not be parsed or uses an unsupported layout.
    #[error("{0}")]
    Format(String),
    /// A tensor given to a model has the wrong shape.
    #[error("bad input shape: {0}")]
    Shape(String),
    /// A device this binary cannot run on (its backend is not compiled in).
    #[error("{0}")]
    Device(String),
    /// A configuration is inconsistent or could not be parsed.
    #[error("bad config: {0}")]
    Config(String),
}

/// Result alias for this crate.
pub type Result<T> = std::result::Result<T, NnError>;

impl NnError {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        NnError::Io { path: path.into(), error: source }
    }
}
