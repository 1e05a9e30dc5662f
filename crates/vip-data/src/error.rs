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

/// Reads a UTF-8 text file of at most `max` bytes: metadata files are small, and a size
/// read from the disk is checked before anything is allocated for it.
pub(crate) fn read_text(path: &Path, max: u64) -> Result<String> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut text = String::new();
    let read = file.take(max + 1).read_to_string(&mut text);
    match read {
        Ok(n) if n as u64 > max => Err(DataError::invalid(
            path,
            format!("larger than {} MB: not a metadata file", max >> 20),
        )),
        Ok(_) => Ok(text),
        Err(e) if e.kind() == std::io::ErrorKind::InvalidData => {
            Err(DataError::invalid(path, "not UTF-8 text"))
        }
        Err(e) => Err(DataError::io(path, e)),
    }
}

/// Result alias of this crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;
