//! Models for VIP (Vision Instructed Pre-training, ICML 2025) in burn.
//!
//! - [`vit`]: the DINOv2 ViT encoder; [`import`]: checkpoint formats and key renaming.
//! - [`loss`]: the Laplace NLL of paper Eq. 1 and its L1 ablation.
//! - [`policy`]: the one interface trainers and evaluators use; [`policies`]: VIRT and the
//!   ACT, Diffusion Policy and ConvMLP baselines.
//! - [`checkpoint`]: safetensors weights + JSON config + normalisation stats + data spec.
//! - [`text`]: the all-MiniLM-L6-v2 sentence encoder of text instructions.
//! - [`worldmodel`]: the conditional U-Net predicting a camera's future frame (Table 2 "Future").
//! - [`preprocess`]: raw images / boxes / proprio → input tensors; [`runner`]: a loaded policy
//!   answering raw requests in robot units (evaluation, serving).
//!
//! Models are written once against burn's dispatch backend; [`device`] says where they run:
//! burn's `flex` CPU backend by default, wgpu or CUDA when the crate features of those names are on.

#![warn(missing_docs)]

pub mod checkpoint;
pub mod device;
pub mod error;
pub mod gradcheck;
pub mod import;
pub mod limits;
pub mod loss;
pub mod policies;
pub mod policy;
pub mod preprocess;
pub mod resnet;
pub mod runner;
pub mod text;
pub mod tokens;
pub mod transformer;
pub mod unet1d;
pub mod vit;
pub mod worldmodel;

pub use device::DeviceSpec;
pub use error::{NnError, Result};
