//! Policy checkpoints: one safetensors file holding the weights under PyTorch-style names
//! (`encoder.blocks.0.attn.qkv.weight`, Linear weights `[out, in]`) and, in its string
//! metadata, the JSON policy config (`vip.config`) and normalisation statistics
//! (`vip.norm_stats`), and optionally what the policy was trained on (`vip.data_spec`: cameras,
//! state features, instruction). Written atomically (temp file, fsync, rename).

use std::collections::HashMap;
use std::path::Path;

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};
use crate::import::{
    apply_tensors, check_tensor_shapes, module_tensor_shapes, module_tensors,
    read_safetensors_bytes, read_weight_file, safetensors_shapes, write_safetensors,
};
use crate::policies::{AnyPolicy, PolicyConfig};
use crate::policy::PolicyIo;

/// Metadata key of the format marker.
pub const FORMAT_KEY: &str = "vip.format";
/// Value of the format marker.
pub const FORMAT: &str = "vip-nn-policy/1";
/// Metadata key of the JSON policy config.
pub const CONFIG_KEY: &str = "vip.config";
/// Metadata key of the JSON normalisation statistics.
pub const STATS_KEY: &str = "vip.norm_stats";

/// Metadata key of the JSON [`DataSpec`].
pub const SPEC_KEY: &str = "vip.data_spec";

/// How the instruction image of a policy is made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum InstructionMode {
    /// Crop of the target object in the current frame (fine-tuning and inference).
    #[default]
    Crop,
    /// The ground-truth future frame t+K (pre-training; at inference a world model's
    /// prediction of it, or the true one as an oracle).
    Future,
    /// No instruction (a blank image with a zero box).
    None,
    /// The task's sentence (per stage: the task string split at ", then "), as an
    /// all-MiniLM-L6-v2 embedding ([`crate::text`]); VIRT only (the paper's Table 2 "Text").
    Text,
}

impl std::str::FromStr for InstructionMode {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        <Self as clap::ValueEnum>::from_str(s, false)
            .map_err(|_| format!("unknown instruction mode `{s}` (crop, future, none or text)"))
    }
}

impl std::fmt::Display for InstructionMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Crop => "crop",
            Self::Future => "future",
            Self::None => "none",
            Self::Text => "text",
        })
    }
}

/// What a policy was trained on, so evaluators and servers can feed it the same way.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataSpec {
    /// Camera features in the order of the policy's camera axis
    /// (e.g. `observation.images.front`).
    pub cameras: Vec<String>,
    /// Proprioception features, concatenated in this order.
    pub state_keys: Vec<String>,
    /// Action feature.
    pub action_key: String,
    /// Control rate of the training data (frames per second).
    pub fps: f64,
    /// Simulator task of the training data (`move_box`, …), if it came from the simulator.
    pub task: Option<String>,
    /// Instruction the policy was trained with.
    pub instruction: InstructionMode,
    /// Index (into `cameras`) of the camera the instruction crop is taken from.
    pub crop_camera: usize,
    /// Crop box = target box scaled by this factor about its centre, then clamped.
    pub crop_expand: f32,
    /// Frames between the current and the future instruction frame (K).
    pub future_offset: usize,
    /// Size (width, height) of the camera images the policy was trained from, before they were
    /// resized to the policy input (crops are taken at this size). Evaluators render at it.
    #[serde(default)]
    pub source_size: Option<(usize, usize)>,
    /// Offset of the end-effector position (x, y, z) within one proprioception step, when the
    /// first three action values are relative to it (`action − ee_position(t)`); `None` for
    /// absolute actions.
    #[serde(default)]
    pub relative_position_offset: Option<usize>,
    /// sha256 of the sentence encoder's weights a text-instructed policy was trained with
    /// ([`crate::text::SentenceEncoder::sha256`]); runners refuse another.
    #[serde(default)]
    pub text_encoder: Option<String>,
}

