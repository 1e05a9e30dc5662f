//! ACT, Action Chunking with Transformers (Zhao et al., RSS 2023), as a VIP baseline.
//!
//! A CVAE: in training, a transformer encoder reads [CLS, proprio, action chunk] and gives a
//! 32-d latent z (mean, log-variance); at inference z = 0. The policy is a DETR-style
//! transformer (encoder over ResNet18 feature-map tokens of every camera and of the
//! instruction image, the box, flows, proprio and z; decoder with T queries). Loss: L1 on
//! the chunk + `kl_weight` · KL(q(z) ‖ N(0, I)).

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::Distribution;

use crate::loss::masked_l1;
use crate::policy::{Batch, Instruction, LossOutput, Observation, Policy, PolicyIo};
use crate::resnet::{NormKind, ResNet, ResNetConfig};
use crate::tokens::{BoxEmbed, FlowEncoder, FlowEncoderConfig};
use crate::transformer::{decode_queries, DecoderLayer, EncoderLayer, TransformerLayerConfig};

/// ACT configuration (defaults: docs/architecture.md, *Models*, 4 encoder / 1 decoder layers, latent 32).
#[derive(Config, Debug, PartialEq)]
pub struct ActConfig {
    /// Inputs and outputs.
    #[config(default = "PolicyIo::new()")]
    pub io: PolicyIo,
    /// Image backbone.
    #[config(default = "ResNetConfig::new()")]
    pub backbone: ResNetConfig,
    /// Transformer width.
    #[config(default = 512)]
    pub d_model: usize,
    /// Heads.
    #[config(default = 8)]
    pub n_heads: usize,
    /// FFN width.
    #[config(default = 3200)]
    pub d_ffn: usize,
    /// Encoder layers of the policy transformer.
    #[config(default = 4)]
    pub encoder_layers: usize,
    /// Decoder layers.
    #[config(default = 1)]
    pub decoder_layers: usize,
    /// Encoder layers of the CVAE encoder.
    #[config(default = 4)]
    pub vae_encoder_layers: usize,
    /// Latent width.
    #[config(default = 32)]
    pub latent_dim: usize,
    /// Weight of the KL term (ACT uses 10).
    #[config(default = 10.0)]
    pub kl_weight: f64,
    /// Dropout.
    #[config(default = 0.1)]
    pub dropout: f64,
}

impl ActConfig {
    /// CPU-sized variant for tests.
    pub fn tiny() -> Self {
        Self::new()
            .with_io(PolicyIo::tiny())
            .with_backbone(ResNetConfig::tiny(NormKind::Batch))
            .with_d_model(32)
            .with_n_heads(4)
            .with_d_ffn(64)
            .with_encoder_layers(1)
            .with_vae_encoder_layers(1)
            .with_latent_dim(8)
            .with_dropout(0.0)
    }

    /// Checks the configuration (one error naming the field and what it may be).
    pub fn validate(&self) -> crate::Result<()> {
        use crate::limits::{at_least, count, heads, real, MAX_LAYERS, MAX_WIDTH};
        self.io.validate_at("model.io")?;
        self.backbone.validate_at("model.backbone")?;
        count("model.d_model", self.d_model, 1..=MAX_WIDTH)?;
        heads("model.n_heads", self.n_heads, "model.d_model", self.d_model)?;
        count("model.d_ffn", self.d_ffn, 1..=MAX_WIDTH)?;
        count("model.encoder_layers", self.encoder_layers, 0..=MAX_LAYERS)?;
        count("model.decoder_layers", self.decoder_layers, 1..=MAX_LAYERS)?;
        count("model.vae_encoder_layers", self.vae_encoder_layers, 0..=MAX_LAYERS)?;
        count("model.latent_dim", self.latent_dim, 1..=MAX_WIDTH)?;
        at_least("model.kl_weight", self.kl_weight, 0.0)?;
        real("model.dropout", self.dropout, 0.0, 1.0, true)?;
        Ok(())
    }

    /// Feature-map size of the backbone for an image (stride 32, as the convolutions round).
    fn feature_grid(h: usize, w: usize) -> usize {
        let down = |x: usize| {
            let mut x = (x + 2 * 3 - 7) / 2 + 1; // conv1
            x = (x + 2 - 3) / 2 + 1; // maxpool
            for _ in 0..3 {
                x = (x + 2 - 3) / 2 + 1; // stride-2 3x3 convs of layers 2-4
            }
            x
        };
        down(h) * down(w)
    }

