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
    /// Training seeds (`--seed` of `vip pretrain` and `vip finetune`): each arm trains one
    /// pre-training run and one fine-tuning run per seed. Default `[0]`.
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
    /// Evaluation episodes per cell, and so per training seed: an arm gets
    /// `seeds.len() × eval_episodes` episodes per task.
    pub eval_episodes: usize,
    /// Extra arguments for `vip pretrain` and `vip finetune` (e.g. `["--chunk", "16"]`; not
    /// `--seed`: that is `seeds`).
    #[serde(default)]
    pub train_args: Vec<String>,
    /// Extra arguments for `vip eval` (not `--seed` or `--episodes`: the grid sets them).
    #[serde(default)]
    pub eval_args: Vec<String>,
    /// Extra arguments for `vip worldmodel train`, which the grid runs once per task on the
    /// task's fine-tuning dataset when a cell is evaluated with the `future` instruction.
    #[serde(default)]
    pub worldmodel_args: Vec<String>,
    /// Settings of one task that differ from the size's (e.g. the paper's 50 / 100 / 100
    /// fine-tuning episodes, or what the policy sees of a stacking task).
    #[serde(default)]
    pub tasks: BTreeMap<String, TaskSettings>,
}

/// What one task of a size does differently from the size's settings.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskSettings {
    /// Fine-tuning episodes collected for this task.
    pub finetune_episodes: Option<usize>,
    /// Camera image size of this task's dataset, WIDTHxHEIGHT.
    pub image_size: Option<String>,
    /// Fine-tuning steps of this task.
    pub finetune_steps: Option<usize>,
    /// Extra arguments of this task's `vip finetune`: a flag named here replaces the same flag
    /// of the size's `train_args` (e.g. `["--cameras", "front,hand", "--image-size", "84x56"]`).
    #[serde(default)]
    pub train_args: Vec<String>,
}

/// One row of a paper table that the spec trains for itself (e.g. Table 3's "no
/// uncertainty", Table 4's "10 % of the pre-training data"): its training flags, optionally one
/// arm only, an instruction of its own, and the paper's numbers for the row.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    /// Row name: part of the run and evaluation folder names (letters, digits, `-`, `_`, `.`, `+`).
    pub name: String,
    /// Extra arguments of this row's `vip pretrain` (a flag named here replaces the size's).
    /// Rows with the same pre-training arguments share their pre-training runs. Fine-tuning
    /// from it inherits the policy settings (e.g. `--resnet-encoder`); a from-scratch arm of
    /// the row gets only `finetune_args`.
    #[serde(default)]
    pub pretrain_args: Vec<String>,
    /// Extra arguments of this row's `vip finetune` (a flag named here replaces the size's and
    /// the task's).
    #[serde(default)]
    pub finetune_args: Vec<String>,
    /// Flags of the size's and task's arguments this row leaves out, with their values (e.g.
    /// `--encoder-weights` for a row without DINOv2).
    #[serde(default)]
    pub without_args: Vec<String>,
    /// Only this arm (true: pre-trained, false: from scratch); default: the spec's `pretrain`.
    pub pretrain: Option<bool>,
    /// Instruction this row is evaluated with (`vip eval --instruction`), instead of the
    /// spec's `instructions` (which then are the inference instructions of the other rows); the
    /// row also fine-tunes with it, `future` and `future-oracle` both as `future` (the true
    /// future frame). `future` at inference is the world model's prediction.
    pub instruction: Option<String>,
    /// The paper's success rate of this row by task, where it reports one.
    #[serde(default)]
    pub paper: BTreeMap<String, f64>,
}

impl Variant {
    /// Whether this row trains the arm `pretrained`, given the spec's arms.
    pub fn runs_arm(&self, pretrained: bool) -> bool {
        self.pretrain.is_none_or(|p| p == pretrained)
    }

