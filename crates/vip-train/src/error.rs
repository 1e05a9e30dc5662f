//! The one error type of this crate.

use std::path::PathBuf;

/// What can go wrong while training: bad inputs, unreadable runs, errors of the stages below.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A file could not be read or written.
    #[error(transparent)]
    Io(#[from] vip_core::IoError),
    /// A user mistake (missing dataset feature, bad option, run folder in the wrong state).
    #[error("{0}")]
    Usage(String),
    /// From the dataset layer.
    #[error(transparent)]
    Data(#[from] vip_data::DataError),
    /// From the flow layer.
    #[error(transparent)]
    Flow(#[from] vip_flow::FlowError),
    /// From the model layer.
    #[error(transparent)]
    Nn(#[from] vip_nn::NnError),
}

/// Result alias for this crate.
pub type Result<T> = std::result::Result<T, TrainError>;

impl TrainError {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, error: std::io::Error) -> Self {
        TrainError::Io(vip_core::IoError::new(path, error))
    }
}
