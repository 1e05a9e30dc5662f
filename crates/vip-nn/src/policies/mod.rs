//! VIRT and the baselines, and [`AnyPolicy`], which lets a trainer hold any of them.

pub mod act;
pub mod convmlp;
pub mod diffusion;
pub mod virt;

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};
use crate::policy::{Batch, Instruction, LossOutput, Observation, Policy, PolicyIo, Prediction};

pub use act::{Act, ActConfig};
pub use convmlp::{ConvMlp, ConvMlpConfig};
pub use diffusion::{Diffusion, DiffusionConfig};
pub use virt::{Virt, VirtConfig};

/// A policy configuration as it appears in a preset TOML (`kind = "virt"` + `[model]`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", content = "model", rename_all = "lowercase")]
pub enum PolicyConfig {
    /// VIRT.
    Virt(VirtConfig),
    /// ACT baseline.
    Act(ActConfig),
    /// Diffusion Policy baseline.
    Diffusion(DiffusionConfig),
    /// ConvMLP baseline.
    Convmlp(ConvMlpConfig),
}

/// Names of the presets shipped under `configs/` (`configs/<name>.toml`).
pub const PRESETS: &[&str] = &[
    "virt-tiny",
    "virt-small",
    "virt-s14",
    "act",
    "act-tiny",
    "diffusion",
    "diffusion-tiny",
    "convmlp",
    "convmlp-tiny",
];

/// The paper-size preset of each policy kind, `(kind, preset)`: what `--policy KIND` trains
/// and what the `paper` size of an experiment uses unless its spec names another.
pub const PAPER_PRESETS: &[(&str, &str)] =
    &[("virt", "virt-s14"), ("act", "act"), ("diffusion", "diffusion"), ("convmlp", "convmlp")];

/// The paper-size preset of a policy kind (`virt` → `virt-s14`); `None` for an unknown kind.
pub fn paper_preset(kind: &str) -> Option<&'static str> {
    PAPER_PRESETS.iter().find(|(k, _)| *k == kind).map(|(_, name)| *name)
}

/// The preset of that name as built in code (the TOML files under `configs/` are these,
/// serialised; a test keeps them equal).
pub fn preset(name: &str) -> Option<PolicyConfig> {
    Some(match name {
        "virt-tiny" => PolicyConfig::Virt(VirtConfig::tiny()),
        "virt-small" => PolicyConfig::Virt(VirtConfig::small()),
        "virt-s14" => PolicyConfig::Virt(VirtConfig::paper()),
        "act" => PolicyConfig::Act(ActConfig::new()),
        "act-tiny" => PolicyConfig::Act(ActConfig::tiny()),
        "diffusion" => PolicyConfig::Diffusion(DiffusionConfig::new()),
        "diffusion-tiny" => PolicyConfig::Diffusion(DiffusionConfig::tiny()),
        "convmlp" => PolicyConfig::Convmlp(ConvMlpConfig::new()),
        "convmlp-tiny" => PolicyConfig::Convmlp(ConvMlpConfig::tiny()),
        _ => return None,
    })
}

/// Runs `$body` with `$x` bound to the inner value of `$value`, whatever its policy kind:
/// `$kind` is [`PolicyConfig`] or [`AnyPolicy`], which have a variant for each kind.
macro_rules! each_kind {
    ($kind:ident, $value:expr, $x:ident => $body:expr) => {
        match $value {
            $kind::Virt($x) => $body,
            $kind::Act($x) => $body,
            $kind::Diffusion($x) => $body,
            $kind::Convmlp($x) => $body,
        }
    };
}

impl PolicyConfig {
    /// Parses a preset TOML and [validates](Self::validate) it.
    pub fn from_toml(text: &str) -> Result<Self> {
        let config: Self =
            toml::from_str(text).map_err(|e| NnError::Config(crate::limits::toml_error(&e)))?;
        config.validate()?;
        Ok(config)
    }

