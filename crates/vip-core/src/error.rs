//! The I/O error every crate's error type holds in its `Io` variant.

use std::fmt;
use std::path::PathBuf;

/// A failed read or write and the file it concerns, shown as one line: `PATH: what the OS said`.
///
/// The OS error is part of the message and deliberately not a [`std::error::Error::source`]: a
/// caller that prints the whole chain on one line would otherwise repeat it.
#[derive(Debug)]
pub struct IoError {
    /// The file or folder.
    pub path: PathBuf,
    /// What the OS said.
    pub error: std::io::Error,
}

impl IoError {
    /// `error` while working on `path`.
    pub fn new(path: impl Into<PathBuf>, error: std::io::Error) -> Self {
        Self { path: path.into(), error }
    }
}

impl fmt::Display for IoError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.error)
    }
}

impl std::error::Error for IoError {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_line_with_the_path_and_no_source() {
        let e = IoError::new("a/b.json", std::io::Error::from(std::io::ErrorKind::NotFound));
        assert_eq!(e.to_string(), "a/b.json: entity not found");
        assert!(std::error::Error::source(&e).is_none());
    }
}
