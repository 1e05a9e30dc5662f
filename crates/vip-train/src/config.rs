//! Training settings: one serde struct with defaults, read from a TOML file of its fields
//! (`--config`, no table header) or set by CLI flags.

use serde::{Deserialize, Serialize};
use vip_nn::checkpoint::InstructionMode;

/// Which stage of VIP a run is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    /// Vision-instructed pre-training: future frame t+K + sparse point flows as instruction.
    Pretrain,
    /// Fine-tuning: the target crop (or `future` / `none` for comparisons) as instruction.
    Finetune,
}

impl Stage {
    /// `pretrain` or `finetune`.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Pretrain => "pretrain",
            Stage::Finetune => "finetune",
        }
    }
}

/// Learning-rate schedule after the linear warm-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// Cosine decay from `lr` to `lr * min_lr_ratio` at the last step.
    #[default]
    Cosine,
    /// Constant `lr`.
    Constant,
}

/// Everything a training run needs besides data and model (saved in the run folder, so a
/// resumed run uses exactly the same settings).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Pre-training or fine-tuning.
    pub stage: Stage,
    /// Optimiser steps N.
    pub steps: usize,
    /// Samples per step.
    pub batch_size: usize,
    /// Peak learning rate (AdamW).
    pub lr: f64,
    /// Linear warm-up steps from 0 to `lr`.
    pub warmup_steps: usize,
    /// Schedule after warm-up.
    pub schedule: LrSchedule,
    /// Final learning rate as a fraction of `lr` (cosine).
    pub min_lr_ratio: f64,
    /// AdamW decoupled weight decay (PyTorch `weight_decay`).
    pub weight_decay: f32,
    /// AdamW β1.
    pub beta_1: f32,
    /// AdamW β2 (reference: 0.99).
    pub beta_2: f32,
    /// AdamW ε (PyTorch default 1e-8).
    pub epsilon: f32,
    /// Clip the global L2 norm of all gradients to this value (PyTorch `clip_grad_norm_`); 0 = off.
    pub clip_grad_norm: f32,
    /// Seed of weights, shuffling, masking and everything random.
    pub seed: u64,
    /// Save a checkpoint every this many steps (and always at the end).
    pub checkpoint_every: usize,
    /// Write a metrics line every this many steps.
    pub log_every: usize,
    /// Data-loading worker threads.
    pub workers: usize,
    /// Batches each worker may prepare ahead.
    pub prefetch: usize,
    /// Camera features the policy sees, in order (empty: the first `cameras` camera features
    /// of the dataset, with `observation.images.front` first when present).
    pub cameras: Vec<String>,
    /// Proprioception features, concatenated (empty: `observation.state`, plus
    /// `observation.ee_pose` when the dataset has it).
    pub state_keys: Vec<String>,
    /// Action feature.
    pub action_key: String,
    /// Frames between the current frame and the future instruction frame (K).
    pub future_offset: usize,
    /// Instruction during fine-tuning (`crop`, `future`, `none`); pre-training always uses the
    /// future frame.
    pub instruction: InstructionMode,
    /// Camera the target crop is taken from (empty: the first policy camera).
    pub crop_camera: String,
    /// Target box enlargement about its centre before cropping.
    pub crop_expand: f32,
    /// Feature holding per-camera target boxes (`x1, y1, x2, y2` per camera, normalised; `-1`
    /// when not visible), written by `vip collect`.
    pub box_key: String,
    /// Box files with the target boxes (one per dataset, in the datasets' order; see
    /// [`vip_flow::boxes`]). Empty: the boxes come from `box_key`.
    pub boxes: Vec<std::path::PathBuf>,
    /// Feature holding the sub-task stage per frame (for the stage head).
    pub stage_key: String,
    /// Use the point flows in pre-training (false: future frame only — the "F" ablation).
    pub use_flows: bool,
    /// Use the future frame t+K as the instruction in pre-training (false: the point flows
    /// alone, no instruction image — the "S" ablation).
    pub use_future: bool,
    /// Train on the first ⌈f · E⌉ of each dataset's E episodes (the data-scaling study); the
    /// normalisation statistics stay those of the whole first dataset.
    pub episode_fraction: f64,
    /// Predict end-effector positions relative to the current one (`action[0..3] −
    /// observation.ee_pose[0..3]` at t); needs `observation.ee_pose` among the state features.
    pub relative_actions: bool,
    /// Standard deviation of Gaussian noise added to the normalised proprioception of training
    /// samples (0: none); keeps the policy from reading the episode off the robot state alone.
    pub proprio_noise: f32,
    /// Leave out samples where the demonstrator holds still (the action stays within 1 mm /
    /// 1 mrad for the next [`IDLE_LOOKAHEAD`] steps): from the robot state alone a policy
    /// cannot tell how long a pause has lasted, and learning "wait" there makes it wait forever.
    pub skip_idle: bool,
    /// Scale of the flow-masking schedule: α_n = min(flow_mask_rate · n / N, 1) (paper: 1.25,
    /// so flows are gone by 80 % of training).
    pub flow_mask_rate: f64,
    /// Where the run trains (`cpu`, `wgpu[:N]`, `cuda[:N]`). Several devices train data-parallel:
    /// each step's batch is split into near-equal parts, one per device, and their gradients are
    /// summed on the first device, where the optimiser runs. The same device may be listed twice
    /// (the replicas then run one after the other on it). A checkpoint does not depend on the
    /// device: `--resume` may name others.
    pub devices: Vec<vip_nn::DeviceSpec>,
}

