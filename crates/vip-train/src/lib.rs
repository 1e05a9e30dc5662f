//! VIP training: pre-training with the future frame and progressively masked point flows as
//! the vision instruction, fine-tuning with the target crop, for any policy of `vip-nn`.
//!
//! - [`config`]: the settings ([`config::TrainConfig`]); learning-rate and flow-mask schedules.
//! - [`data`]: dataset rows → host batches, assembled by background threads, deterministic per step.
//! - [`optim`]: AdamW, global-norm clipping, parameter identities for exact resume.
//! - [`run`]: the run folder, atomic checkpoints, `last`.
//! - [`trainer`]: the loop ([`trainer::train`], [`trainer::resume`]).
//! - [`worldmodel`]: training the future-frame world model and judging it (PSNR / SSIM).

#![warn(missing_docs)]

pub mod config;
pub mod data;
pub mod error;
pub mod optim;
pub mod run;
pub mod trainer;
pub mod worldmodel;

pub use config::{Stage, TrainConfig};
pub use error::{Result, TrainError};