    /// Reads a preset TOML file and [validates](Self::validate) it (errors name the file).
    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| NnError::io(path, e))?;
        Self::from_toml(&text).map_err(|e| match e {
            NnError::Config(m) => NnError::Config(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    /// The preset as TOML text.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("configs serialise")
    }

    /// Name of the policy kind (`virt`, `act`, `diffusion`, `convmlp`).
    pub fn kind(&self) -> &'static str {
        match self {
            PolicyConfig::Virt(_) => "virt",
            PolicyConfig::Act(_) => "act",
            PolicyConfig::Diffusion(_) => "diffusion",
            PolicyConfig::Convmlp(_) => "convmlp",
        }
    }

    /// Inputs and outputs of the policy.
    pub fn io(&self) -> &PolicyIo {
        each_kind!(PolicyConfig, self, c => &c.io)
    }

    /// Mutable access to the inputs and outputs (e.g. to change cameras or image size).
    pub fn io_mut(&mut self) -> &mut PolicyIo {
        each_kind!(PolicyConfig, self, c => &mut c.io)
    }

    /// Checks the configuration: every field in range ([`crate::limits`]), one error naming
    /// the field. Everything that builds a policy calls it first.
    pub fn validate(&self) -> Result<()> {
        each_kind!(PolicyConfig, self, c => c.validate())
    }

    /// Number of sub-task stages the policy predicts (0: no stage head).
    pub fn stages(&self) -> usize {
        match self {
            PolicyConfig::Virt(c) => c.stages,
            _ => 0,
        }
    }

    /// Width of the sentence embeddings the policy takes as its instruction (0: it is
    /// vision-instructed). Only VIRT can be text-instructed.
    pub fn text_dim(&self) -> usize {
        match self {
            PolicyConfig::Virt(c) => c.text_dim.unwrap_or(0),
            _ => 0,
        }
    }

    /// The same policy taking `dim`-value sentence embeddings as its instruction (0: images);
    /// an error for a policy that cannot (the baselines).
    pub fn with_text_dim(mut self, dim: usize) -> Result<Self> {
        match &mut self {
            PolicyConfig::Virt(c) => c.text_dim = (dim > 0).then_some(dim),
            other if dim > 0 => {
                return Err(NnError::Config(format!(
                    "text instructions are for VIRT (the paper's Table 2); `{}` takes images",
                    other.kind()
                )))
            }
            _ => {}
        }
        Ok(self)
    }

    /// Parameter-name prefixes fine-tuning takes from a pre-trained checkpoint of this policy
    /// (its encoder and decoder, docs/architecture.md, *Models*); the rest starts fresh.
    pub fn pretrained_prefixes(&self) -> &'static [&'static str] {
        each_kind!(PolicyConfig, self, c => c.pretrained_prefixes())
    }

    /// What fine-tuning loads from a pre-trained checkpoint under `transfer`: the parameter
    /// prefixes to load, and the prefixes among them that start fresh all the same.
    pub fn transfer_prefixes(
        &self,
        transfer: Transfer,
    ) -> (&'static [&'static str], &'static [&'static str]) {
        match transfer {
            Transfer::EncoderDecoder => (self.pretrained_prefixes(), &[]),
            Transfer::AllButHeads => {
                (&[""], each_kind!(PolicyConfig, self, c => c.head_prefixes()))
            }
        }
    }

    /// Builds the policy with fresh weights.
    pub fn init(&self, device: &Device) -> Result<AnyPolicy> {
        Ok(match self.init_unloaded(device)? {
            AnyPolicy::Diffusion(p) => AnyPolicy::Diffusion(p.with_ema_from_net()),
            p => p,
        })
    }

    /// Validates the config and builds the policy with its weights not yet allocated (burn
    /// initialises parameters lazily): what a checkpoint's tensors are checked against and
    /// then fill. Refuses a model of more than [`crate::limits::MAX_PARAMETERS`].
    pub fn init_unloaded(&self, device: &Device) -> Result<AnyPolicy> {
        self.validate()?;
        let policy = match self {
            PolicyConfig::Virt(c) => AnyPolicy::Virt(c.init(device)),
            PolicyConfig::Act(c) => AnyPolicy::Act(c.init(device)),
            PolicyConfig::Diffusion(c) => AnyPolicy::Diffusion(c.init_unloaded(device)),
            PolicyConfig::Convmlp(c) => AnyPolicy::Convmlp(c.init(device)),
        };
        crate::limits::check_parameters(&crate::import::module_tensor_shapes(&policy))?;
        Ok(policy)
    }
}

