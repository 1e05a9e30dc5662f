//! VIRT, the Vision Instructed Robotic Transformer (VIP paper, ICML 2025, §3).
//!
//! Every camera image goes through the DINOv2 encoder separately; the instruction image
//! (future frame in pre-training, target crop afterwards) goes through the same encoder and
//! comes with a box token; point flows become tokens through an MLP; proprioception becomes
//! tokens too. These tokens are the memory of a DETR decoder (no encoder layers) whose T
//! learned queries give one action, one log σ each, per decoder layer; the loss (paper Eq. 1)
//! is summed over the layers. A stage head optionally predicts the current sub-task.
//!
//! For the paper's ablation without DINOv2 (Table 3's first row), `resnet` puts a ResNet18 in
//! the encoder's place: each position of its last feature map is a token.

use burn::module::Param;
use burn::nn::loss::CrossEntropyLossConfig;
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;

use crate::loss::{laplace_nll, masked_l1, LOG_SIGMA_CLAMP};
use crate::policy::{Batch, Instruction, LossOutput, Observation, Policy, PolicyIo, Prediction};
use crate::resnet::{ResNet, ResNetConfig};
use crate::tokens::{pixel_keep_mask, BoxEmbed, FlowEncoder, FlowEncoderConfig, PixelMaskKind};
use crate::transformer::{decode_queries, DecoderLayer, TransformerLayerConfig};
use crate::vit::{Vit, VitConfig};

/// VIRT configuration (defaults: the paper's model, docs/architecture.md, *Models*).
#[derive(Config, Debug, PartialEq)]
pub struct VirtConfig {
    /// Inputs and outputs.
    #[config(default = "PolicyIo::new()")]
    pub io: PolicyIo,
    /// Image encoder (DINOv2 ViT-S/14 in the paper).
    pub encoder: VitConfig,
    /// Encode the images with this ResNet18 instead (the ablation without DINOv2; `encoder`
    /// is then unused): each position of its last feature map is a token.
    #[config(default = "None")]
    pub resnet: Option<ResNetConfig>,
    /// Decoder width.
    #[config(default = 512)]
    pub d_model: usize,
    /// Decoder heads.
    #[config(default = 8)]
    pub n_heads: usize,
    /// Decoder FFN width.
    #[config(default = 3200)]
    pub d_ffn: usize,
    /// Decoder layers.
    #[config(default = 3)]
    pub decoder_layers: usize,
    /// Dropout in the decoder.
    #[config(default = 0.1)]
    pub dropout: f64,
    /// Number of sub-task stages predicted by the stage head (0: no head).
    #[config(default = 0)]
    pub stages: usize,
    /// Weight of the stage cross-entropy.
    #[config(default = 1.0)]
    pub stage_weight: f64,
    /// Model σ (paper Eq. 1); false trains plain L1 (the ablation).
    #[config(default = true)]
    pub use_uncertainty: bool,
    /// Pixel masking used in training.
    #[config(default = "PixelMaskKind::Grid")]
    pub pixel_mask: PixelMaskKind,
    /// Fraction τ of training pixels masked.
    #[config(default = 0.5)]
    pub pixel_mask_ratio: f64,
    /// Grid-mask cell in pixels.
    #[config(default = 16)]
    pub grid_mask_cell: usize,
    /// Width of the sentence embeddings of a text-instructed VIRT (the paper's Table 2 "Text"
    /// row: 384, all-MiniLM-L6-v2); `None` for a vision-instructed one. A text-instructed
    /// VIRT takes one instruction token, the projected embedding, in place of the instruction
    /// image's tokens and its box token.
    #[config(default = "None")]
    pub text_dim: Option<usize>,
}

const TYPE_CAMERA: usize = 0;
const TYPE_INSTRUCTION: usize = 1;
const TYPE_BOX: usize = 2;
const TYPE_FLOW: usize = 3;
const TYPE_PROPRIO: usize = 4;

impl VirtConfig {
    /// The paper's VIRT: DINOv2 ViT-S/14, 4 cameras at 154x112, d 512, 8 heads, FFN 3200,
    /// 3 decoder layers, T = 20.
    pub fn paper() -> Self {
        Self::new(VitConfig::vit_s14())
    }