impl DataSpec {
    /// A crop-instructed policy over these cameras at `fps`, seeing `observation.state` and
    /// acting on `action`, as `vip collect` lays datasets out: crops of the first camera
    /// expanded by [`crate::preprocess::DEFAULT_CROP_EXPAND`], the future frame 30 frames on, no
    /// task, source size or relative actions recorded.
    pub fn crop(cameras: Vec<String>, fps: f64) -> Self {
        Self {
            cameras,
            state_keys: vec!["observation.state".into()],
            action_key: "action".into(),
            fps,
            task: None,
            instruction: InstructionMode::Crop,
            crop_camera: 0,
            crop_expand: crate::preprocess::DEFAULT_CROP_EXPAND,
            future_offset: 30,
            source_size: None,
            relative_position_offset: None,
            text_encoder: None,
        }
    }

    /// Checks the spec fits a policy of these shapes (`vip.data_spec` of a checkpoint):
    /// one camera per policy camera, the crop camera among them, finite numbers.
    pub fn validate(&self, io: &PolicyIo) -> Result<()> {
        let bad = |m: String| Err(NnError::Config(format!("`{SPEC_KEY}`: {m}")));
        if self.cameras.len() != io.cameras {
            return bad(format!(
                "cameras lists {} cameras; the policy takes {}",
                self.cameras.len(),
                io.cameras
            ));
        }
        if self.crop_camera >= self.cameras.len() {
            return bad(format!(
                "crop_camera = {}: must be in 0..{} (an index into cameras)",
                self.crop_camera,
                self.cameras.len()
            ));
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return bad(format!("fps = {}: must be a finite number > 0", self.fps));
        }
        if !(self.crop_expand.is_finite() && (1.0..=100.0).contains(&self.crop_expand)) {
            return bad(format!(
                "crop_expand = {}: must be a finite number in [1, 100]",
                self.crop_expand
            ));
        }
        if let Some((w, h)) = self.source_size {
            let side = 1..=crate::limits::MAX_IMAGE_SIDE * 4;
            if !side.contains(&w) || !side.contains(&h) {
                return bad(format!(
                    "source_size = {w}x{h}: each side must be in 1..={}",
                    side.end()
                ));
            }
        }
        if let Some(offset) = self.relative_position_offset {
            if offset.checked_add(3).is_none_or(|end| end > io.proprio_dim) {
                return bad(format!(
                    "relative_position_offset = {offset}: the 3 position values must lie in \
                     the {} proprioception values",
                    io.proprio_dim
                ));
            }
        }
        Ok(())
    }
}

/// Per-dimension mean and std used to normalise actions and proprioception.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct NormStats {
    /// Mean of each action dimension.
    pub action_mean: Vec<f32>,
    /// Std of each action dimension.
    pub action_std: Vec<f32>,
    /// Mean of each proprioception dimension.
    pub proprio_mean: Vec<f32>,
    /// Std of each proprioception dimension.
    pub proprio_std: Vec<f32>,
}

impl NormStats {
    /// Checks the statistics fit a policy of these shapes (`vip.norm_stats` of a checkpoint):
    /// one mean and one std per action and proprioception value, finite, stds > 0.
    pub fn validate(&self, io: &PolicyIo) -> Result<()> {
        for (name, values, dim, std) in [
            ("action_mean", &self.action_mean, io.action_dim, false),
            ("action_std", &self.action_std, io.action_dim, true),
            ("proprio_mean", &self.proprio_mean, io.proprio_dim, false),
            ("proprio_std", &self.proprio_std, io.proprio_dim, true),
        ] {
            if values.len() != dim {
                return Err(NnError::Config(format!(
                    "`{STATS_KEY}`: {name} has {} values; the policy needs {dim}",
                    values.len()
                )));
            }
            if let Some((i, v)) =
                values.iter().enumerate().find(|(_, v)| !v.is_finite() || (std && **v <= 0.0))
            {
                let allowed = if std { "a finite number > 0" } else { "a finite number" };
                return Err(NnError::Config(format!(
                    "`{STATS_KEY}`: {name}[{i}] = {v}: must be {allowed}"
                )));
            }
        }
        Ok(())
    }

