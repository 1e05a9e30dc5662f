//! What every stage of vip shares and none owns. It depends on nothing, so any crate may use
//! it: crash-safe file writes ([`fs`]), the one quantile definition ([`stats`]), worker threads
//! whose panics become errors ([`thread`]) and the I/O error every crate reports ([`IoError`]).
//!
//! Keep it small: a helper belongs here only when two crates that do not depend on each other
//! both need it.

pub mod fs;
pub mod stats;
pub mod thread;

mod error;
pub use error::IoError;