    /// CPU-sized VIRT for tests and demos.
    pub fn tiny() -> Self {
        Self::new(VitConfig::new(32, 2, 2).with_pretrain_image_size(56))
            .with_io(PolicyIo::tiny())
            .with_d_model(32)
            .with_n_heads(4)
            .with_d_ffn(64)
            .with_decoder_layers(2)
            .with_dropout(0.0)
            .with_stages(3)
            .with_grid_mask_cell(8)
    }

    /// The CPU model: virt-tiny about 4x wider (ViT 64-d, d_model 96, 3 decoder layers), at
    /// 56x42 with chunk 16 and the current state only; what `make demo` trains on 2 cores.
    /// No pixel masking: at 56x42 the grid mask hides most of a 3-pixel cube (with it, one
    /// move_box fine-tuning reached the container in 25 of 40 episodes; without, in 37).
    pub fn small() -> Self {
        Self::new(VitConfig::new(64, 2, 4).with_pretrain_image_size(56))
            .with_io(
                PolicyIo::tiny()
                    .with_image_height(42)
                    .with_image_width(56)
                    .with_chunk(16)
                    .with_history(1),
            )
            .with_d_model(96)
            .with_n_heads(4)
            .with_d_ffn(256)
            .with_decoder_layers(3)
            .with_dropout(0.0)
            .with_stages(3)
            .with_pixel_mask(PixelMaskKind::None)
            .with_grid_mask_cell(8)
    }

    /// Checks the configuration.
    pub fn validate(&self) -> crate::Result<()> {
        use crate::limits::{at_least, count, heads, real, MAX_IMAGE_SIDE, MAX_LAYERS};
        use crate::limits::{MAX_STAGES, MAX_WIDTH};
        self.io.validate_at("model.io")?;
        self.encoder.validate_at("model.encoder")?;
        count("model.encoder.in_channels", self.encoder.in_channels, 3..=3)?;
        count("model.d_model", self.d_model, 1..=MAX_WIDTH)?;
        heads("model.n_heads", self.n_heads, "model.d_model", self.d_model)?;
        count("model.d_ffn", self.d_ffn, 1..=MAX_WIDTH)?;
        count("model.decoder_layers", self.decoder_layers, 1..=MAX_LAYERS)?;
        real("model.dropout", self.dropout, 0.0, 1.0, true)?;
        count("model.stages", self.stages, 0..=MAX_STAGES)?;
        at_least("model.stage_weight", self.stage_weight, 0.0)?;
        real("model.pixel_mask_ratio", self.pixel_mask_ratio, 0.0, 1.0, false)?;
        count("model.grid_mask_cell", self.grid_mask_cell, 1..=MAX_IMAGE_SIDE)?;
        if let Some(t) = self.text_dim {
            count("model.text_dim", t, 1..=MAX_WIDTH)?;
        }
        if let Some(r) = &self.resnet {
            return r.validate_at("model.resnet");
        }
        let p = self.encoder.patch_size;
        if self.io.image_height < p
            || self.io.image_width < p
            || self.io.instruction_height < p
            || self.io.instruction_width < p
        {
            return Err(crate::NnError::Config(format!(
                "VIRT images must be at least one {p}px patch"
            )));
        }
        Ok(())
    }

