//! What every stage of vip shares and none owns. It depends on nothing, so any crate may use
//! it: crash-safe file writes ([`fs`]) and the one quantile definition ([`stats`]).
//!
//! Keep it small: a helper belongs here only when two crates that do not depend on each other
//! both need it.

pub mod fs;
pub mod stats;
