//! Evaluation of policies in the simulator, and the reports that mirror the paper's tables.
//!
//! - [`eval`]: seeded episodes in parallel simulators, batched policy calls, success with a
//!   Wilson interval, speed, perturbations, videos.
//! - [`experiment`]: grids that mirror the paper's tables, several training seeds per arm,
//!   resumable, with `report.md` (VIP − scratch with its interval) and charts.
//! - [`stats`]: Wilson intervals, and Newcombe's interval of a difference of two success rates
//!   (quantiles are `vip_core::stats`).
//! - [`plot`]: PNG line charts (training curves, log y for losses), grouped bar charts with
//!   error whiskers (success rates per task), and the curves of a run's `metrics.jsonl`.

#![warn(missing_docs)]

pub mod error;
pub mod eval;
pub mod experiment;
pub mod plot;
pub mod stats;

pub use error::{EvalError, Result};

/// Writes `text` to `dir/name` whole ([`vip_core::fs::write_atomic`]): a reader sees the old
/// file or the new one, never a part (the experiment's completion markers rely on it).
pub(crate) fn write_whole(dir: &std::path::Path, name: &str, text: &str) -> Result<()> {
    let path = dir.join(name);
    vip_core::fs::write_atomic(&path, text.as_bytes()).map_err(|e| EvalError::io(path, e))
}