    /// Parameter prefixes fine-tuning takes from a pre-trained VIRT: the DINOv2 encoder, the
    /// input projection and the decoder (docs/architecture.md, *Models*); heads, queries, token embeddings and
    /// the flow, box, text and proprioception projections start fresh.
    pub fn pretrained_prefixes(&self) -> &'static [&'static str] {
        if self.resnet.is_some() {
            &["resnet.", "input_proj.", "decoder."]
        } else {
            &["encoder.", "input_proj.", "decoder."]
        }
    }

    /// Tokens per image of `height` x `width` (with the ViT: the class token and the patches).
    fn tokens_for(&self, height: usize, width: usize) -> usize {
        match &self.resnet {
            Some(r) => {
                let (h, w) = r.feature_size(height, width);
                h * w
            }
            None => {
                let (gh, gw) = self.encoder.grid_for(height, width);
                1 + gh * gw
            }
        }
    }

    /// Parameter prefixes of the output heads: the action, log σ and stage heads, and the text
    /// projection (a crop-instructed checkpoint has none to give). `Transfer::AllButHeads`
    /// loads everything else.
    pub fn head_prefixes(&self) -> &'static [&'static str] {
        &["action_head.", "log_sigma_head.", "stage_head.", "text_proj."]
    }

    /// Builds VIRT with fresh weights (load the encoder with [`crate::import::load_vit`]).
    pub fn init(&self, device: &Device) -> Virt {
        let d = self.d_model;
        let camera_tokens = self.tokens_for(self.io.image_height, self.io.image_width);
        let instruction_tokens =
            self.tokens_for(self.io.instruction_height, self.io.instruction_width);
        let width = self.resnet.as_ref().map_or(self.encoder.embed_dim, |r| r.out_channels());
        let small = Initializer::Normal { mean: 0.0, std: 0.02 };
        let layer =
            TransformerLayerConfig::new(d, self.n_heads, self.d_ffn).with_dropout(self.dropout);
        Virt {
            encoder: self.resnet.is_none().then(|| self.encoder.init(device)),
            resnet: self.resnet.as_ref().map(|r| r.init(device)),
            input_proj: LinearConfig::new(width, d).init(device),
            camera_pos: small.init([camera_tokens, d], device),
            camera_embed: small.init([self.io.cameras, d], device),
            instruction_pos: small.init([instruction_tokens, d], device),
            type_embed: small.init([5, d], device),
            box_embed: BoxEmbed::new(d, device),
            flow_encoder: FlowEncoderConfig::new(self.io.flow_frames, d).init(device),
            proprio_proj: LinearConfig::new(self.io.proprio_dim, d).init(device),
            proprio_pos: small.init([self.io.history, d], device),
            query_embed: small.init([self.io.chunk, d], device),
            decoder: (0..self.decoder_layers).map(|_| layer.init_decoder(device)).collect(),
            decoder_norm: LayerNormConfig::new(d).init(device),
            action_head: LinearConfig::new(d, self.io.action_dim).init(device),
            log_sigma_head: LinearConfig::new(d, 1).init(device),
            stage_head: (self.stages > 0).then(|| LinearConfig::new(d, self.stages).init(device)),
            text_proj: self.text_dim.map(|t| LinearConfig::new(t, d).init(device)),
            shapes: VirtShapes::from(self),
        }
    }
}

/// Constants of a built VIRT that forward needs (a plain, non-parameter record).
#[derive(Module, Debug)]
pub struct VirtShapes {
    /// Cameras.
    pub cameras: usize,
    /// Model σ.
    pub use_uncertainty: bool,
    /// Weight of the stage loss.
    pub stage_weight: f64,
    /// Pixel-mask kind, as its index in [`PixelMaskKind`] order.
    pub pixel_mask: usize,
    /// τ.
    pub pixel_mask_ratio: f64,
    /// Grid-mask cell.
    pub grid_mask_cell: usize,
}

impl From<&VirtConfig> for VirtShapes {
    fn from(c: &VirtConfig) -> Self {
        Self {
            cameras: c.io.cameras,
            use_uncertainty: c.use_uncertainty,
            stage_weight: c.stage_weight,
            pixel_mask: mask_index(c.pixel_mask),
            pixel_mask_ratio: c.pixel_mask_ratio,
            grid_mask_cell: c.grid_mask_cell,
        }
    }
}

pub(crate) fn mask_index(k: PixelMaskKind) -> usize {
    match k {
        PixelMaskKind::None => 0,
        PixelMaskKind::Grid => 1,
        PixelMaskKind::Random => 2,
        PixelMaskKind::Patch => 3,
    }
}

pub(crate) fn mask_kind(i: usize) -> PixelMaskKind {
    [PixelMaskKind::None, PixelMaskKind::Grid, PixelMaskKind::Random, PixelMaskKind::Patch]
        [i.min(3)]
}

