//! `vip-data`: LeRobot v3.0 datasets in Rust.
//!
//! - [`writer`]: write datasets (video or PNG storage) that LeRobot 0.6.1 loads;
//! - [`reader`]: read any v3.0 dataset on disk (multiple chunks/files, H.264 or AV1 video,
//!   any cameras, extra features), with DROID's conventions in [`droid`];
//! - [`frames`]: decode each video once into a memory-mapped frame cache at training size;
//! - [`window`]: training windows (current frame, future frame t+K, action chunk with
//!   padding mask, proprioception history) and normalisation from `stats.json` (vip-train's
//!   loader assembles batches of them);
//! - [`check`]: validation that reports every problem with its file;
//! - [`media`]: PNG images, contact sheets and MP4 videos written (read back by [`video`]).
//!
//! It does not link the simulator: collection from it is the `vip-collect` crate.

pub mod arrow_io;
pub mod check;
pub mod droid;
mod error;
pub mod frames;
pub mod info;
pub mod media;
pub mod reader;
pub mod stats;
pub mod video;
pub mod window;
pub mod writer;

pub use error::{DataError, Result};
pub use info::{DatasetInfo, FeatureSpec, Features};
pub use reader::LeRobotDataset;
pub use writer::{ColumnData, DatasetWriter, EpisodeRecord, Storage, WriterOptions};