    /// The `vip finetune --instruction` of this row, if it has its own.
    pub fn finetune_instruction(&self) -> Option<&str> {
        self.instruction.as_deref().map(|i| if i == "future-oracle" { "future" } else { i })
    }

    /// The instructions this row's runs are evaluated with: its own, or the spec's.
    pub fn instructions<'a>(&'a self, spec: &'a ExperimentSpec) -> Vec<&'a str> {
        match &self.instruction {
            Some(i) => vec![i.as_str()],
            None => spec.instructions.iter().map(|i| i.as_str()).collect(),
        }
    }
}

/// An evaluation cell of a spec's grid that has a paper number (training seeds aside).
#[derive(Debug, Clone, PartialEq)]
pub struct PaperCell {
    /// Policy kind.
    pub policy: String,
    /// Pre-trained arm.
    pub pretrained: bool,
    /// Row name (empty: none).
    pub variant: String,
    /// Task.
    pub task: String,
    /// Instruction at inference.
    pub instruction: String,
    /// Perturbation.
    pub perturbation: String,
    /// The paper's success rate.
    pub paper: f64,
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
    /// Inference instructions (`crop`, `future`: a world model's prediction, `future-oracle`:
    /// the expert's true future, `none`; `text` belongs to a row that fine-tunes on text, as
    /// its own `instruction`).
    #[serde(default = "default_instructions")]
    pub instructions: Vec<String>,
    /// Perturbations (`none`, `brightness`, `noise`, `blur`).
    #[serde(default = "default_perturbations")]
    pub perturbations: Vec<String>,
    /// Rows of a paper table, each trained for itself (empty: one row, the policies as they
    /// are).
    #[serde(default)]
    pub variants: Vec<Variant>,
    /// Size presets by name (`smoke`, `cpu`, `paper`).
    pub sizes: BTreeMap<String, SizePreset>,
}

fn default_instructions() -> Vec<String> {
    vec!["crop".into()]
}
fn default_perturbations() -> Vec<String> {
    vec!["none".into()]
}
fn default_seeds() -> Vec<u64> {
    vec![0]
}

/// First seed of the pre-training corpus (`vip collect --seed`): the evaluation seeds stay
/// below it.
pub(super) const PRETRAIN_DATA_SEED: u64 = 500_000;

impl ExperimentSpec {
    /// The spec files (`*.toml`) in `dir`, sorted by name.
    pub fn files_in(dir: &Path) -> Result<Vec<std::path::PathBuf>> {
        let mut v: Vec<_> = fs::read_dir(dir)
            .map_err(|e| EvalError::io(dir, e))?
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|e| e == "toml"))
            .collect();
        v.sort();
        Ok(v)
    }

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
        spec.check_variants().map_err(|e| EvalError::Usage(format!("{}: {e}", path.display())))?;
        for (name, size) in &spec.sizes {
            let in_size =
                |e: String| EvalError::Usage(format!("{}: size `{name}`: {e}", path.display()));
            size.check().map_err(in_size)?;
            if let Some(task) = size.tasks.keys().find(|t| !spec.tasks.contains(t)) {
                return Err(in_size(format!(
                    "`tasks.{task}` names a task the spec does not run ({:?})",
                    spec.tasks
                )));
            }
        }
        Ok(spec)
    }
}

impl ExperimentSpec {
    /// The rows the grid trains: the spec's variants, or one unnamed row.
    pub fn rows(&self) -> Vec<Variant> {
        if self.variants.is_empty() {
            vec![Variant::default()]
        } else {
            self.variants.clone()
        }
    }