/// Steps ahead an action must stay put for its row to count as idle ([`TrainConfig::skip_idle`]).
pub const IDLE_LOOKAHEAD: usize = 4;

/// Largest change of any action dimension (robot units: m, rad, m of gripper opening) over
/// [`IDLE_LOOKAHEAD`] steps for a row to count as idle.
pub const IDLE_TOLERANCE: f32 = 1e-3;

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            stage: Stage::Finetune,
            steps: 1000,
            batch_size: 32,
            lr: 1e-4,
            warmup_steps: 50,
            schedule: LrSchedule::Cosine,
            min_lr_ratio: 0.1,
            weight_decay: 1e-4,
            beta_1: 0.9,
            beta_2: 0.99,
            epsilon: 1e-8,
            clip_grad_norm: 1.0,
            seed: 0,
            checkpoint_every: 500,
            log_every: 10,
            workers: 2,
            prefetch: 2,
            cameras: Vec::new(),
            state_keys: Vec::new(),
            action_key: "action".into(),
            future_offset: 30,
            instruction: InstructionMode::Crop,
            crop_camera: String::new(),
            crop_expand: vip_nn::preprocess::DEFAULT_CROP_EXPAND,
            box_key: "sim.target_bbox".into(),
            boxes: Vec::new(),
            stage_key: "sim.stage".into(),
            use_flows: true,
            use_future: true,
            episode_fraction: 1.0,
            flow_mask_rate: 1.25,
            relative_actions: false,
            proprio_noise: 0.0,
            skip_idle: false,
            devices: vec![vip_nn::DeviceSpec::Cpu],
        }
    }
}

impl TrainConfig {
    /// Learning rate at step `n` (0-based): linear warm-up, then the schedule.
    pub fn lr_at(&self, n: usize) -> f64 {
        if self.warmup_steps > 0 && n < self.warmup_steps {
            return self.lr * (n + 1) as f64 / self.warmup_steps as f64;
        }
        match self.schedule {
            LrSchedule::Constant => self.lr,
            LrSchedule::Cosine => {
                let span = self.steps.saturating_sub(self.warmup_steps).max(1) as f64;
                let t = ((n - self.warmup_steps.min(n)) as f64 / span).min(1.0);
                let min = self.lr * self.min_lr_ratio;
                min + 0.5 * (self.lr - min) * (1.0 + (std::f64::consts::PI * t).cos())
            }
        }
    }

    /// Fraction of flows masked at step `n` (paper: α_n = min(1.25 n / N, 1)).
    pub fn flow_mask_at(&self, n: usize) -> f64 {
        if self.steps == 0 {
            return 1.0;
        }
        (self.flow_mask_rate * n as f64 / self.steps as f64).min(1.0)
    }