/// What fine-tuning takes from a pre-trained checkpoint (`vip finetune --transfer`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Transfer {
    /// The policy's own choice, as the authors' code does ([`PolicyConfig::pretrained_prefixes`]:
    /// VIRT's encoder, input projection and decoder); the rest starts fresh.
    #[default]
    EncoderDecoder,
    /// Everything but the output heads ([`PolicyConfig::transfer_prefixes`]).
    AllButHeads,
}

/// Any policy of this crate behind the [`Policy`] interface.
// A few policies live at a time, each holding its weights elsewhere: the size gap between
// variants is a few KiB of shapes and handles, not worth a Box in every match.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum AnyPolicy {
    /// VIRT.
    Virt(Virt),
    /// ACT baseline.
    Act(Act),
    /// Diffusion Policy baseline.
    Diffusion(Diffusion),
    /// ConvMLP baseline.
    Convmlp(ConvMlp),
}

impl AnyPolicy {
    /// Loads a ViT checkpoint (the DINOv2 layouts [`crate::import`] reads, position embeddings
    /// resized to the encoder's grid) into the policy's image encoder, and returns the file's
    /// layout. Only VIRT has a ViT; the baselines' ResNets are refused with one line.
    pub fn load_encoder(
        self,
        path: &std::path::Path,
        format: Option<crate::import::VitFormat>,
    ) -> Result<(Self, crate::import::VitFormat)> {
        match self {
            AnyPolicy::Virt(mut v) => {
                let Some(vit) = v.encoder.take() else {
                    return Err(NnError::Config(
                        "encoder weights are ViT weights: this VIRT encodes with a ResNet18 (model.resnet)"
                            .into(),
                    ));
                };
                let (encoder, format) = crate::import::load_vit(vit, path, format)?;
                v.encoder = Some(encoder);
                Ok((AnyPolicy::Virt(v), format))
            }
            _ => Err(NnError::Config(
                "encoder weights are ViT weights: this policy has a ResNet backbone (only virt loads them)"
                    .into(),
            )),
        }
    }
}

impl Policy for AnyPolicy {
    fn loss(&self, batch: &Batch) -> LossOutput {
        each_kind!(AnyPolicy, self, p => p.loss(batch))
    }

    fn predict_chunk(&self, observation: &Observation, instruction: &Instruction) -> Tensor<3> {
        each_kind!(AnyPolicy, self, p => p.predict_chunk(observation, instruction))
    }

    fn predict(&self, observation: &Observation, instruction: &Instruction) -> Prediction {
        each_kind!(AnyPolicy, self, p => p.predict(observation, instruction))
    }

    fn predict_sigma(
        &self,
        observation: &Observation,
        instruction: &Instruction,
    ) -> Option<Tensor<2>> {
        each_kind!(AnyPolicy, self, p => p.predict_sigma(observation, instruction))
    }

    fn after_step(self) -> Self {
        match self {
            AnyPolicy::Virt(p) => AnyPolicy::Virt(p.after_step()),
            AnyPolicy::Act(p) => AnyPolicy::Act(p.after_step()),
            AnyPolicy::Diffusion(p) => AnyPolicy::Diffusion(p.after_step()),
            AnyPolicy::Convmlp(p) => AnyPolicy::Convmlp(p.after_step()),
        }
    }
}