    /// Parameter prefixes fine-tuning takes from a pre-trained ACT: the backbone, the input
    /// projection, the encoder and the decoder; the CVAE encoder, the latent, proprioception,
    /// flow and box projections, heads and queries start fresh.
    pub fn pretrained_prefixes(&self) -> &'static [&'static str] {
        &["backbone.", "input_proj.", "encoder.", "decoder."]
    }

    /// Parameter prefixes of the output heads: the action head. `Transfer::AllButHeads` loads everything
    /// else.
    pub fn head_prefixes(&self) -> &'static [&'static str] {
        &["action_head."]
    }

    /// Builds the policy.
    pub fn init(&self, device: &Device) -> Act {
        let d = self.d_model;
        let layer =
            TransformerLayerConfig::new(d, self.n_heads, self.d_ffn).with_dropout(self.dropout);
        let small = Initializer::Normal { mean: 0.0, std: 0.02 };
        let cam_tokens = Self::feature_grid(self.io.image_height, self.io.image_width);
        let ins_tokens = Self::feature_grid(self.io.instruction_height, self.io.instruction_width);
        Act {
            backbone: self.backbone.init(device),
            input_proj: Conv2dConfig::new([self.backbone.out_channels(), d], [1, 1]).init(device),
            camera_pos: small.init([self.io.cameras * cam_tokens, d], device),
            instruction_pos: small.init([ins_tokens, d], device),
            extra_pos: small.init([4, d], device),
            box_embed: BoxEmbed::new(d, device),
            flow_encoder: FlowEncoderConfig::new(self.io.flow_frames, d).init(device),
            proprio_proj: LinearConfig::new(self.io.history * self.io.proprio_dim, d).init(device),
            latent_out_proj: LinearConfig::new(self.latent_dim, d).init(device),
            encoder: (0..self.encoder_layers).map(|_| layer.init_encoder(device)).collect(),
            decoder: (0..self.decoder_layers).map(|_| layer.init_decoder(device)).collect(),
            query_embed: small.init([self.io.chunk, d], device),
            action_head: LinearConfig::new(d, self.io.action_dim).init(device),
            vae_cls: small.init([1, d], device),
            vae_action_proj: LinearConfig::new(self.io.action_dim, d).init(device),
            vae_proprio_proj: LinearConfig::new(self.io.history * self.io.proprio_dim, d)
                .init(device),
            vae_pos: small.init([2 + self.io.chunk, d], device),
            vae_encoder: (0..self.vae_encoder_layers).map(|_| layer.init_encoder(device)).collect(),
            latent_proj: LinearConfig::new(d, 2 * self.latent_dim).init(device),
            latent_dim: self.latent_dim,
            kl_weight: self.kl_weight,
        }
    }
}

/// See [`ActConfig`].
#[derive(Module, Debug)]
pub struct Act {
    /// ResNet18 backbone (cameras and instruction).
    pub backbone: ResNet,
    /// Feature map → tokens.
    pub input_proj: Conv2d,
    /// Learned position of every camera token, `[cameras * tokens, d]`.
    pub camera_pos: Param<Tensor<2>>,
    /// Learned position of every instruction token, `[tokens, d]`.
    pub instruction_pos: Param<Tensor<2>>,
    /// Positions of the latent, proprio, box and flow tokens, `[4, d]`.
    pub extra_pos: Param<Tensor<2>>,
    /// Box token.
    pub box_embed: BoxEmbed,
    /// Flow tokens.
    pub flow_encoder: FlowEncoder,
    /// Proprio token.
    pub proprio_proj: Linear,
    /// z → token.
    pub latent_out_proj: Linear,
    /// Policy transformer encoder.
    pub encoder: Vec<EncoderLayer>,
    /// Policy transformer decoder.
    pub decoder: Vec<DecoderLayer>,
    /// T queries, `[chunk, d]`.
    pub query_embed: Param<Tensor<2>>,
    /// Action head.
    pub action_head: Linear,
    /// CVAE [CLS] token, `[1, d]`.
    pub vae_cls: Param<Tensor<2>>,
    /// CVAE action embedding.
    pub vae_action_proj: Linear,
    /// CVAE proprio embedding.
    pub vae_proprio_proj: Linear,
    /// CVAE positions, `[2 + chunk, d]`.
    pub vae_pos: Param<Tensor<2>>,
    /// CVAE encoder.
    pub vae_encoder: Vec<EncoderLayer>,
    /// CLS → (mean, log-variance).
    pub latent_proj: Linear,
    /// Latent width.
    pub latent_dim: usize,
    /// KL weight.
    pub kl_weight: f64,
}

impl Act {
    fn feature_tokens(&self, images: Tensor<4>) -> Tensor<3> {
        let f = self.input_proj.forward(self.backbone.forward(images));
        let [n, d, h, w] = f.dims();
        f.reshape([n, d, h * w]).swap_dims(1, 2)
    }

    fn flat_proprio(obs: &Observation) -> Tensor<2> {
        let [b, h, p] = obs.proprio.dims();
        obs.proprio.clone().reshape([b, h * p])
    }