    /// Checks every setting is usable: counts at least 1 where a run needs one, every float
    /// finite and in range. One message naming the setting and what it may be; called
    /// wherever a config is built or read (the CLI, a `--config` file, `run.json`) and by the
    /// trainer before any thread starts.
    pub fn validate(&self) -> crate::Result<()> {
        fn bad(field: &str, value: impl std::fmt::Debug, allowed: &str) -> crate::Result<()> {
            Err(crate::TrainError::Usage(format!(
                "training setting {field} = {value:?}: must be {allowed}"
            )))
        }
        fn count(field: &str, v: usize, lo: usize, hi: usize) -> crate::Result<()> {
            if (lo..=hi).contains(&v) {
                Ok(())
            } else if hi == usize::MAX {
                bad(field, v, &format!("at least {lo}"))
            } else {
                bad(field, v, &format!("in {lo}..={hi}"))
            }
        }
        fn real<T: Into<f64> + Copy + std::fmt::Debug>(
            field: &str,
            value: T,
            lo: f64,
            hi: f64,
            open: bool,
        ) -> crate::Result<()> {
            let v: f64 = value.into();
            let ok = v.is_finite() && v >= lo && if open { v < hi } else { v <= hi };
            if ok {
                Ok(())
            } else {
                let close = if open { ")" } else { "]" };
                bad(field, value, &format!("a finite number in [{lo}, {hi}{close}"))
            }
        }
        fn at_least<T: Into<f64> + Copy + std::fmt::Debug>(
            field: &str,
            value: T,
            lo: f64,
        ) -> crate::Result<()> {
            let v: f64 = value.into();
            if v.is_finite() && v >= lo {
                Ok(())
            } else {
                bad(field, value, &format!("a finite number >= {lo}"))
            }
        }
        count("steps", self.steps, 1, usize::MAX)?;
        count("batch_size", self.batch_size, 1, MAX_BATCH_SIZE)?;
        if !(self.lr > 0.0 && self.lr <= MAX_LR) {
            return bad("lr", self.lr, &format!("a finite number in (0, {MAX_LR}]"));
        }
        real("min_lr_ratio", self.min_lr_ratio, 0.0, 1.0, false)?;
        at_least("weight_decay", self.weight_decay, 0.0)?;
        real("beta_1", self.beta_1, 0.0, 1.0, true)?;
        real("beta_2", self.beta_2, 0.0, 1.0, true)?;
        if !(self.epsilon.is_finite() && self.epsilon > 0.0) {
            return bad("epsilon", self.epsilon, "a finite number > 0");
        }
        at_least("clip_grad_norm", self.clip_grad_norm, 0.0)?;
        count("checkpoint_every", self.checkpoint_every, 1, usize::MAX)?;
        count("log_every", self.log_every, 1, usize::MAX)?;
        count("workers", self.workers, 1, MAX_WORKERS)?;
        count("prefetch", self.prefetch, 0, MAX_PREFETCH)?;
        real("crop_expand", self.crop_expand, 1.0, 100.0, false)?;
        at_least("proprio_noise", self.proprio_noise, 0.0)?;
        at_least("flow_mask_rate", self.flow_mask_rate, 0.0)?;
        if !(self.episode_fraction > 0.0 && self.episode_fraction <= 1.0) {
            return bad("episode_fraction", self.episode_fraction, "a number in (0, 1]");
        }
        if self.devices.is_empty() {
            return bad("devices", &self.devices, "at least one device");
        }
        count("batch_size", self.batch_size, self.devices.len(), MAX_BATCH_SIZE).map_err(|e| {
            crate::TrainError::Usage(format!("{e} (one sample per device at least)"))
        })?;
        for d in &self.devices {
            d.device()?;
        }
        if self.stage == Stage::Pretrain && !self.use_flows && !self.use_future {
            return bad(
                "use_future",
                false,
                "true when use_flows is false: pre-training needs the future frame, the flows or both",
            );
        }
        Ok(())
    }

    /// Reads a training-settings TOML (the fields of this struct, no table header) and
    /// validates it; errors name the file.
    pub fn from_file(path: &std::path::Path) -> crate::Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| crate::TrainError::io(path, e))?;
        Self::from_toml(&text).map_err(|e| match e {
            crate::TrainError::Usage(m) => {
                crate::TrainError::Usage(format!("{}: {m}", path.display()))
            }
            other => other,
        })
    }

    /// Parses a training-settings TOML and validates it.
    pub fn from_toml(text: &str) -> crate::Result<Self> {
        let config: Self = toml::from_str(text)
            .map_err(|e| crate::TrainError::Usage(vip_nn::limits::toml_error(&e)))?;
        config.validate()?;
        Ok(config)
    }
}

