//! Diffusion Policy (Chi et al., RSS 2023), CNN variant, as a VIP baseline.
//!
//! Observation features: a GroupNorm ResNet18 + spatial softmax (32 keypoints) shared by the
//! cameras and the instruction image, the box, mean-pooled flow tokens and the proprio
//! history, concatenated into the global condition of a FiLM 1-D U-Net
//! ([`crate::unet1d`]). Training: DDPM with 100 steps (squared-cosine schedule), ε
//! prediction, MSE on valid steps. Inference: DDIM with 10 steps (η = 0). An exponential
//! moving average of the weights (Diffusion Policy's power schedule) is updated after every
//! optimiser step ([`Policy::after_step`]) and is what [`Policy::predict_chunk`] uses.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::Distribution;

use crate::loss::masked_mse;
use crate::policy::{Batch, Instruction, LossOutput, Observation, Policy, PolicyIo};
use crate::resnet::{NormKind, ResNet, ResNetConfig, SpatialSoftmax};
use crate::tokens::{baseline_features, FlowEncoder, FlowEncoderConfig};
use crate::unet1d::{Unet1d, Unet1dConfig};

/// Diffusion Policy configuration.
#[derive(Config, Debug, PartialEq)]
pub struct DiffusionConfig {
    /// Inputs and outputs.
    #[config(default = "PolicyIo::new()")]
    pub io: PolicyIo,
    /// Image backbone (GroupNorm).
    #[config(default = "ResNetConfig::new().with_norm(NormKind::Group)")]
    pub backbone: ResNetConfig,
    /// Spatial-softmax keypoints per image.
    #[config(default = 32)]
    pub keypoints: usize,
    /// U-Net channels per resolution.
    #[config(default = "vec![256, 512, 1024]")]
    pub down_dims: Vec<usize>,
    /// Diffusion-step embedding width.
    #[config(default = 128)]
    pub step_embed_dim: usize,
    /// Width of the box and flow features.
    #[config(default = 64)]
    pub cond_dim: usize,
    /// DDPM training steps.
    #[config(default = 100)]
    pub train_steps: usize,
    /// DDIM inference steps.
    #[config(default = 10)]
    pub inference_steps: usize,
    /// Clip the predicted clean sample to ±this in DDIM (0: no clipping; actions here are
    /// z-scored, not scaled to [-1, 1] as in the original).
    #[config(default = 0.0)]
    pub clip_sample: f64,
    /// EMA power (decay = 1 − (1 + step)^−power, capped).
    #[config(default = 0.75)]
    pub ema_power: f64,
    /// EMA decay cap.
    #[config(default = 0.9999)]
    pub ema_max_decay: f64,
}

impl DiffusionConfig {
    /// CPU-sized variant for tests.
    pub fn tiny() -> Self {
        Self::new()
            .with_io(PolicyIo::tiny())
            .with_backbone(ResNetConfig::tiny(NormKind::Group))
            .with_keypoints(8)
            .with_down_dims(vec![64, 128])
            .with_step_embed_dim(16)
            .with_cond_dim(16)
    }

    fn unet(&self) -> Unet1dConfig {
        let global = (self.io.cameras + 1) * 2 * self.keypoints
            + 2 * self.cond_dim
            + self.io.history * self.io.proprio_dim;
        Unet1dConfig::new(self.io.action_dim, global)
            .with_down_dims(self.down_dims.clone())
            .with_step_embed_dim(self.step_embed_dim)
    }

