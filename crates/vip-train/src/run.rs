//! The run folder, in the spirit of LeRobot's:
//!
//! ```text
//! RUN/
//!   run.json                     what was trained on what (stage, datasets, policy, settings)
//!   metrics.jsonl                one JSON line per logged step
//!   checkpoints/
//!     000500/
//!       model.safetensors        weights + policy config + norm stats + data spec (loadable alone)
//!       config.json              policy config
//!       train_config.json        training settings
//!       stats.json               normalisation statistics
//!       training_state/
//!         optimizer.bpk          AdamW moments (burnpack)
//!         state.json             step, parameter identities, timing
//!     last -> 000500             newest complete checkpoint
//! ```
//!
//! A checkpoint is written into `checkpoints/.NNNNNN.partial/` (a fixed name, so the next run
//! finds and removes what a crash left), synced and published (renamed, parent synced), and
//! only then does `last` move (a new symlink published over the old one), so a run killed at
//! any moment leaves the previous `last` whole.

use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use burn::optim::ModuleOptimizer;
use serde::{Deserialize, Serialize};
use vip_core::fs::{is_temporary, publish, remove_temporaries, temp_sibling, write_atomic};
use vip_nn::checkpoint::{self, DataSpec, NormStats};
use vip_nn::policies::{AnyPolicy, PolicyConfig};

use crate::config::{Stage, TrainConfig};
use crate::error::{Result, TrainError};

/// Layout version of `run.json` and `state.json`.
pub const RUN_FORMAT: u32 = 1;
/// Name of a checkpoint's weights file.
pub const MODEL_FILE: &str = "model.safetensors";

/// `run.json`: what a run trains, so `--resume` can continue it without repeating flags.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunMeta {
    /// Layout version.
    pub format: u32,
    /// Pre-training or fine-tuning (also in `train`).
    pub stage: Stage,
    /// Training datasets.
    pub datasets: Vec<PathBuf>,
    /// Policy (with shapes resolved from the data).
    pub policy: PolicyConfig,
    /// Training settings.
    pub train: TrainConfig,
    /// Checkpoint the encoder/decoder were initialised from, if any.
    pub init_from: Option<PathBuf>,
    /// Parameter-name prefixes loaded from `init_from`.
    pub init_prefixes: Vec<String>,
    /// Prefixes among those that start fresh all the same (the heads, with
    /// `--transfer all-but-heads`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub init_fresh: Vec<String>,
    /// ViT weights the encoder started from (`--encoder-weights`), loaded before `init_from`
    /// (which replaces what it loads).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder_weights: Option<EncoderWeights>,
    /// Where each top-level module of the policy started: [`FROM_CHECKPOINT`] (`init_from`),
    /// [`FROM_ENCODER_WEIGHTS`] or [`FRESH`] (random, from the seed).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub started_from: BTreeMap<String, String>,
}

/// [`RunMeta::started_from`]: loaded from the pre-trained checkpoint.
pub const FROM_CHECKPOINT: &str = "checkpoint";
/// [`RunMeta::started_from`]: loaded from the encoder weights.
pub const FROM_ENCODER_WEIGHTS: &str = "encoder-weights";
/// [`RunMeta::started_from`]: random weights from the run's seed.
pub const FRESH: &str = "fresh";

/// A weight file a run started from, named by content.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EncoderWeights {
    /// The file, as given (made absolute).
    pub path: PathBuf,
    /// sha256 of its bytes, lower-case hex.
    pub sha256: String,
    /// Its layout (`hf`, `timm`, `torchhub`), as detected or given.
    pub format: String,
}

impl EncoderWeights {
    /// The file at `path` with its checksum (the format is filled in once it is loaded).
    pub fn hash(path: &Path) -> Result<Self> {
        let path = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
        Ok(Self { sha256: sha256_file(&path)?, path, format: String::new() })
    }

    /// An error unless the file still has the checksum recorded (a run started again from
    /// step 0 must start from the same weights).
    pub fn check_unchanged(&self) -> Result<()> {
        let now = sha256_file(&self.path)?;
        if now != self.sha256 {
            return Err(TrainError::Usage(format!(
                "{}: the encoder weights changed since the run started (sha256 {now}, run.json has {})",
                self.path.display(),
                self.sha256
            )));
        }
        Ok(())
    }
}

/// sha256 of a file's bytes, lower-case hex ([`vip_core::fs::sha256_file`]).
pub fn sha256_file(path: &Path) -> Result<String> {
    vip_core::fs::sha256_file(path).map_err(io_err(path))
}

