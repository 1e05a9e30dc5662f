//! VIP evaluation: policies in the simulator, reports, and the plots that go with them.
//!
//! - [`plot`]: PNG line charts (training curves, log y for losses), grouped bar charts with
//!   error whiskers (success rates per task), and the curves of a run's `metrics.jsonl`.

#![warn(missing_docs)]

pub mod plot;
