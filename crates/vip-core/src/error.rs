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

/// Declares a stage's error enum: `Io` (an [`IoError`]), `Usage` (a one-line user mistake) and
/// one variant for each stage below, shown as that stage's error and converted from it by `?`;
/// with the `Result` alias and the `io(path, error)` constructor every stage uses.
///
/// ```
/// vip_core::stage_error! {
///     /// What can go wrong in this stage.
///     pub enum StageError {
///         /// From the stage below.
///         Below(std::fmt::Error),
///     }
/// }
/// let e: StageError = std::fmt::Error.into();
/// assert_eq!(e.to_string(), "an error occurred when formatting an argument");
/// assert_eq!(StageError::Usage("bad option".into()).to_string(), "bad option");
/// ```
#[macro_export]
macro_rules! stage_error {
    (
        $(#[$meta:meta])*
        $vis:vis enum $name:ident {
            $($(#[$vmeta:meta])* $variant:ident($below:ty),)*
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug)]
        $vis enum $name {
            /// A file could not be read or written.
            Io($crate::IoError),
            /// A user mistake: a bad option or setting, or input this stage cannot use.
            Usage(String),
            $($(#[$vmeta])* $variant($below),)*
        }

        /// Result alias of this crate.
        $vis type Result<T, E = $name> = std::result::Result<T, E>;

        impl $name {
            /// Wraps an I/O error with the path it concerns.
            pub fn io(path: impl Into<std::path::PathBuf>, error: std::io::Error) -> Self {
                $name::Io($crate::IoError::new(path, error))
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                match self {
                    $name::Io(e) => std::fmt::Display::fmt(e, f),
                    $name::Usage(msg) => f.write_str(msg),
                    $($name::$variant(e) => std::fmt::Display::fmt(e, f),)*
                }
            }
        }

        // Transparent, like `#[error(transparent)]`: the source is the wrapped error's source.
        impl std::error::Error for $name {
            fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
                match self {
                    $name::Io(e) => std::error::Error::source(e),
                    $name::Usage(_) => None,
                    $($name::$variant(e) => std::error::Error::source(e),)*
                }
            }
        }

        impl From<$crate::IoError> for $name {
            fn from(e: $crate::IoError) -> Self {
                $name::Io(e)
            }
        }

        $(impl From<$below> for $name {
            fn from(e: $below) -> Self {
                $name::$variant(e)
            }
        })*
    };
}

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