    /// Identity statistics (mean 0, std 1).
    pub fn identity(action_dim: usize, proprio_dim: usize) -> Self {
        Self {
            action_mean: vec![0.0; action_dim],
            action_std: vec![1.0; action_dim],
            proprio_mean: vec![0.0; proprio_dim],
            proprio_std: vec![1.0; proprio_dim],
        }
    }

    /// Normalises proprioception in place: `(x - mean) / std` per dimension, for a history of
    /// any length (`values.len()` a multiple of the proprio dimension).
    pub fn normalize_proprio(&self, values: &mut [f32]) -> Result<()> {
        let d = self.proprio_mean.len();
        if d == 0 || values.len() % d != 0 || self.proprio_std.len() != d {
            return Err(NnError::Shape(format!(
                "proprioception of {} values is not a multiple of {d}",
                values.len()
            )));
        }
        for step in values.chunks_mut(d) {
            for (i, v) in step.iter_mut().enumerate() {
                *v = (*v - self.proprio_mean[i]) / self.proprio_std[i];
            }
        }
        Ok(())
    }

    /// Turns normalised actions back into robot units.
    ///
    /// # Shapes
    /// - `actions`: `[batch, chunk, action_dim]` → same.
    pub fn denormalize_actions(&self, actions: Tensor<3>) -> Tensor<3> {
        let a = self.action_mean.len();
        let device = actions.device();
        let mean = Tensor::<1>::from_data(TensorData::new(self.action_mean.clone(), [a]), &device);
        let std = Tensor::<1>::from_data(TensorData::new(self.action_std.clone(), [a]), &device);
        actions * std.unsqueeze_dims::<3>(&[0, 1]) + mean.unsqueeze_dims::<3>(&[0, 1])
    }
}

/// A loaded checkpoint.
#[derive(Debug)]
pub struct Checkpoint {
    /// The policy config it was trained with.
    pub config: PolicyConfig,
    /// Normalisation statistics of its training data.
    pub stats: NormStats,
    /// What it was trained on (absent in checkpoints written without one).
    pub spec: Option<DataSpec>,
    /// The policy with its weights.
    pub policy: AnyPolicy,
}

/// Saves a policy with its config and statistics.
pub fn save(
    path: &Path,
    policy: &AnyPolicy,
    config: &PolicyConfig,
    stats: &NormStats,
) -> Result<()> {
    save_with_spec(path, policy, config, stats, None)
}

/// Saves a policy with its config, statistics and training-data description.
pub fn save_with_spec(
    path: &Path,
    policy: &AnyPolicy,
    config: &PolicyConfig,
    stats: &NormStats,
    spec: Option<&DataSpec>,
) -> Result<()> {
    let tensors = module_tensors(policy)?;
    let mut meta = HashMap::new();
    if let Some(spec) = spec {
        meta.insert(
            SPEC_KEY.to_string(),
            serde_json::to_string(spec).map_err(|e| NnError::Config(e.to_string()))?,
        );
    }
    meta.insert(FORMAT_KEY.to_string(), FORMAT.to_string());
    meta.insert(
        CONFIG_KEY.to_string(),
        serde_json::to_string(config).map_err(|e| NnError::Config(e.to_string()))?,
    );
    meta.insert(
        STATS_KEY.to_string(),
        serde_json::to_string(stats).map_err(|e| NnError::Config(e.to_string()))?,
    );
    write_safetensors(path, &tensors, meta)
}

type Header = (PolicyConfig, NormStats, Option<DataSpec>);