/// VIRT. Build with [`VirtConfig::init`].
#[derive(Module, Debug)]
pub struct Virt {
    /// Shared DINOv2 encoder (cameras and instruction); `None` with a ResNet18.
    pub encoder: Option<Vit>,
    /// The ResNet18 in the encoder's place (the ablation without DINOv2).
    pub resnet: Option<ResNet>,
    /// Encoder width → decoder width.
    pub input_proj: Linear,
    /// Learned position of each token within a camera, `[tokens, d]`.
    pub camera_pos: Param<Tensor<2>>,
    /// Learned camera identity, `[cameras, d]`.
    pub camera_embed: Param<Tensor<2>>,
    /// Learned position of each instruction token, `[tokens, d]`.
    pub instruction_pos: Param<Tensor<2>>,
    /// Token-type embedding (camera, instruction, box, flow, proprio), `[5, d]`.
    pub type_embed: Param<Tensor<2>>,
    /// Crop-box token.
    pub box_embed: BoxEmbed,
    /// Point-flow tokens.
    pub flow_encoder: FlowEncoder,
    /// Proprioception tokens.
    pub proprio_proj: Linear,
    /// Learned position of each proprio step, `[history, d]`.
    pub proprio_pos: Param<Tensor<2>>,
    /// T learned queries, `[chunk, d]`.
    pub query_embed: Param<Tensor<2>>,
    /// DETR decoder layers.
    pub decoder: Vec<DecoderLayer>,
    /// Norm applied to every layer's output before the heads.
    pub decoder_norm: LayerNorm,
    /// Action head.
    pub action_head: Linear,
    /// log σ head, one per step.
    pub log_sigma_head: Linear,
    /// Sub-task stage head.
    pub stage_head: Option<Linear>,
    /// Sentence embedding → the one instruction token of a text-instructed VIRT.
    pub text_proj: Option<Linear>,
    /// Constants.
    pub shapes: VirtShapes,
}

/// Per-decoder-layer predictions.
#[derive(Debug, Clone)]
pub struct VirtOutput {
    /// Actions of each layer, each `[batch, chunk, action_dim]` (last = final).
    pub actions: Vec<Tensor<3>>,
    /// log σ of each layer (clamped), each `[batch, chunk]`.
    pub log_sigma: Vec<Tensor<2>>,
    /// Stage logits from the last layer, `[batch, stages]`.
    pub stage_logits: Option<Tensor<2>>,
}

impl Virt {
    /// The image tokens of the encoder (or the ResNet).
    ///
    /// # Shapes
    /// - `images`: `[n, 3, H, W]` → `[n, tokens, width]`.
    fn encode(&self, images: Tensor<4>) -> Tensor<3> {
        match (&self.resnet, &self.encoder) {
            (Some(r), _) => {
                let f = r.forward(images);
                let [n, c, h, w] = f.dims();
                f.reshape([n, c, h * w]).swap_dims(1, 2)
            }
            (None, Some(vit)) => vit.forward(images),
            (None, None) => unreachable!("VirtConfig::init builds one of them"),
        }
    }

    fn type_token(&self, kind: usize) -> Tensor<3> {
        self.type_embed.val().narrow(0, kind, 1).unsqueeze_dim(0) // [1, 1, d]
    }

    /// Memory tokens, their positional embeddings and padding mask.
    ///
    /// # Shapes
    /// - returns `[batch, tokens, d]`, `[batch, tokens, d]`, `[batch, tokens]` (true = padding)
    pub fn memory(
        &self,
        obs: &Observation,
        ins: &Instruction,
        keep: Option<Tensor<4>>,
    ) -> (Tensor<3>, Tensor<3>, Tensor<2, Bool>) {
        let [b, c, ch, h, w] = obs.images.dims();
        let device = obs.images.device();
        let mut images = obs.images.clone().reshape([b * c, ch, h, w]);
        if let Some(keep) = keep {
            images = images * keep;
        }
        let cam = self.input_proj.forward(self.encode(images)); // [b*c, n, d]
        let [_, n, d] = cam.dims();
        let cam = cam.reshape([b, c * n, d]);
        let cam_pos = (self.camera_pos.val().unsqueeze_dim::<3>(0) // [1, n, d]
            + self.camera_embed.val().unsqueeze_dim::<3>(1)) // [c, 1, d]
        .reshape([1, c * n, d])
            + self.type_token(TYPE_CAMERA);

        let (ins_tokens, ins_pos) = self.instruction_tokens(ins, b, d, &device);
        let ni = ins_tokens.dims()[1];

        let prop = self.proprio_proj.forward(obs.proprio.clone());
        let [_, hist, _] = prop.dims();
        let prop_pos = self.proprio_pos.val().unsqueeze_dim::<3>(0) + self.type_token(TYPE_PROPRIO);

        let mut tokens = vec![cam, ins_tokens, prop];
        let mut pos = vec![cam_pos.expand([b, c * n, d]), ins_pos, prop_pos.expand([b, hist, d])];
        let fixed = c * n + ni + hist;
        let mut pad = vec![Tensor::<2, Bool>::full([b, fixed], false, &device)];
        if let Some((flow_tokens, flow_pad)) = self.flow_encoder.tokens(&ins.flows, &ins.flow_valid)
        {
            let nf = flow_tokens.dims()[1];
            tokens.push(flow_tokens);
            pos.push(self.type_token(TYPE_FLOW).expand([b, nf, d]));
            pad.push(flow_pad);
        }
        (Tensor::cat(tokens, 1), Tensor::cat(pos, 1), Tensor::cat(pad, 1))
    }