    /// The cells of the grid that carry a paper number, in the grid's order (what the report
    /// will set beside the paper).
    pub fn paper_cells(&self) -> Vec<PaperCell> {
        let mut out = Vec::new();
        for task in &self.tasks {
            for v in &self.rows() {
                for policy in &self.policies {
                    for &pt in self.pretrain.iter().filter(|&&p| v.runs_arm(p)) {
                        for ins in v.instructions(self) {
                            for per in &self.perturbations {
                                let Some(paper) =
                                    super::paper_number(policy, pt, task, v, ins, per)
                                else {
                                    continue;
                                };
                                out.push(PaperCell {
                                    policy: policy.clone(),
                                    pretrained: pt,
                                    variant: v.name.clone(),
                                    task: task.clone(),
                                    instruction: ins.to_string(),
                                    perturbation: per.clone(),
                                    paper,
                                });
                            }
                        }
                    }
                }
            }
        }
        out
    }

    /// Variant names usable as folder names and given once; each row trains an arm the spec
    /// has; paper numbers only for tasks the spec runs.
    fn check_variants(&self) -> std::result::Result<(), String> {
        const INSTRUCTIONS: [&str; 5] = ["crop", "future", "future-oracle", "none", "text"];
        let given =
            self.instructions.iter().chain(self.variants.iter().flat_map(|v| &v.instruction));
        for i in given {
            if !INSTRUCTIONS.contains(&i.as_str()) {
                return Err(format!("instruction `{i}`: use one of {INSTRUCTIONS:?}"));
            }
        }
        let mut seen = Vec::new();
        for v in &self.variants {
            let ok = |c: char| c.is_ascii_alphanumeric() || "-_.+".contains(c);
            if v.name.is_empty() || !v.name.chars().all(ok) || v.name.starts_with('.') {
                return Err(format!(
                    "variant name `{}`: use letters, digits, `-`, `_`, `.` and `+`",
                    v.name
                ));
            }
            if seen.contains(&&v.name) {
                return Err(format!("variant `{}` is given twice", v.name));
            }
            seen.push(&v.name);
            if !self.pretrain.iter().any(|&p| v.runs_arm(p)) {
                return Err(format!(
                    "variant `{}` trains pretrain = {:?}, an arm `pretrain` {:?} does not have",
                    v.name, v.pretrain, self.pretrain
                ));
            }
            if !v.paper.is_empty() && v.pretrain.is_none() {
                return Err(format!(
                    "variant `{}` has paper numbers: set `pretrain` to the arm they are for",
                    v.name
                ));
            }
            if let Some(task) = v.paper.keys().find(|t| !self.tasks.contains(t)) {
                return Err(format!(
                    "variant `{}` has a paper number for `{task}`, a task the spec does not run",
                    v.name
                ));
            }
        }
        Ok(())
    }
}

impl SizePreset {
    /// What the types cannot say: seeds given once each, evaluation seeds clear of the
    /// pre-training corpus, and no flag the grid sets itself among the extra arguments.
    fn check(&self) -> std::result::Result<(), String> {
        let mut seeds = self.seeds.clone();
        seeds.sort_unstable();
        seeds.dedup();
        if seeds.is_empty() || seeds.len() != self.seeds.len() {
            return Err(format!(
                "`seeds` must list distinct seeds, at least one: {:?}",
                self.seeds
            ));
        }
        // Seeds are sorted: the last one's evaluation ends highest.
        let end = seeds.last().and_then(|s| s.checked_add(1)).and_then(|s| self.eval_seed(s));
        if end.is_none_or(|end| end > PRETRAIN_DATA_SEED) {
            return Err(format!(
                "the evaluation seeds of `seeds` {seeds:?} reach those of the pre-training corpus ({PRETRAIN_DATA_SEED})"
            ));
        }
        let set = |args: &[String], flags: &[&str]| {
            args.iter().find(|a| flags.iter().any(|f| a.split('=').next() == Some(*f))).cloned()
        };
        let task_args = self.tasks.values().flat_map(|t| t.train_args.iter().cloned());
        if let Some(flag) =
            set(&self.train_args.iter().cloned().chain(task_args).collect::<Vec<_>>(), &["--seed"])
        {
            return Err(format!(
                "`train_args` must not set {flag}: the training seeds are `seeds`"
            ));
        }
        if let Some(flag) = set(&self.eval_args, &["--seed", "--episodes"]) {
            return Err(format!(
                "`eval_args` must not set {flag}: the grid sets it from `seeds` and `eval_episodes`"
            ));
        }
        Ok(())
    }