/// Parses and validates a checkpoint's metadata: the config, the statistics and the data spec
/// must each be valid and fit the config's shapes. Nothing of the tensors is read.
fn read_header(path: &Path, bytes: &[u8]) -> Result<Header> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| NnError::Format(format!("{}: not a safetensors file: {e}", path.display())))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    if meta.get(FORMAT_KEY).map(String::as_str) != Some(FORMAT) {
        return Err(NnError::Format(format!(
            "{}: not a vip-nn policy checkpoint (metadata `{FORMAT_KEY}` is not `{FORMAT}`)",
            path.display()
        )));
    }
    let field = |key: &str| {
        meta.get(key).ok_or_else(|| {
            NnError::Format(format!("{}: checkpoint metadata lacks `{key}`", path.display()))
        })
    };
    let in_file = |e: NnError| match e {
        NnError::Config(m) => NnError::Config(format!("{}: {m}", path.display())),
        other => other,
    };
    let config: PolicyConfig = serde_json::from_str(field(CONFIG_KEY)?)
        .map_err(|e| NnError::Config(format!("{}: `{CONFIG_KEY}`: {e}", path.display())))?;
    config.validate().map_err(|e| match e {
        NnError::Config(m) => NnError::Config(format!("{}: `{CONFIG_KEY}`: {m}", path.display())),
        other => other,
    })?;
    let stats: NormStats = serde_json::from_str(field(STATS_KEY)?)
        .map_err(|e| NnError::Config(format!("{}: `{STATS_KEY}`: {e}", path.display())))?;
    stats.validate(config.io()).map_err(in_file)?;
    let spec: Option<DataSpec> = match meta.get(SPEC_KEY) {
        Some(text) => Some(
            serde_json::from_str(text)
                .map_err(|e| NnError::Config(format!("{}: `{SPEC_KEY}`: {e}", path.display())))?,
        ),
        None => None,
    };
    if let Some(spec) = &spec {
        spec.validate(config.io()).map_err(in_file)?;
    }
    Ok((config, stats, spec))
}

/// Loads a checkpoint: validates its metadata, checks every tensor's name and shape against
/// what the config describes (the first mismatch named) before any weight is converted or
/// allocated, then fills the policy.
pub fn load(path: &Path, device: &Device) -> Result<Checkpoint> {
    let in_file = |e: NnError| NnError::Format(format!("{}: {e}", path.display()));
    let bytes = read_weight_file(path)?;
    let (config, stats, spec) = read_header(path, &bytes)?;
    // Built with its weights unallocated (lazy), only to say which tensors it expects.
    let policy = config.init_unloaded(device).map_err(in_file)?;
    let found = safetensors_shapes(&bytes).map_err(in_file)?;
    check_tensor_shapes(&module_tensor_shapes(&policy), &found, "vip checkpoint", true)
        .map_err(in_file)?;
    let tensors = read_safetensors_bytes(&bytes).map_err(in_file)?;
    drop(bytes);
    let policy = apply_tensors(policy, &tensors, "vip checkpoint", true).map_err(in_file)?;
    Ok(Checkpoint { config, stats, spec, policy })
}

/// Whether parameter `key` is loaded by [`load_partial`] with these prefixes.
pub fn is_transferred(key: &str, prefixes: &[&str], keep_fresh: &[&str]) -> bool {
    prefixes.iter().any(|p| key.starts_with(p)) && !keep_fresh.iter().any(|p| key.starts_with(p))
}

/// Loads only the tensors whose names start with one of `prefixes`, and with none of
/// `keep_fresh`, from a checkpoint into `policy` (fine-tuning loads the encoder and decoder of
/// a pre-trained model, or all but its heads). Each selected parameter of `policy` must be in
/// the file with the same shape.
pub fn load_partial(
    policy: AnyPolicy,
    path: &Path,
    prefixes: &[&str],
    keep_fresh: &[&str],
) -> Result<AnyPolicy> {
    let bytes = read_weight_file(path)?;
    read_header(path, &bytes)?;
    let file = read_safetensors_bytes(&bytes)
        .map_err(|e| NnError::Format(format!("{}: {e}", path.display())))?;
    drop(bytes);
    let mut current = module_tensors(&policy)?;
    for (key, value) in current.iter_mut() {
        if !is_transferred(key, prefixes, keep_fresh) {
            continue;
        }
        match file.get(key) {
            None => {
                return Err(NnError::MissingKey {
                    key: key.clone(),
                    format: "vip checkpoint".into(),
                })
            }
            Some(t) if t.shape != value.shape => {
                return Err(NnError::ShapeMismatch {
                    key: key.clone(),
                    expected: value.shape.clone(),
                    found: t.shape.clone(),
                });
            }
            Some(t) => *value = t.clone(),
        }
    }
    apply_tensors(policy, &current, "vip checkpoint", true)
}
