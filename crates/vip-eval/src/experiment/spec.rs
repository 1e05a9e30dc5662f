//! The spec file: [`ExperimentSpec`] and its size presets.

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{EvalError, Result};

/// Sizes of one preset of a spec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SizePreset {
    /// Policy preset per policy kind (e.g. `virt = "virt-tiny"`); a kind the `paper` size
    /// leaves out gets its paper-size preset (`vip_nn::policies::paper_preset`).
    #[serde(default)]
    pub presets: BTreeMap<String, String>,
    /// Camera image size of the collected datasets, WIDTHxHEIGHT.
    pub image_size: String,
    /// Fine-tuning episodes collected per task.
    pub finetune_episodes: usize,
    /// Pre-training episodes collected.
    pub pretrain_episodes: usize,
    /// Simulator scenario of the pre-training corpus.
    pub pretrain_task: String,
    /// Point tracker for the pre-training flows (`sim`, `klt`, `onnx:PATH`).
    pub flow_tracker: String,
    /// Pre-training steps.
    pub pretrain_steps: usize,
    /// Fine-tuning steps.
    pub finetune_steps: usize,
    /// Batch size of both stages.
    pub batch_size: usize,
    /// Peak learning rate of both stages.
    pub lr: f64,
    /// Evaluation episodes per cell.
    pub eval_episodes: usize,
    /// Extra arguments for `vip pretrain` and `vip finetune` (e.g. `["--chunk", "16"]`).
    #[serde(default)]
    pub train_args: Vec<String>,
    /// Extra arguments for `vip eval`.
    #[serde(default)]
    pub eval_args: Vec<String>,
}

/// An experiment spec (`experiments/<name>.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentSpec {
    /// Short name.
    pub name: String,
    /// Title of the report (which paper table it mirrors).
    pub title: String,
    /// Policy kinds (`virt`, `act`, `diffusion`, `convmlp`).
    pub policies: Vec<String>,
    /// Pre-training on and/or off.
    pub pretrain: Vec<bool>,
    /// Tasks.
    pub tasks: Vec<String>,
    /// Inference instructions (`crop`, `future`, `none`).
    #[serde(default = "default_instructions")]
    pub instructions: Vec<String>,
    /// Perturbations (`none`, `brightness`, `noise`, `blur`).
    #[serde(default = "default_perturbations")]
    pub perturbations: Vec<String>,
    /// Size presets by name (`cpu`, `paper`).
    pub sizes: BTreeMap<String, SizePreset>,
}

fn default_instructions() -> Vec<String> {
    vec!["crop".into()]
}
fn default_perturbations() -> Vec<String> {
    vec!["none".into()]
}

impl ExperimentSpec {
    /// Reads a spec file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
        let spec: Self = toml::from_str(&text)
            .map_err(|e| EvalError::Usage(format!("{}: {e}", path.display())))?;
        if spec.policies.is_empty() || spec.tasks.is_empty() || spec.pretrain.is_empty() {
            return Err(EvalError::Usage(format!(
                "{}: policies, tasks and pretrain must not be empty",
                path.display()
            )));
        }
        Ok(spec)
    }
}

impl SizePreset {
    /// The policy preset of `policy` at this size, named `size` in its spec: the spec's own,
    /// or for the `paper` size the registry's paper-size preset of that kind.
    pub fn preset_for(&self, size: &str, policy: &str) -> Result<String> {
        if let Some(name) = self.presets.get(policy) {
            return Ok(name.clone());
        }
        match vip_nn::policies::paper_preset(policy) {
            Some(name) if size == "paper" => Ok(name.to_string()),
            _ => Err(EvalError::Usage(format!(
                "size `{size}` names no policy preset for `{policy}`"
            ))),
        }
    }
}