    /// The instruction's tokens and their positions, `[batch, n, d]` each: the instruction
    /// image's tokens and the box token, or (text-instructed) the one projected sentence
    /// embedding. A text-instructed VIRT called with no text (a direct model call: the runner
    /// refuses it) sees a zero embedding.
    fn instruction_tokens(
        &self,
        ins: &Instruction,
        b: usize,
        d: usize,
        device: &Device,
    ) -> (Tensor<3>, Tensor<3>) {
        if let Some(proj) = &self.text_proj {
            let dim = proj.weight.dims()[0];
            let text = match &ins.text {
                Some(t) => t.clone(),
                None => Tensor::zeros([b, dim], device),
            };
            let token = proj.forward(text).unsqueeze_dim::<3>(1);
            return (token, self.type_token(TYPE_INSTRUCTION).expand([b, 1, d]));
        }
        let image = self.input_proj.forward(self.encode(ins.image.clone()));
        let ni = image.dims()[1];
        let image_pos =
            self.instruction_pos.val().unsqueeze_dim::<3>(0) + self.type_token(TYPE_INSTRUCTION);
        let box_token = self.box_embed.forward(ins.boxes.clone());
        let tokens = Tensor::cat(vec![image, box_token], 1);
        let pos = Tensor::cat(
            vec![image_pos.expand([b, ni, d]), self.type_token(TYPE_BOX).expand([b, 1, d])],
            1,
        );
        (tokens, pos)
    }

    /// Runs the decoder and heads.
    ///
    /// # Shapes
    /// - see [`Observation`] and [`Instruction`]; `keep`: optional `[batch * cameras, 1, H, W]`
    ///   pixel keep-mask for the camera images.
    pub fn forward(
        &self,
        obs: &Observation,
        ins: &Instruction,
        keep: Option<Tensor<4>>,
    ) -> VirtOutput {
        let (memory, memory_pos, pad) = self.memory(obs, ins, keep);
        let mut out = VirtOutput { actions: vec![], log_sigma: vec![], stage_logits: None };
        let mut last = None;
        let queries = self.query_embed.val();
        decode_queries(&self.decoder, queries, memory, memory_pos, pad, |tgt, _| {
            let h = self.decoder_norm.forward(tgt.clone());
            out.actions.push(self.action_head.forward(h.clone()));
            let ls = self.log_sigma_head.forward(h.clone()).squeeze_dim::<2>(2);
            out.log_sigma.push(ls.clamp(LOG_SIGMA_CLAMP.0, LOG_SIGMA_CLAMP.1));
            last = Some(h);
        });
        if let (Some(head), Some(h)) = (&self.stage_head, last) {
            out.stage_logits = Some(head.forward(h.mean_dim(1).squeeze_dim::<2>(1)));
        }
        out
    }

