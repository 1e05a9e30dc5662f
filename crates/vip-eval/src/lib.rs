//! Evaluation of policies in the simulator, and the reports that mirror the paper's tables.
//!
//! - [`eval`]: seeded episodes in parallel simulators, batched policy calls, success with a
//!   Wilson interval, speed, perturbations, videos.
//! - [`stats`]: Wilson intervals and quantiles.

#![warn(missing_docs)]

pub mod error;
pub mod eval;
pub mod stats;

pub use error::{EvalError, Result};