    /// Checks the configuration.
    pub fn validate(&self) -> crate::Result<()> {
        use crate::limits::{at_least, count, real, MAX_DIFFUSION_STEPS, MAX_WIDTH};
        self.io.validate_at("model.io")?;
        self.backbone.validate_at("model.backbone")?;
        count("model.keypoints", self.keypoints, 1..=MAX_WIDTH)?;
        // Each resolution halves the sequence: more than 8 would need chunks of 128+ steps.
        count("model.down_dims (length)", self.down_dims.len(), 1..=8)?;
        let groups = Unet1dConfig::new(1, 1).n_groups;
        for (i, &d) in self.down_dims.iter().enumerate() {
            let field = format!("model.down_dims[{i}]");
            count(&field, d, 1..=MAX_WIDTH)?;
            if d % groups != 0 {
                return Err(crate::NnError::Config(format!(
                    "{field} = {d}: must be a multiple of {groups} (the U-Net's GroupNorm groups)"
                )));
            }
        }
        if self.step_embed_dim < 2 || self.step_embed_dim % 2 != 0 {
            return Err(crate::NnError::Config(format!(
                "model.step_embed_dim = {}: must be even, in 2..={MAX_WIDTH} (sine and cosine halves)",
                self.step_embed_dim
            )));
        }
        count("model.step_embed_dim", self.step_embed_dim, 2..=MAX_WIDTH)?;
        count("model.cond_dim", self.cond_dim, 1..=MAX_WIDTH)?;
        let m = self.unet().length_multiple();
        if self.io.chunk % m != 0 {
            return Err(crate::NnError::Config(format!(
                "model.io.chunk = {}: must be a multiple of {m} (2^(resolutions - 1))",
                self.io.chunk
            )));
        }
        count("model.train_steps", self.train_steps, 1..=MAX_DIFFUSION_STEPS)?;
        count("model.inference_steps", self.inference_steps, 1..=self.train_steps)?;
        at_least("model.clip_sample", self.clip_sample, 0.0)?;
        at_least("model.ema_power", self.ema_power, 0.0)?;
        real("model.ema_max_decay", self.ema_max_decay, 0.0, 1.0, false)?;
        Ok(())
    }

    fn init_net(&self, device: &Device) -> DiffusionNet {
        DiffusionNet {
            backbone: self.backbone.init(device),
            keypoints: SpatialSoftmax::new(self.backbone.out_channels(), self.keypoints, device),
            box_embed: LinearConfig::new(4, self.cond_dim).init(device),
            flow_encoder: FlowEncoderConfig::new(self.io.flow_frames, self.cond_dim).init(device),
            unet: self.unet().init(device),
            cond_dim: self.cond_dim,
        }
    }

    /// Parameter prefixes fine-tuning takes from a pre-trained Diffusion Policy: the backbone
    /// and U-Net of the trained weights and of their EMA; the keypoint, box and flow encoders
    /// start fresh.
    pub fn pretrained_prefixes(&self) -> &'static [&'static str] {
        &["net.backbone.", "net.unet.", "ema.backbone.", "ema.unet."]
    }

    /// Parameter prefixes of the output heads: the U-Net's last 1x1 convolution (to the action width), of the weights and of their EMA. `Transfer::AllButHeads` loads everything
    /// else.
    pub fn head_prefixes(&self) -> &'static [&'static str] {
        &["net.unet.final_conv.", "ema.unet.final_conv."]
    }

    /// Builds the policy; the EMA copy starts equal to the model.
    pub fn init(&self, device: &Device) -> Diffusion {
        self.init_unloaded(device).with_ema_from_net()
    }

    /// Builds the policy with its weights not yet allocated (burn initialises parameters
    /// lazily), for a checkpoint to fill: unlike [`DiffusionConfig::init`], the EMA is not
    /// copied from the model, which would allocate both.
    pub fn init_unloaded(&self, device: &Device) -> Diffusion {
        let net = self.init_net(device);
        // A second init gives the EMA its own parameter ids, so the optimiser never sees it.
        let ema = self.init_net(device).no_grad();
        let alphas_cumprod = squared_cosine_alphas_cumprod(self.train_steps);
        Diffusion {
            net,
            ema,
            alphas_cumprod,
            inference_steps: self.inference_steps,
            clip_sample: self.clip_sample,
            ema_power: self.ema_power,
            ema_max_decay: self.ema_max_decay,
            ema_updates: 0,
            chunk: self.io.chunk,
            action_dim: self.io.action_dim,
        }
    }
}