    /// Where the action queries look (the paper's Fig. 1): the last decoder layer's
    /// cross-attention, averaged over heads and queries, on each camera's tokens laid out on
    /// its grid (the ViT's patches, without the class token; the ResNet's feature map). Each
    /// value is that token's share of all the attention (instruction, flow and proprioception
    /// tokens take the rest).
    ///
    /// # Shapes
    /// - returns `[batch, cameras, grid_h, grid_w]`.
    pub fn camera_attention(&self, obs: &Observation, ins: &Instruction) -> Tensor<4> {
        let [b, c, _, h, w] = obs.images.dims();
        let (memory, memory_pos, pad) = self.memory(obs, ins, None);
        let mut last = None;
        let queries = self.query_embed.val();
        decode_queries(&self.decoder, queries, memory, memory_pos, pad, |_, weights| {
            last = Some(weights);
        });
        let weights = last.expect("at least one decoder layer"); // [b, heads, q, tokens]
        let tokens = weights.dims()[3];
        let per_token = weights.mean_dim(1).mean_dim(2).reshape([b, tokens]);
        let ((gh, gw), skip) = match (&self.resnet, &self.encoder) {
            (Some(_), _) => (crate::resnet::feature_size(h, w), 0),
            (None, Some(vit)) => ((h / vit.patch_size, w / vit.patch_size), 1),
            (None, None) => unreachable!("VirtConfig::init builds one of them"),
        };
        let n = skip + gh * gw;
        per_token
            .narrow(1, 0, c * n)
            .reshape([b, c, n])
            .narrow(2, skip, gh * gw)
            .reshape([b, c, gh, gw])
    }

    /// The training keep-mask for a batch (τ of the pixels hidden), if masking is on.
    pub fn training_mask(&self, obs: &Observation) -> Option<Tensor<4>> {
        let [b, c, _, h, w] = obs.images.dims();
        let s = &self.shapes;
        pixel_keep_mask(
            mask_kind(s.pixel_mask),
            s.pixel_mask_ratio,
            s.grid_mask_cell,
            b * c,
            h,
            w,
            &obs.images.device(),
        )
    }

    /// Stage logits for choosing the next crop online, `[batch, stages]`.
    pub fn predict_stage(&self, obs: &Observation, ins: &Instruction) -> Option<Tensor<2>> {
        self.forward(obs, ins, None).stage_logits
    }
}

impl Policy for Virt {
    fn loss(&self, batch: &Batch) -> LossOutput {
        let out = self.forward(
            &batch.observation,
            &batch.instruction,
            self.training_mask(&batch.observation),
        );
        let valid = batch.action_valid.clone();
        let mut total: Option<Tensor<1>> = None;
        for (a, ls) in out.actions.iter().zip(&out.log_sigma) {
            let l = if self.shapes.use_uncertainty {
                laplace_nll(a.clone(), ls.clone(), batch.actions.clone(), valid.clone())
            } else {
                masked_l1(a.clone(), batch.actions.clone(), valid.clone())
            };
            total = Some(match total {
                Some(t) => t + l,
                None => l,
            });
        }
        let last = out.actions.last().expect("at least one decoder layer").clone();
        let l1 = masked_l1(last, batch.actions.clone(), valid).detach();
        let mut total = total.expect("at least one decoder layer");
        let mut parts = vec![("l1", l1)];
        if let (Some(logits), Some(stage)) = (out.stage_logits, &batch.stage) {
            let ce =
                CrossEntropyLossConfig::new().init(&logits.device()).forward(logits, stage.clone());
            total = total + ce.clone() * self.shapes.stage_weight;
            parts.push(("stage", ce.detach()));
        }
        parts.push(("total", total.clone().detach()));
        LossOutput { total, parts }
    }

    fn predict_chunk(&self, observation: &Observation, instruction: &Instruction) -> Tensor<3> {
        self.forward(observation, instruction, None)
            .actions
            .pop()
            .expect("at least one decoder layer")
    }

    fn predict(&self, observation: &Observation, instruction: &Instruction) -> Prediction {
        let mut out = self.forward(observation, instruction, None);
        let log_sigma = out.log_sigma.pop().expect("at least one decoder layer");
        Prediction {
            actions: out.actions.pop().expect("at least one decoder layer"),
            sigma: self.shapes.use_uncertainty.then(|| log_sigma.exp()),
            stage_logits: out.stage_logits,
        }
    }

    fn predict_sigma(
        &self,
        observation: &Observation,
        instruction: &Instruction,
    ) -> Option<Tensor<2>> {
        self.shapes.use_uncertainty.then(|| {
            self.forward(observation, instruction, None).log_sigma.pop().expect("layer").exp()
        })
    }
}
