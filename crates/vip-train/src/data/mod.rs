//! Training samples: dataset rows → current images, instruction (future frame + point flows
//! in pre-training, target crop in fine-tuning), action chunk, proprioception and stage, laid
//! out as host batches by background threads.
//!
//! The batch of step `n` depends only on the seed and `n` (rows from seeded epoch shuffles,
//! instruction camera and flow masking from a per-sample seeded stream), so a resumed run
//! sees exactly the batches an uninterrupted one would.
//!
//! - [`TrainData::open`] (`open.rs`): datasets, policy cameras, normalisation, the data spec,
//!   the training rows, the sentences of a text-instructed fine-tuning;
//! - [`TrainData::assemble`] (`batch.rs`): the host batch of one step;
//! - [`Loader`] (`loader.rs`): background threads and the seeded epoch shuffles.

use vip_data::frames::FrameStore;
use vip_data::window::WindowConfig;
use vip_data::LeRobotDataset;
use vip_flow::store::FlowSidecar;
use vip_nn::checkpoint::{DataSpec, NormStats};
use vip_nn::policy::PolicyIo;
use vip_nn::preprocess::InputBatch;
use vip_nn::text::SentenceEncoder;

use crate::config::TrainConfig;
use vip_flow::boxes::BoxTable;

mod batch;
mod loader;
mod open;

pub(crate) use open::resolve_cameras;

pub use loader::Loader;

impl TrainData {
    /// Width of the sentence embeddings the policy must take (0: not text-instructed).
    pub fn text_dim(&self) -> usize {
        self.text.as_ref().map_or(0, SentenceEncoder::dim)
    }
}

/// One dataset of the training mix with its decoded frames and (pre-training) flows.
pub struct SourceDataset {
    /// The dataset.
    pub ds: LeRobotDataset,
    /// Decoded frames of the policy cameras at the dataset's own resolution.
    pub frames: FrameStore,
    /// Point flows (pre-training only).
    pub flows: Option<FlowSidecar>,
    /// For each policy camera, its index in the flow sidecar's cameras.
    flow_camera: Vec<Option<usize>>,
    /// For each policy camera, its index in the dataset's per-camera target boxes.
    box_camera: Vec<usize>,
    /// Target boxes from a box file (instead of the dataset's `box_key` feature).
    box_table: Option<BoxTable>,
}

/// Everything the loader threads share: datasets, the sample list, shapes and settings.
pub struct TrainData {
    /// The datasets.
    pub sets: Vec<SourceDataset>,
    /// Training samples as (dataset, row).
    pub items: Vec<(usize, usize)>,
    /// Policy shapes, with cameras / action / proprio / flow sizes taken from the data.
    pub io: PolicyIo,
    /// What the policy is trained on (saved in checkpoints).
    pub spec: DataSpec,
    /// Normalisation of actions and proprioception (from the first dataset's statistics).
    pub stats: NormStats,
    /// Stages of the policy's stage head (0: none).
    pub stages: usize,
    /// The sentence encoder of a text-instructed fine-tuning (its cache holds every row's
    /// sentence after [`TrainData::open`]).
    pub text: Option<SentenceEncoder>,
    config: TrainConfig,
    window: WindowConfig,
}

/// A batch in host memory, ready to become tensors.
#[derive(Debug, Clone)]
pub struct HostBatch {
    /// Images, proprioception, instruction and flows.
    pub inputs: InputBatch,
    /// `[batch, chunk, action_dim]`, normalised.
    pub actions: Vec<f32>,
    /// `[batch, chunk]`, 1 = real step.
    pub action_valid: Vec<f32>,
    /// `[batch]` sub-task stages, when the policy has a stage head.
    pub stage: Option<Vec<i64>>,
    /// Flows given to the model / flows the clips had (after masking), for the metrics.
    pub flows_kept: (usize, usize),
}

impl TrainData {
    /// Samples in one epoch.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}