/// ᾱ_t of the `squaredcos_cap_v2` schedule (betas capped at 0.999).
pub fn squared_cosine_alphas_cumprod(steps: usize) -> Vec<f64> {
    let f =
        |t: f64| ((t / steps as f64 + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
    let mut acc = 1.0;
    (0..steps)
        .map(|i| {
            let beta = (1.0 - f(i as f64 + 1.0) / f(i as f64)).min(0.999);
            acc *= 1.0 - beta;
            acc
        })
        .collect()
}

/// The trainable network: observation encoder + U-Net.
#[derive(Module, Debug)]
pub struct DiffusionNet {
    /// ResNet18 with GroupNorm.
    pub backbone: ResNet,
    /// Spatial softmax on the feature maps.
    pub keypoints: SpatialSoftmax,
    /// Box features.
    pub box_embed: Linear,
    /// Flow tokens (mean-pooled).
    pub flow_encoder: FlowEncoder,
    /// Noise predictor.
    pub unet: Unet1d,
    /// Box/flow feature width.
    pub cond_dim: usize,
}

impl DiffusionNet {
    /// Global condition of the U-Net.
    ///
    /// # Shapes
    /// - returns `[batch, (cameras + 1) * 2 * keypoints + 2 * cond_dim + history * proprio_dim]`.
    pub fn condition(&self, obs: &Observation, ins: &Instruction) -> Tensor<2> {
        baseline_features(
            obs,
            ins,
            |images| self.keypoints.forward(self.backbone.forward(images)),
            &self.box_embed,
            &self.flow_encoder,
            self.cond_dim,
        )
    }
}

/// Diffusion Policy with its EMA.
#[derive(Module, Debug)]
pub struct Diffusion {
    /// Trained weights.
    pub net: DiffusionNet,
    /// Exponential moving average of `net` (used for inference).
    pub ema: DiffusionNet,
    /// ᾱ_t for t = 0..train_steps.
    pub alphas_cumprod: Vec<f64>,
    /// DDIM steps.
    pub inference_steps: usize,
    /// DDIM clip range (0 = off).
    pub clip_sample: f64,
    /// EMA power.
    pub ema_power: f64,
    /// EMA decay cap.
    pub ema_max_decay: f64,
    /// How many EMA updates have happened.
    pub ema_updates: usize,
    /// Chunk length.
    pub chunk: usize,
    /// Action width.
    pub action_dim: usize,
}

struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.val().detach().flatten(0, D - 1));
    }
}

struct Blend {
    source: std::vec::IntoIter<Tensor<1>>,
    decay: f64,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let new = self.source.next().expect("EMA and model have the same parameters");
        let decay = self.decay;
        param.map(|old| {
            let shape = old.shape();
            (old.detach() * decay + new.reshape(shape) * (1.0 - decay)).detach()
        })
    }
}

/// `ema ← decay · ema + (1 − decay) · model`, parameter by parameter.
pub fn ema_update(ema: DiffusionNet, model: &DiffusionNet, decay: f64) -> DiffusionNet {
    let mut collect = Collect(Vec::new());
    model.visit(&mut collect);
    ema.map(&mut Blend { source: collect.0.into_iter(), decay })
}

impl Diffusion {
    /// The policy with its EMA set equal to its weights (what a fresh policy starts with).
    pub fn with_ema_from_net(self) -> Self {
        let ema = ema_update(self.ema, &self.net, 0.0).no_grad();
        Self { ema, ..self }
    }

    /// Diffusion Policy's EMA decay after `updates` optimiser steps.
    pub fn ema_decay(&self, updates: usize) -> f64 {
        let step = updates.saturating_sub(1) as f64;
        if step <= 0.0 {
            return 0.0;
        }
        (1.0 - (1.0 + step).powf(-self.ema_power)).clamp(0.0, self.ema_max_decay)
    }