/// Largest peak learning rate.
pub const MAX_LR: f64 = 10.0;
/// Most samples in one batch.
pub const MAX_BATCH_SIZE: usize = 1 << 16;
/// Most data-loading threads.
pub const MAX_WORKERS: usize = 256;
/// Most batches a worker may prepare ahead.
pub const MAX_PREFETCH: usize = 64;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warmup_then_cosine_down_to_the_floor() {
        let c = TrainConfig {
            steps: 110,
            warmup_steps: 10,
            lr: 1.0,
            min_lr_ratio: 0.1,
            ..Default::default()
        };
        assert!((c.lr_at(0) - 0.1).abs() < 1e-12);
        assert!((c.lr_at(9) - 1.0).abs() < 1e-12);
        assert!((c.lr_at(10) - 1.0).abs() < 1e-12);
        assert!((c.lr_at(60) - 0.55).abs() < 1e-9);
        assert!((c.lr_at(110) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn flow_mask_follows_alpha_n() {
        let c = TrainConfig { steps: 1000, ..Default::default() };
        assert_eq!(c.flow_mask_at(0), 0.0);
        assert!((c.flow_mask_at(500) - 0.625).abs() < 1e-12);
        assert_eq!(c.flow_mask_at(800), 1.0);
        assert_eq!(c.flow_mask_at(1000), 1.0);
        let c = TrainConfig { steps: 100, ..Default::default() };
        assert!((c.flow_mask_at(40) - 0.5).abs() < 1e-12);
        assert_eq!(c.flow_mask_at(80), 1.0);
        assert_eq!(TrainConfig { steps: 0, ..Default::default() }.flow_mask_at(0), 1.0);
    }

    #[test]
    fn every_setting_is_validated_naming_it() {
        let refused = |c: TrainConfig, needle: &str| {
            let err = c.validate().unwrap_err().to_string();
            assert!(err.contains(needle) && !err.contains('\n'), "{needle}: {err}");
        };
        let d = TrainConfig::default;
        refused(TrainConfig { proprio_noise: f32::INFINITY, ..d() }, "proprio_noise = inf");
        refused(TrainConfig { proprio_noise: f32::NAN, ..d() }, "proprio_noise = NaN");
        refused(TrainConfig { proprio_noise: -0.1, ..d() }, "proprio_noise = -0.1");
        refused(TrainConfig { crop_expand: f32::NAN, ..d() }, "crop_expand = NaN");
        refused(TrainConfig { lr: f64::NAN, ..d() }, "lr = NaN");
        refused(TrainConfig { lr: 1e308, ..d() }, "lr = 1e308");
        refused(TrainConfig { min_lr_ratio: 2.0, ..d() }, "min_lr_ratio = 2");
        refused(TrainConfig { weight_decay: f32::NAN, ..d() }, "weight_decay = NaN");
        refused(TrainConfig { beta_2: 1.0, ..d() }, "beta_2 = 1");
        refused(TrainConfig { epsilon: 0.0, ..d() }, "epsilon = 0");
        refused(TrainConfig { clip_grad_norm: f32::NEG_INFINITY, ..d() }, "clip_grad_norm");
        refused(TrainConfig { flow_mask_rate: f64::NAN, ..d() }, "flow_mask_rate = NaN");
        refused(TrainConfig { batch_size: 0, ..d() }, "batch_size = 0");
        refused(TrainConfig { workers: 0, ..d() }, "workers = 0");
        refused(TrainConfig { steps: 0, ..d() }, "steps = 0: must be at least 1");
        TrainConfig::default().validate().unwrap();
    }

    #[test]
    fn toml_files_are_validated_naming_file_and_setting() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("train.toml");
        std::fs::write(&path, "steps = 10\nproprio_noise = inf\n").unwrap();
        let err = TrainConfig::from_file(&path).unwrap_err().to_string();
        assert!(err.contains("train.toml") && err.contains("proprio_noise = inf"), "{err}");
        std::fs::write(&path, "steps = [\n").unwrap();
        let err = TrainConfig::from_file(&path).unwrap_err().to_string();
        assert!(err.contains("train.toml") && !err.contains('\n'), "{err}");
    }

    #[test]
    fn toml_round_trip_and_unknown_keys_refused() {
        let c = TrainConfig { steps: 7, ..Default::default() };
        let text = toml::to_string(&c).unwrap();
        assert_eq!(toml::from_str::<TrainConfig>(&text).unwrap(), c);
        assert!(toml::from_str::<TrainConfig>("stepz = 3").is_err());
    }
}
