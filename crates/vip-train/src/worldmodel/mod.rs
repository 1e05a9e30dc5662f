//! The world model of the paper's Table 2 "Future" row ([`vip_nn::worldmodel`]): training it
//! on a dataset's (frame t, state t) → frame t+K pairs of one camera, and judging it on
//! held-out episodes against the true future and against "the future equals the present"
//! ([`quality`]).
//!
//! The last `held_out` episodes of the dataset are never trained on; `run.json` names them so
//! `vip worldmodel eval` judges the model on exactly those by default.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::optim::{AdamWConfig, GradientsParams};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use vip_core::fs::write_atomic;
use vip_data::frames::FrameStore;
use vip_data::LeRobotDataset;
use vip_nn::preprocess::ImageRef;
use vip_nn::worldmodel::{self, images, inputs, WorldModelConfig, WorldModelInfo};

use crate::error::{Result, TrainError};

pub mod quality;

/// The state feature the world model is conditioned on.
pub const STATE_KEY: &str = "observation.state";

/// How to train a world model.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WorldModelTrainConfig {
    /// Camera feature (empty: the dataset's `.front` camera, else its first).
    pub camera: String,
    /// Steps ahead to predict (K; the policies' default `future_offset` is 30).
    pub horizon: usize,
    /// Model size `(width, height)`, multiples of 4 (None: the camera's size rounded down).
    pub size: Option<(usize, usize)>,
    /// U-Net channels per resolution.
    pub widths: [usize; 3],
    /// Optimisation steps.
    pub steps: usize,
    /// Pairs per step.
    pub batch_size: usize,
    /// AdamW learning rate (constant).
    pub lr: f64,
    /// Seed of the initial weights and of the batches.
    pub seed: u64,
    /// Episodes at the end of the dataset kept out of training.
    pub held_out: usize,
    /// Where it trains (the weights do not depend on it).
    #[serde(default)]
    pub device: vip_nn::DeviceSpec,
}

impl Default for WorldModelTrainConfig {
    fn default() -> Self {
        Self {
            camera: String::new(),
            horizon: 30,
            size: None,
            widths: [16, 32, 64],
            steps: 2000,
            batch_size: 16,
            lr: 1e-3,
            seed: 0,
            held_out: 10,
            device: vip_nn::DeviceSpec::Cpu,
        }
    }
}

/// What `run.json` of a world-model run holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WorldModelRun {
    /// The dataset trained on.
    pub dataset: PathBuf,
    /// The settings.
    pub config: WorldModelTrainConfig,
    /// The camera it predicts.
    pub camera: String,
    /// Episode indices of the dataset it never trained on.
    pub held_out_episodes: Vec<i64>,
    /// Training pairs (rows of the other episodes).
    pub train_pairs: usize,
    /// Mean loss (MSE, RGB in [0, 1]) of the first and of the last tenth of the steps.
    pub loss_first: f64,
    /// See `loss_first`.
    pub loss_last: f64,
    /// Wall time of the training loop (s).
    pub seconds: f64,
}

/// One camera's frames of a dataset with the robot state, split into episodes.
pub struct FutureFrames {
    /// The dataset.
    pub ds: LeRobotDataset,
    /// The camera's frames at the model's size.
    pub frames: FrameStore,
    /// `[rows * state_dim]` raw state.
    pub state: Vec<f32>,
    /// Values per state.
    pub state_dim: usize,
}

impl FutureFrames {
    /// Opens `path` and decodes `camera` (empty: `.front`, else the first camera) at `size`
    /// (None: the camera's size rounded down to multiples of 4).
    pub fn open(path: &Path, camera: &str, size: Option<(usize, usize)>) -> Result<Self> {
        let ds = LeRobotDataset::open(path)?;
        // The policies' rule: the named camera, else `.front`, else the first.
        let wanted: Vec<String> =
            Some(camera).filter(|c| !c.is_empty()).map(String::from).into_iter().collect();
        let camera = crate::data::resolve_cameras(&ds, &wanted, 1)?.remove(0);
        let (w, h) = match size {
            Some(s) => s,
            None => {
                let (w, h) =
                    ds.info.features.get(&camera).and_then(|f| f.camera_size()).ok_or_else(
                        || TrainError::Usage(format!("camera `{camera}` is not shaped [h, w, 3]")),
                    )?;
                (w / 4 * 4, h / 4 * 4)
            }
        };
        if w < 4 || h < 4 || w % 4 != 0 || h % 4 != 0 {
            return Err(TrainError::Usage(format!(
                "world model size {w}x{h}: both sides must be multiples of 4, at least 4"
            )));
        }
        let (state, state_dim) = ds
            .vector(STATE_KEY)
            .map(|(v, d)| (v.to_vec(), d))
            .ok_or_else(|| TrainError::Usage(format!("{} has no `{STATE_KEY}`", path.display())))?;
        let frames = FrameStore::build(&ds, std::slice::from_ref(&camera), w, h, None)?;
        Ok(Self { ds, frames, state, state_dim })
    }

    /// The camera feature.
    pub fn camera(&self) -> &str {
        &self.frames.cameras[0]
    }

    /// `(row t, row t+K)` of every row of the episodes at `episodes` (positions in the
    /// dataset's episode list), the future clipped to the episode's last frame as in training.
    pub fn pairs(&self, episodes: &[usize], horizon: usize) -> Vec<(usize, usize)> {
        episodes
            .iter()
            .flat_map(|&e| {
                let ep = &self.ds.episodes[e];
                (ep.from_index..ep.to_index).map(move |r| (r, (r + horizon).min(ep.to_index - 1)))
            })
            .collect()
    }