    /// Initial DDIM noise x_T for a batch, `[batch, chunk, action_dim]`.
    pub fn initial_noise(&self, batch: usize, device: &Device) -> Tensor<3> {
        Tensor::<3>::random(
            [batch, self.chunk, self.action_dim],
            Distribution::Normal(0.0, 1.0),
            device,
        )
    }

    /// What [`Policy::predict_chunk`] does, from a given x_T: DDIM with the EMA weights.
    pub fn predict_with_noise(
        &self,
        obs: &Observation,
        ins: &Instruction,
        noise: Tensor<3>,
    ) -> Tensor<3> {
        self.sample(&self.ema, obs, ins, noise)
    }

    /// DDIM sampling (η = 0) of an action chunk with the given network from x_T = `noise`.
    ///
    /// # Shapes
    /// - `noise`: `[batch, chunk, action_dim]`; returns the same shape
    pub fn sample(
        &self,
        net: &DiffusionNet,
        obs: &Observation,
        ins: &Instruction,
        noise: Tensor<3>,
    ) -> Tensor<3> {
        let b = obs.images.dims()[0];
        let cond = net.condition(obs, ins);
        let mut x = noise;
        let n = self.alphas_cumprod.len();
        let ratio = n / self.inference_steps;
        for i in (0..self.inference_steps).rev() {
            let t = i * ratio;
            let a_t = self.alphas_cumprod[t];
            let a_prev = if t >= ratio { self.alphas_cumprod[t - ratio] } else { 1.0 };
            let eps = net.unet.forward(x.clone(), &vec![t as f32; b], cond.clone());
            let mut x0 = (x - eps.clone() * (1.0 - a_t).sqrt()) / a_t.sqrt();
            if self.clip_sample > 0.0 {
                x0 = x0.clamp(-self.clip_sample, self.clip_sample);
            }
            x = x0 * a_prev.sqrt() + eps * (1.0 - a_prev).sqrt();
        }
        x
    }
}

impl Policy for Diffusion {
    fn loss(&self, batch: &Batch) -> LossOutput {
        let [b, t, a] = batch.actions.dims();
        let device = batch.actions.device();
        let n = self.alphas_cumprod.len();
        let steps: Vec<usize> =
            Tensor::<1>::random([b], Distribution::Uniform(0.0, n as f64), &device)
                .into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .unwrap_or_default()
                .into_iter()
                .map(|s| (s as usize).min(n - 1))
                .collect();
        let coef = |f: fn(f64) -> f64| {
            let v: Vec<f32> = steps.iter().map(|&s| f(self.alphas_cumprod[s]) as f32).collect();
            Tensor::<3>::from_data(TensorData::new(v, [b, 1, 1]), &device)
                .cast(batch.actions.dtype())
        };
        let noise = Tensor::<3>::random([b, t, a], Distribution::Normal(0.0, 1.0), &device);
        let noisy =
            batch.actions.clone() * coef(|x| x.sqrt()) + noise.clone() * coef(|x| (1.0 - x).sqrt());
        let cond = self.net.condition(&batch.observation, &batch.instruction);
        let steps_f: Vec<f32> = steps.iter().map(|&s| s as f32).collect();
        let pred = self.net.unet.forward(noisy, &steps_f, cond);
        let mse = masked_mse(pred, noise, batch.action_valid.clone());
        LossOutput { total: mse.clone(), parts: vec![("mse", mse.detach())] }
    }

    fn predict_chunk(&self, observation: &Observation, instruction: &Instruction) -> Tensor<3> {
        let noise = self.initial_noise(observation.images.dims()[0], &observation.images.device());
        self.predict_with_noise(observation, instruction, noise)
    }

    fn after_step(mut self) -> Self {
        self.ema_updates += 1;
        let decay = self.ema_decay(self.ema_updates);
        self.ema = ema_update(self.ema, &self.net, decay);
        self
    }
}
