//! ConvMLP baseline: ResNet18 features of every camera and of the instruction image, the
//! box, pooled flow tokens and proprioception, concatenated into an MLP that outputs the
//! whole action chunk. Trained with L1.

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

use crate::loss::masked_l1;
use crate::policy::{Batch, Instruction, LossOutput, Observation, Policy, PolicyIo};
use crate::resnet::{NormKind, ResNet, ResNetConfig};
use crate::tokens::{baseline_features, FlowEncoder, FlowEncoderConfig};

/// ConvMLP configuration.
#[derive(Config, Debug, PartialEq)]
pub struct ConvMlpConfig {
    /// Inputs and outputs.
    #[config(default = "PolicyIo::new()")]
    pub io: PolicyIo,
    /// Image backbone (shared by cameras and instruction).
    #[config(default = "ResNetConfig::new()")]
    pub backbone: ResNetConfig,
    /// Hidden width of the MLP.
    #[config(default = 1024)]
    pub hidden: usize,
    /// Hidden layers of the MLP.
    #[config(default = 2)]
    pub hidden_layers: usize,
    /// Width of the box and flow features.
    #[config(default = 64)]
    pub cond_dim: usize,
}

impl ConvMlpConfig {
    /// CPU-sized variant for tests (same shapes as `VirtConfig::tiny`).
    pub fn tiny() -> Self {
        Self::new()
            .with_io(PolicyIo::tiny())
            .with_backbone(ResNetConfig::tiny(NormKind::Batch))
            .with_hidden(64)
            .with_cond_dim(16)
    }

    /// Parameter prefixes fine-tuning takes from a pre-trained ConvMLP: the backbone; the MLP,
    /// its head and the box and flow encoders start fresh.
    pub fn pretrained_prefixes(&self) -> &'static [&'static str] {
        &["backbone."]
    }

    /// Parameter prefixes of the output heads: the action head. `Transfer::AllButHeads` loads everything
    /// else.
    pub fn head_prefixes(&self) -> &'static [&'static str] {
        &["head."]
    }

    /// Checks the configuration (one error naming the field and what it may be).
    pub fn validate(&self) -> crate::Result<()> {
        use crate::limits::{count, MAX_LAYERS, MAX_WIDTH};
        self.io.validate_at("model.io")?;
        self.backbone.validate_at("model.backbone")?;
        count("model.hidden", self.hidden, 1..=MAX_WIDTH)?;
        count("model.hidden_layers", self.hidden_layers, 0..=MAX_LAYERS)?;
        count("model.cond_dim", self.cond_dim, 1..=MAX_WIDTH)?;
        Ok(())
    }

    /// Builds the policy.
    pub fn init(&self, device: &Device) -> ConvMlp {
        let c = self.backbone.out_channels();
        let input =
            self.io.cameras * c + c + 2 * self.cond_dim + self.io.history * self.io.proprio_dim;
        let mut mlp = Vec::new();
        let mut width = input;
        for _ in 0..self.hidden_layers {
            mlp.push(LinearConfig::new(width, self.hidden).init(device));
            width = self.hidden;
        }
        ConvMlp {
            backbone: self.backbone.init(device),
            box_embed: LinearConfig::new(4, self.cond_dim).init(device),
            flow_encoder: FlowEncoderConfig::new(self.io.flow_frames, self.cond_dim).init(device),
            mlp,
            head: LinearConfig::new(width, self.io.chunk * self.io.action_dim).init(device),
            chunk: self.io.chunk,
            action_dim: self.io.action_dim,
            cond_dim: self.cond_dim,
        }
    }
}

/// See [`ConvMlpConfig`].
#[derive(Module, Debug)]
pub struct ConvMlp {
    /// ResNet18 backbone.
    pub backbone: ResNet,
    /// Box features.
    pub box_embed: Linear,
    /// Flow tokens (mean-pooled).
    pub flow_encoder: FlowEncoder,
    /// Hidden layers.
    pub mlp: Vec<Linear>,
    /// Output layer, `chunk * action_dim` wide.
    pub head: Linear,
    /// Chunk length.
    pub chunk: usize,
    /// Action width.
    pub action_dim: usize,
    /// Box/flow feature width.
    pub cond_dim: usize,
}

impl ConvMlp {
    /// # Shapes
    /// - see [`Observation`], [`Instruction`]; returns `[batch, chunk, action_dim]`.
    pub fn forward(&self, obs: &Observation, ins: &Instruction) -> Tensor<3> {
        let mut x = baseline_features(
            obs,
            ins,
            |images| self.backbone.pooled(images),
            &self.box_embed,
            &self.flow_encoder,
            self.cond_dim,
        );
        for layer in &self.mlp {
            x = relu(layer.forward(x));
        }
        let b = obs.images.dims()[0];
        self.head.forward(x).reshape([b, self.chunk, self.action_dim])
    }
}

impl Policy for ConvMlp {
    fn loss(&self, batch: &Batch) -> LossOutput {
        let pred = self.forward(&batch.observation, &batch.instruction);
        let l1 = masked_l1(pred, batch.actions.clone(), batch.action_valid.clone());
        LossOutput { total: l1.clone(), parts: vec![("l1", l1.detach())] }
    }

    fn predict_chunk(&self, observation: &Observation, instruction: &Instruction) -> Tensor<3> {
        self.forward(observation, instruction)
    }
}
