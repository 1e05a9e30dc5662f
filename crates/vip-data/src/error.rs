//! Errors of `vip-data`: each names the file and, where there is one, the fix.

use std::path::{Path, PathBuf};

/// Everything that can go wrong reading, writing or checking a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error (shown in the message, so not chained as a source: one-line errors
        /// would print it twice).
        error: std::io::Error,
    },
    /// A parquet file is unreadable or has an unexpected schema.
    #[error("{path}: {msg}")]
    Parquet {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// A dataset in an older layout.
    #[error("{path}: dataset is LeRobot {version}; vip reads v3.0 only: convert it with LeRobot's converter (python -m lerobot.datasets.v30.convert_dataset_v21_to_v30)")]
    UnsupportedVersion {
        /// The dataset root.
        path: PathBuf,
        /// The version found in info.json.
        version: String,
    },
    /// Metadata that disagrees with itself or with the files.
    #[error("{path}: {msg}")]
    Invalid {
        /// The file the problem is in.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// A video could not be encoded or decoded.
    #[error("{path}: {msg}")]
    Video {
        /// The video file.
        path: PathBuf,
        /// What failed.
        msg: String,
    },
    /// A bad argument (unknown feature, out-of-range index, existing output folder...).
    #[error("{0}")]
    Usage(String),
}

impl DataError {
    /// An I/O error on `path`.
    pub fn io(path: &Path, error: std::io::Error) -> Self {
        DataError::Io { path: path.to_path_buf(), error }
    }

    /// A problem with the contents of `path`.
    pub fn invalid(path: &Path, msg: impl Into<String>) -> Self {
        DataError::Invalid { path: path.to_path_buf(), msg: msg.into() }
    }

    /// A parquet problem in `path`.
    pub fn parquet(path: &Path, msg: impl ToString) -> Self {
        DataError::Parquet { path: path.to_path_buf(), msg: msg.to_string() }
    }
}

/// Result alias of this crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;