    /// CVAE posterior of the latent given the target chunk.
    ///
    /// # Shapes
    /// - `actions`: `[batch, chunk, action_dim]`, `valid`: `[batch, chunk]`
    /// - returns mean and log-variance, each `[batch, latent]`
    pub fn posterior(
        &self,
        obs: &Observation,
        actions: Tensor<3>,
        valid: Tensor<2>,
    ) -> (Tensor<2>, Tensor<2>) {
        let [b, t, _] = actions.dims();
        let d = self.vae_pos.dims()[1];
        let device = actions.device();
        let cls = self.vae_cls.val().unsqueeze_dim::<3>(0).expand([b, 1, d]);
        let prop = self.vae_proprio_proj.forward(Self::flat_proprio(obs)).unsqueeze_dim(1);
        let acts = self.vae_action_proj.forward(actions);
        let mut x = Tensor::cat(vec![cls, prop, acts], 1);
        let pos = self.vae_pos.val().unsqueeze_dim::<3>(0).expand([b, 2 + t, d]);
        let pad = Tensor::cat(
            vec![Tensor::<2, Bool>::full([b, 2], false, &device), valid.lower_equal_elem(0.5)],
            1,
        );
        for layer in &self.vae_encoder {
            x = layer.forward(x, pos.clone(), Some(pad.clone()));
        }
        let stats = self.latent_proj.forward(x.narrow(1, 0, 1).reshape([b, d]));
        (
            stats.clone().narrow(1, 0, self.latent_dim),
            stats.narrow(1, self.latent_dim, self.latent_dim),
        )
    }

    /// Decodes an action chunk for a latent `z`.
    ///
    /// # Shapes
    /// - `z`: `[batch, latent]`; returns `[batch, chunk, action_dim]`
    pub fn decode(&self, obs: &Observation, ins: &Instruction, z: Tensor<2>) -> Tensor<3> {
        let [b, c, ch, h, w] = obs.images.dims();
        let cam = self.feature_tokens(obs.images.clone().reshape([b * c, ch, h, w]));
        let [_, n, d] = cam.dims();
        let cam = cam.reshape([b, c * n, d]);
        let ins_tokens = self.feature_tokens(ins.image.clone());
        let ni = ins_tokens.dims()[1];
        let extra = |i: usize| self.extra_pos.val().narrow(0, i, 1).unsqueeze_dim::<3>(0);
        let latent = self.latent_out_proj.forward(z).unsqueeze_dim(1);
        let prop = self.proprio_proj.forward(Self::flat_proprio(obs)).unsqueeze_dim(1);
        let boxes = self.box_embed.forward(ins.boxes.clone());
        let mut tokens = vec![latent, prop, boxes, cam, ins_tokens];
        let mut pos = vec![
            extra(0).expand([b, 1, d]),
            extra(1).expand([b, 1, d]),
            extra(2).expand([b, 1, d]),
            self.camera_pos.val().unsqueeze_dim::<3>(0).expand([b, c * n, d]),
            self.instruction_pos.val().unsqueeze_dim::<3>(0).expand([b, ni, d]),
        ];
        let device = obs.images.device();
        let mut pad = vec![Tensor::<2, Bool>::full([b, 3 + c * n + ni], false, &device)];
        if let Some((f, fpad)) = self.flow_encoder.tokens(&ins.flows, &ins.flow_valid) {
            let nf = f.dims()[1];
            tokens.push(f);
            pos.push(extra(3).expand([b, nf, d]));
            pad.push(fpad);
        }
        let (mut memory, memory_pos, pad) =
            (Tensor::cat(tokens, 1), Tensor::cat(pos, 1), Tensor::cat(pad, 1));
        for layer in &self.encoder {
            memory = layer.forward(memory, memory_pos.clone(), Some(pad.clone()));
        }
        let queries = self.query_embed.val();
        let tgt = decode_queries(&self.decoder, queries, memory, memory_pos, pad, |_, _| {});
        self.action_head.forward(tgt)
    }
}

impl Policy for Act {
    fn loss(&self, batch: &Batch) -> LossOutput {
        let (mu, logvar) =
            self.posterior(&batch.observation, batch.actions.clone(), batch.action_valid.clone());
        let eps = Tensor::<2>::random(mu.shape(), Distribution::Normal(0.0, 1.0), &mu.device());
        let z = mu.clone() + (logvar.clone() * 0.5).exp() * eps;
        let pred = self.decode(&batch.observation, &batch.instruction, z);
        let l1 = masked_l1(pred, batch.actions.clone(), batch.action_valid.clone());
        let b = mu.dims()[0] as f64;
        // KL(N(mu, σ²) ‖ N(0, 1)) summed over latent dims, averaged over the batch.
        let kl = ((logvar.clone().exp() + mu.powi_scalar(2) - logvar - 1.0) * 0.5).sum() / b;
        let total = l1.clone() + kl.clone() * self.kl_weight;
        LossOutput { total, parts: vec![("l1", l1.detach()), ("kl", kl.detach())] }
    }

    fn predict_chunk(&self, observation: &Observation, instruction: &Instruction) -> Tensor<3> {
        let b = observation.images.dims()[0];
        let z = Tensor::<2>::zeros([b, self.latent_dim], &observation.images.device());
        self.decode(observation, instruction, z)
    }
}