/// `training_state/state.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingState {
    /// Layout version.
    pub format: u32,
    /// Optimiser steps done (the next step to run).
    pub step: usize,
    /// Identities of the float parameters in visiting order (the optimiser state's keys).
    pub param_ids: Vec<u64>,
    /// Wall-clock seconds spent training so far.
    pub elapsed_s: f64,
}

/// A run folder.
#[derive(Debug, Clone)]
pub struct RunDir {
    /// Its root.
    pub root: PathBuf,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |e| TrainError::io(path, e)
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = File::create(path).map_err(io_err(path))?;
    f.write_all(bytes).map_err(io_err(path))?;
    f.sync_all().map_err(io_err(path))
}

fn sync_dir(path: &Path) {
    if let Ok(f) = File::open(path) {
        let _ = f.sync_all();
    }
}

fn json<T: Serialize>(value: &T) -> Vec<u8> {
    serde_json::to_vec_pretty(value).expect("serialisable")
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = fs::read(path).map_err(io_err(path))?;
    serde_json::from_slice(&text).map_err(|e| TrainError::Usage(format!("{}: {e}", path.display())))
}

/// What a checkpoint holds besides the optimiser and the loop's position: the policy, its config,
/// the training settings, the normalisation statistics and what the policy was trained on.
#[derive(Clone, Copy)]
pub struct CheckpointContent<'a> {
    /// The weights.
    pub policy: &'a AnyPolicy,
    /// The policy's config.
    pub config: &'a PolicyConfig,
    /// The training settings.
    pub train: &'a TrainConfig,
    /// Normalisation statistics.
    pub stats: &'a NormStats,
    /// What the policy was trained on (cameras, state, actions, instruction).
    pub spec: &'a DataSpec,
}

impl RunDir {
    /// Starts a new run: `root` must not exist or be empty (a run with a checkpoint is never
    /// overwritten; continue one with [`RunDir::open`]). A run folder that has no complete
    /// checkpoint yet (killed in its first steps) and was started with the same settings is
    /// started again; with other settings it is refused.
    pub fn create(root: &Path, meta: &RunMeta) -> Result<Self> {
        if root.join("run.json").exists() {
            let (run, existing) = Self::open(root)?;
            if run.last().is_some() {
                return Err(TrainError::Usage(format!(
                    "{} already holds a run; pass --resume to continue it, or choose another --out",
                    root.display()
                )));
            }
            if serde_json::to_value(&existing).ok() != serde_json::to_value(meta).ok() {
                return Err(TrainError::Usage(format!(
                    "{} holds a run with other settings and no checkpoint yet; pass --resume to \
                     restart it with its own settings, or choose another --out",
                    root.display()
                )));
            }
            run.clean_partial();
            return Ok(run);
        }
        // What a run killed before writing run.json leaves: the folder, maybe run.json's
        // temporary. Anything else is someone's data.
        if root.exists() {
            let entries = fs::read_dir(root).map_err(io_err(root))?;
            if entries.flatten().any(|e| !is_temporary(&e.file_name().to_string_lossy())) {
                return Err(TrainError::Usage(format!(
                    "{} exists and is not empty; choose another --out",
                    root.display()
                )));
            }
            remove_temporaries(root);
        }
        fs::create_dir_all(root).map_err(io_err(root))?;
        let path = root.join("run.json");
        write_atomic(&path, &json(meta)).map_err(io_err(&path))?;
        fs::create_dir_all(root.join("checkpoints")).map_err(io_err(root))?;
        Ok(Self { root: root.to_path_buf() })
    }

    /// Opens an existing run for `--resume`.
    pub fn open(root: &Path) -> Result<(Self, RunMeta)> {
        let path = root.join("run.json");
        if !path.exists() {
            return Err(TrainError::Usage(format!(
                "{} is not a run folder (no run.json); nothing to resume",
                root.display()
            )));
        }
        let meta: RunMeta = read_json(&path)?;
        if meta.format != RUN_FORMAT {
            return Err(TrainError::Usage(format!(
                "{}: run format {} (this vip writes {RUN_FORMAT})",
                path.display(),
                meta.format
            )));
        }
        Ok((Self { root: root.to_path_buf() }, meta))
    }

    /// Rewrites `run.json` (a resumed run that moved to other devices says so).
    pub fn save_meta(&self, meta: &RunMeta) -> Result<()> {
        let path = self.root.join("run.json");
        write_atomic(&path, &json(meta)).map_err(io_err(&path))
    }

    /// `checkpoints/`.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }

    /// `metrics.jsonl`.
    pub fn metrics_path(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }

    /// The newest complete checkpoint folder, if any.
    pub fn last(&self) -> Option<PathBuf> {
        let link = self.checkpoints().join("last");
        let target = fs::read_link(&link).ok()?;
        let dir = self.checkpoints().join(target);
        dir.join(MODEL_FILE).exists().then_some(dir)
    }

    /// Writes the checkpoint of `step` atomically and points `last` at it.
    pub fn save_checkpoint(
        &self,
        step: usize,
        content: &CheckpointContent,
        optim: &ModuleOptimizer,
        state: &TrainingState,
    ) -> Result<PathBuf> {
        let CheckpointContent { policy, config, train, stats, spec } = *content;
        let name = format!("{step:06}");
        let dir = self.checkpoints();
        let tmp = dir.join(format!(".{name}.partial"));
        if tmp.exists() {
            fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
        }
        fs::create_dir_all(tmp.join("training_state")).map_err(io_err(&tmp))?;
        checkpoint::save_with_spec(&tmp.join(MODEL_FILE), policy, config, stats, Some(spec))?;
        write_synced(&tmp.join("config.json"), &json(config))?;
        write_synced(&tmp.join("train_config.json"), &json(train))?;
        write_synced(&tmp.join("stats.json"), &json(stats))?;
        let opt = tmp.join("training_state/optimizer.bpk");
        optim.save(&opt).map_err(|e| TrainError::Usage(format!("{}: {e:?}", opt.display())))?;
        if let Ok(f) = File::open(&opt) {
            let _ = f.sync_all();
        }
        write_synced(&tmp.join("training_state/state.json"), &json(state))?;
        sync_dir(&tmp.join("training_state"));
        sync_dir(&tmp);
        let final_dir = dir.join(&name);
        if final_dir.exists() {
            fs::remove_dir_all(&final_dir).map_err(io_err(&final_dir))?;
        }
        publish(&tmp, &final_dir).map_err(io_err(&final_dir))?;
        let link = dir.join("last");
        let link_tmp = temp_sibling(&link);
        let _ = fs::remove_file(&link_tmp);
        std::os::unix::fs::symlink(&name, &link_tmp).map_err(io_err(&link_tmp))?;
        publish(&link_tmp, &link).map_err(io_err(&dir))?;
        Ok(final_dir)
    }

    /// Removes leftovers of an interrupted checkpoint write.
    pub fn clean_partial(&self) {
        if let Ok(entries) = fs::read_dir(self.checkpoints()) {
            for e in entries.flatten() {
                let n = e.file_name().to_string_lossy().to_string();
                if n.starts_with('.') && n.ends_with(".partial") {
                    let _ = fs::remove_dir_all(e.path());
                }
            }
        }
    }

    /// Reads a checkpoint's training state.
    pub fn training_state(checkpoint_dir: &Path) -> Result<TrainingState> {
        read_json(&checkpoint_dir.join("training_state/state.json"))
    }

    /// Drops metrics lines past `step` (a resumed run rewrites them) and opens the file for
    /// appending.
    pub fn metrics_writer(&self, step: usize) -> Result<File> {
        let path = self.metrics_path();
        if let Ok(text) = fs::read_to_string(&path) {
            let kept: String = text
                .lines()
                .filter(|l| {
                    serde_json::from_str::<serde_json::Value>(l)
                        .ok()
                        .and_then(|v| v["step"].as_u64())
                        .is_some_and(|s| (s as usize) <= step)
                })
                .map(|l| format!("{l}\n"))
                .collect();
            write_synced(&path, kept.as_bytes())?;
        }
        OpenOptions::new().create(true).append(true).open(&path).map_err(io_err(&path))
    }
}

/// Resolves what a user passes as a checkpoint: a `model.safetensors` file, a checkpoint
/// folder, or a run folder (its `last` checkpoint).
pub fn resolve_checkpoint(path: &Path) -> Result<PathBuf> {
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    if path.join(MODEL_FILE).is_file() {
        return Ok(path.join(MODEL_FILE));
    }
    if path.join("run.json").is_file() {
        return RunDir { root: path.to_path_buf() }.last().map(|d| d.join(MODEL_FILE)).ok_or_else(
            || TrainError::Usage(format!("run {} has no complete checkpoint yet", path.display())),
        );
    }
    Err(TrainError::Usage(format!(
        "{}: not a checkpoint (expected a model.safetensors file, a checkpoint folder or a run folder)",
        path.display()
    )))
}