    /// The frame at `row`.
    pub fn frame(&self, row: usize) -> ImageRef<'_> {
        ImageRef {
            rgb: self.frames.frame(0, row),
            width: self.frames.width,
            height: self.frames.height,
        }
    }

    /// The raw state at `row`.
    pub fn state(&self, row: usize) -> &[f32] {
        &self.state[row * self.state_dim..(row + 1) * self.state_dim]
    }
}

/// Trains a world model on `dataset` into the folder `out` (`world_model.safetensors`,
/// `run.json`), calling `progress(step, loss)` after each step.
pub fn train(
    dataset: &Path,
    config: &WorldModelTrainConfig,
    out: &Path,
    mut progress: impl FnMut(usize, f32),
) -> Result<WorldModelRun> {
    if config.steps == 0 || config.batch_size == 0 {
        return Err(TrainError::Usage("--steps and --batch-size must be at least 1".into()));
    }
    if !(config.lr.is_finite() && config.lr > 0.0) {
        return Err(TrainError::Usage(format!("--lr {}: must be a positive number", config.lr)));
    }
    if config.horizon == 0 {
        return Err(TrainError::Usage("--horizon must be at least 1 step".into()));
    }
    if out.join("run.json").exists() {
        return Err(TrainError::Usage(format!(
            "{} already holds a world model; choose another --out (or delete it)",
            out.display()
        )));
    }
    let data = FutureFrames::open(dataset, &config.camera, config.size)?;
    let episodes = data.ds.episodes.len();
    if config.held_out >= episodes {
        return Err(TrainError::Usage(format!(
            "--held-out {}: the dataset has {episodes} episodes; keep at least one to train on",
            config.held_out
        )));
    }
    let split = episodes - config.held_out;
    let train_pairs = data.pairs(&(0..split).collect::<Vec<_>>(), config.horizon);
    if train_pairs.is_empty() {
        return Err(TrainError::Usage(format!("{}: no frames to train on", dataset.display())));
    }
    let (mean, std) = state_stats(&data, &train_pairs);
    let info = WorldModelInfo {
        config: WorldModelConfig::new(data.frames.width, data.frames.height, data.state_dim)
            .with_widths(config.widths),
        camera: data.camera().to_string(),
        state_key: STATE_KEY.to_string(),
        horizon: config.horizon,
        state_mean: mean,
        state_std: std,
    };
    info.validate()?;
    std::fs::create_dir_all(out).map_err(|e| TrainError::io(out, e))?;
    let device = config.device.device()?.autodiff();
    device.seed(config.seed);
    let mut model = info.config.init(&device);
    let mut optimizer = AdamWConfig::new().with_weight_decay(1e-4).init();
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x0057_0A1D_0F5E_ED00);
    let mut losses = Vec::with_capacity(config.steps);
    let start = Instant::now();
    for step in 0..config.steps {
        let batch: Vec<(usize, usize)> = (0..config.batch_size)
            .map(|_| train_pairs[rng.gen_range(0..train_pairs.len())])
            .collect();
        let frames: Vec<ImageRef> = batch.iter().map(|&(r, _)| data.frame(r)).collect();
        let states: Vec<&[f32]> = batch.iter().map(|&(r, _)| data.state(r)).collect();
        let futures: Vec<ImageRef> = batch.iter().map(|&(_, f)| data.frame(f)).collect();
        let (image, state) = inputs(&info, &frames, &states, &device)?;
        let future = images(&info, &futures, &device);
        let loss = model.loss(image, state, future);
        let value = loss.clone().into_scalar::<f32>();
        if !value.is_finite() {
            return Err(TrainError::Usage(format!(
                "the world model's loss is {value} at step {step}; try a lower --lr"
            )));
        }
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optimizer.step(config.lr, model, grads);
        losses.push(value as f64);
        progress(step + 1, value);
    }
    let seconds = start.elapsed().as_secs_f64();
    worldmodel::save(&out.join(worldmodel::WORLD_MODEL_FILE), &model, &info)?;
    let tenth = (config.steps / 10).max(1);
    let mean_of = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let run = WorldModelRun {
        dataset: dataset.to_path_buf(),
        config: config.clone(),
        camera: info.camera,
        held_out_episodes: data.ds.episodes[split..].iter().map(|e| e.episode_index).collect(),
        train_pairs: train_pairs.len(),
        loss_first: mean_of(&losses[..tenth]),
        loss_last: mean_of(&losses[losses.len() - tenth..]),
        seconds,
    };
    let json = serde_json::to_vec_pretty(&run).map_err(|e| TrainError::Usage(e.to_string()))?;
    let path = out.join("run.json");
    write_atomic(&path, &json).map_err(|e| TrainError::io(&path, e))?;
    Ok(run)
}

/// Reads `run.json` of a world-model run folder.
pub fn read_run(dir: &Path) -> Result<WorldModelRun> {
    let path = dir.join("run.json");
    let bytes = std::fs::read(&path).map_err(|e| TrainError::io(&path, e))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| TrainError::Usage(format!("{}: not a world-model run: {e}", path.display())))
}

/// Per-value mean and standard deviation (at least 1e-3) of the state at the pairs' rows.
fn state_stats(data: &FutureFrames, pairs: &[(usize, usize)]) -> (Vec<f32>, Vec<f32>) {
    let d = data.state_dim;
    let n = pairs.len().max(1) as f64;
    let mut sum = vec![0f64; d];
    let mut sq = vec![0f64; d];
    for &(r, _) in pairs {
        for (i, &v) in data.state(r).iter().enumerate() {
            sum[i] += v as f64;
            sq[i] += (v as f64) * (v as f64);
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
    let std = sq
        .iter()
        .zip(&mean)
        .map(|(s, m)| ((s / n - m * m).max(0.0).sqrt().max(1e-3)) as f32)
        .collect();
    (mean.into_iter().map(|m| m as f32).collect(), std)
}