    /// Seed of the first evaluation episode of the runs trained with `seed`: training seed
    /// `k` is evaluated on seeds `100000 + k·E` to `100000 + (k+1)·E − 1` (`E =
    /// eval_episodes`), the same for both arms, so VIP and scratch meet the same scenes (a
    /// paired design) and seed 0 keeps `vip eval`'s default seeds. The training seeds get
    /// different scenes, not the same ones again: the pooled interval of an arm
    /// ([`crate::stats::newcombe_interval`]) counts `seeds × E` episodes as independent
    /// trials, and `seeds × E` distinct scenes are closer to that than `E` scenes seen
    /// `seeds` times. `None` on overflow.
    pub fn eval_seed(&self, seed: u64) -> Option<u64> {
        seed.checked_mul(self.eval_episodes as u64)?.checked_add(crate::eval::DEFAULT_EVAL_SEED)
    }

    /// This task's own settings (all `None` / empty when the size has none for it).
    pub fn task(&self, task: &str) -> TaskSettings {
        self.tasks.get(task).cloned().unwrap_or_default()
    }

    /// Fine-tuning episodes collected for `task`.
    pub fn finetune_episodes_for(&self, task: &str) -> usize {
        self.task(task).finetune_episodes.unwrap_or(self.finetune_episodes)
    }

    /// Camera image size of `task`'s dataset.
    pub fn image_size_for(&self, task: &str) -> String {
        self.task(task).image_size.unwrap_or_else(|| self.image_size.clone())
    }

    /// Fine-tuning steps of `task`.
    pub fn finetune_steps_for(&self, task: &str) -> usize {
        self.task(task).finetune_steps.unwrap_or(self.finetune_steps)
    }

    /// The size's `train_args` with `task`'s own flags in place of the same flags.
    pub fn finetune_args_for(&self, task: &str) -> Vec<String> {
        replace_flags(&self.train_args, &self.task(task).train_args)
    }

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

/// `base` with every flag that `over` names left out (with its values: the arguments up to the
/// next `--flag`), then `over`.
pub fn replace_flags(base: &[String], over: &[String]) -> Vec<String> {
    let replaced: Vec<String> = over.iter().filter_map(|a| flag_name(a)).collect();
    let mut out = without_flags(base, &replaced);
    out.extend(over.iter().cloned());
    out
}

/// `base` without the flags named in `flags` (`--name`), each with its values.
pub fn without_flags(base: &[String], flags: &[String]) -> Vec<String> {
    let mut out = Vec::new();
    let mut skipping = false;
    for a in base {
        if let Some(flag) = flag_name(a) {
            skipping = flags.contains(&flag);
        }
        if !skipping {
            out.push(a.clone());
        }
    }
    out
}

/// `--name` of an argument `--name` or `--name=value`; `None` for a value.
fn flag_name(a: &str) -> Option<String> {
    a.starts_with("--").then(|| a.split('=').next().unwrap_or(a).to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_flags_replace_the_sizes_flags_of_the_same_name() {
        let v = |a: &[&str]| a.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let base = v(&[
            "--chunk",
            "16",
            "--image-size",
            "56x42",
            "--cameras=front,left",
            "--relative-actions",
        ]);
        let over = v(&["--image-size", "84x56", "--cameras", "front,hand"]);
        assert_eq!(
            replace_flags(&base, &over),
            v(&[
                "--chunk",
                "16",
                "--relative-actions",
                "--image-size",
                "84x56",
                "--cameras",
                "front,hand"
            ])
        );
        assert_eq!(replace_flags(&base, &[]), base);
    }
}
