//! The one error type of this crate.

use std::path::PathBuf;

/// What can go wrong while evaluating.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A file could not be read or written.
    #[error(transparent)]
    Io(#[from] vip_core::IoError),
    /// A user mistake (checkpoint for another task, bad option).
    #[error("{0}")]
    Usage(String),
    /// From the dataset layer (writing videos).
    #[error(transparent)]
    Data(#[from] vip_data::DataError),
    /// From the simulator.
    #[error(transparent)]
    Sim(#[from] vip_sim::SimError),
    /// From the model layer.
    #[error(transparent)]
    Nn(#[from] vip_nn::NnError),
}

/// Result alias for this crate.
pub type Result<T> = std::result::Result<T, EvalError>;

impl EvalError {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, error: std::io::Error) -> Self {
        EvalError::Io(vip_core::IoError::new(path, error))
    }
}
