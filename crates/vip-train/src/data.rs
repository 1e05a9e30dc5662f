//! Training samples: dataset rows → current images, instruction (future frame + point flows
//! in pre-training, target crop in fine-tuning), action chunk, proprioception and stage, laid
//! out as host batches by background threads.
//!
//! The batch of step `n` depends only on the seed and `n` (rows from seeded epoch shuffles,
//! instruction camera and flow masking from a per-sample seeded stream), so a resumed run
//! sees exactly the batches an uninterrupted one would.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use burn::prelude::*;
use crossbeam_channel::{bounded, Receiver};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vip_data::frames::FrameStore;
use vip_data::loader::batch_rows;
use vip_data::window::{NormMode, Normalizer, WindowConfig, WindowSampler};
use vip_data::LeRobotDataset;
use vip_flow::store::FlowSidecar;
use vip_nn::checkpoint::{DataSpec, InstructionMode, NormStats};
use vip_nn::policy::{Batch, PolicyIo};
use vip_nn::preprocess::{choose_crop, ImageRef, InputBatch, InstructionInput};

use crate::config::{Stage, TrainConfig, IDLE_LOOKAHEAD, IDLE_TOLERANCE};
use crate::error::{Result, TrainError};
use vip_flow::boxes::{camera_size, read_box_file, BoxTable};

/// One dataset of the training mix with its decoded frames and (pre-training) flows.
pub struct SourceDataset {
    /// The dataset.
    pub ds: LeRobotDataset,
    /// Decoded frames of the policy cameras at the dataset's own resolution.
    pub frames: FrameStore,
    /// Point flows (pre-training only).
    pub flows: Option<FlowSidecar>,
    /// For each policy camera, its index in the flow sidecar's cameras.
    flow_camera: Vec<Option<usize>>,
    /// For each policy camera, its index in the dataset's per-camera target boxes.
    box_camera: Vec<usize>,
    /// Target boxes from a box file (instead of the dataset's `box_key` feature).
    box_table: Option<BoxTable>,
}

/// Everything the loader threads share: datasets, the sample list, shapes and settings.
pub struct TrainData {
    /// The datasets.
    pub sets: Vec<SourceDataset>,
    /// Training samples as (dataset, row).
    pub items: Vec<(usize, usize)>,
    /// Policy shapes, with cameras / action / proprio / flow sizes taken from the data.
    pub io: PolicyIo,
    /// What the policy is trained on (saved in checkpoints).
    pub spec: DataSpec,
    /// Normalisation of actions and proprioception (from the first dataset's statistics).
    pub stats: NormStats,
    /// Stages of the policy's stage head (0: none).
    pub stages: usize,
    config: TrainConfig,
    window: WindowConfig,
}

/// A batch in host memory, ready to become tensors.
#[derive(Debug, Clone)]
pub struct HostBatch {
    /// Images, proprioception, instruction and flows.
    pub inputs: InputBatch,
    /// `[batch, chunk, action_dim]`, normalised.
    pub actions: Vec<f32>,
    /// `[batch, chunk]`, 1 = real step.
    pub action_valid: Vec<f32>,
    /// `[batch]` sub-task stages, when the policy has a stage head.
    pub stage: Option<Vec<i64>>,
    /// Flows given to the model / flows the clips had (after masking), for the metrics.
    pub flows_kept: (usize, usize),
}

fn camera_features(ds: &LeRobotDataset) -> Vec<String> {
    ds.info.features.cameras().map(|(n, _)| n.to_string()).collect()
}

impl TrainData {
    /// Opens the datasets (and their flow sidecars in pre-training), decodes the policy
    /// cameras once, resolves the policy shapes and lists the training samples.
    /// `io` comes from the policy preset; its data-dependent sizes are replaced.
    pub fn open(
        paths: &[PathBuf],
        config: &TrainConfig,
        io: &PolicyIo,
        stages: usize,
        cache_dir: Option<&Path>,
    ) -> Result<Self> {
        config.validate()?;
        if paths.is_empty() {
            return Err(TrainError::Usage("no dataset given".into()));
        }
        let mut opened = paths
            .iter()
            .map(|p| LeRobotDataset::open(p))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let first = &opened[0];
        let cameras = resolve_cameras(first, &config.cameras, io.cameras)?;
        let state_keys = if config.state_keys.is_empty() {
            let mut keys = vec!["observation.state".to_string()];
            if first.vector("observation.ee_pose").is_some() {
                keys.push("observation.ee_pose".into());
            }
            keys
        } else {
            config.state_keys.clone()
        };
        let window = WindowConfig {
            future_offset: config.future_offset,
            chunk: io.chunk,
            history: io.history,
            action_key: config.action_key.clone(),
            state_keys: state_keys.clone(),
            norm: NormMode::Identity,
        };
        let probe = WindowSampler::new(first, window.clone())?;
        let (action_dim, proprio_dim) = (probe.action_dim(), probe.state_dim());
        let mut stats = norm_stats(first, &window)?;
        let relative = if config.relative_actions {
            let mut off = 0;
            let mut found = None;
            for k in &state_keys {
                if k == "observation.ee_pose" {
                    found = Some(off);
                }
                off += first.vector(k).map_or(0, |v| v.1);
            }
            let off = found.ok_or_else(|| {
                TrainError::Usage("relative actions need `observation.ee_pose` among the state features (--config state_keys)".into())
            })?;
            relative_stats(first, &window, &mut stats)?;
            Some(off)
        } else {
            None
        };
        drop(probe);
        let crop_camera = if config.crop_camera.is_empty() {
            0
        } else {
            let wanted = first.resolve_camera(&config.crop_camera);
            cameras.iter().position(|c| Some(c) == wanted.as_ref()).ok_or_else(|| {
                TrainError::Usage(format!(
                    "crop camera `{}` is not one of the policy cameras {cameras:?}",
                    config.crop_camera
                ))
            })?
        };
        let instruction = match config.stage {
            Stage::Pretrain => InstructionMode::Future,
            Stage::Finetune => config.instruction,
        };
        let spec = DataSpec {
            cameras: cameras.clone(),
            state_keys: state_keys.clone(),
            action_key: config.action_key.clone(),
            fps: first.info.fps as f64,
            task: sim_task(first),
            instruction,
            crop_camera,
            crop_expand: config.crop_expand,
            future_offset: config.future_offset,
            source_size: Some(camera_size(first, &cameras[0])?),
            relative_position_offset: relative,
        };

        let crop = instruction == InstructionMode::Crop;
        if crop && !config.boxes.is_empty() && config.boxes.len() != paths.len() {
            return Err(TrainError::Usage(format!(
                "{} box files for {} datasets: give one --boxes per --dataset, in the same order",
                config.boxes.len(),
                paths.len()
            )));
        }
        let mut sets = Vec::new();
        let mut items = Vec::new();
        let mut flow_frames = None;
        for (i, (path, ds)) in paths.iter().zip(opened.drain(..)).enumerate() {
            let sampler = WindowSampler::new(&ds, window.clone())
                .map_err(|e| TrainError::Usage(format!("{}: {e}", path.display())))?;
            if (sampler.action_dim(), sampler.state_dim()) != (action_dim, proprio_dim) {
                return Err(TrainError::Usage(format!(
                    "{}: actions/proprioception are {}/{}-dimensional, {} has {action_dim}/{proprio_dim}",
                    path.display(),
                    sampler.action_dim(),
                    sampler.state_dim(),
                    paths[0].display()
                )));
            }
            drop(sampler);
            let all = camera_features(&ds);
            for c in &cameras {
                if !all.contains(c) {
                    return Err(TrainError::Usage(format!(
                        "{}: has no camera `{c}` (it has {all:?})",
                        path.display()
                    )));
                }
            }
            let box_camera =
                cameras.iter().map(|c| all.iter().position(|a| a == c).expect("checked")).collect();
            let use_flows = config.stage == Stage::Pretrain && config.use_flows;
            let flows = if use_flows {
                Some(FlowSidecar::open(path).map_err(|e| {
                    TrainError::Usage(format!("{e} (pre-training needs point flows: run `vip flows --dataset {}` first, or pass --no-flows)", path.display()))
                })?)
            } else {
                None
            };
            let flow_camera: Vec<Option<usize>> = match &flows {
                Some(f) => {
                    let s = f.meta.config.time_samples;
                    if flow_frames.is_some_and(|k| k != s) {
                        return Err(TrainError::Usage(format!(
                            "{}: flows have {s} time samples, the first dataset's differ",
                            path.display()
                        )));
                    }
                    flow_frames = Some(s);
                    cameras.iter().map(|c| f.meta.cameras.iter().position(|m| m == c)).collect()
                }
                None => vec![None; cameras.len()],
            };
            let rows: Vec<usize> = match &flows {
                Some(f) => f
                    .usable_rows()
                    .into_iter()
                    .filter(|&r| {
                        flow_camera
                            .iter()
                            .flatten()
                            .any(|&c| f.clips.get(&(r, c)).is_some_and(|clip| clip.usable))
                    })
                    .collect(),
                None => (0..ds.num_frames()).collect(),
            };
            let rows =
                if config.skip_idle { drop_idle_rows(&ds, &config.action_key, rows) } else { rows };
            if rows.is_empty() {
                return Err(TrainError::Usage(format!(
                    "{}: no usable training rows (every flow clip of the policy cameras is static or unusable)",
                    path.display()
                )));
            }
            let box_table = match config.boxes.get(i) {
                Some(file) if crop => {
                    Some(BoxTable::build(&ds, &cameras, &read_box_file(file)?, file)?)
                }
                _ => None,
            };
            if crop && box_table.is_none() && ds.vector(&config.box_key).is_none() {
                return Err(TrainError::Usage(format!(
                    "{}: no `{}` feature with target boxes for the crop instruction: pass a box file (--boxes, e.g. from `vip boxes --detector`), or use --instruction future|none",
                    path.display(),
                    config.box_key
                )));
            }
            let (w, h) = camera_size(&ds, &cameras[0])?;
            let frames = FrameStore::build(&ds, &cameras, w, h, cache_dir)?;
            items.extend(rows.into_iter().map(|r| (i, r)));
            sets.push(SourceDataset { ds, frames, flows, flow_camera, box_camera, box_table });
        }
        let mut io = io.clone();
        io.cameras = cameras.len();
        io.action_dim = action_dim;
        io.proprio_dim = proprio_dim;
        if let Some(k) = flow_frames {
            io.flow_frames = k;
        }
        Ok(Self { sets, items, io, spec, stats, stages, config: config.clone(), window })
    }

    /// Samples in one epoch.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Assembles the batch of step `step` from the given sample indices.
    pub fn assemble(&self, step: usize, samples: &[usize]) -> Result<HostBatch> {
        let io = &self.io;
        let cfg = &self.config;
        let mut inputs = InputBatch::new(io);
        let mut actions = Vec::with_capacity(samples.len() * io.chunk * io.action_dim);
        let mut action_valid = Vec::with_capacity(samples.len() * io.chunk);
        let mut stage = (self.stages > 0).then(Vec::new);
        let mut flows_kept = (0, 0);
        let drop = self.config.flow_mask_at(step);
        // One sampler per dataset for the whole batch (features and normalisers looked up once).
        let samplers = self
            .sets
            .iter()
            .map(|s| WindowSampler::new(&s.ds, self.window.clone()))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        for (k, &item) in samples.iter().enumerate() {
            let (set, row) = self.items[item];
            let src = &self.sets[set];
            let w = samplers[set].window(row);
            let mut rng = ChaCha8Rng::seed_from_u64(
                self.config.seed
                    ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    ^ (k as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9),
            );
            let frame = |cam: usize, r: usize| ImageRef {
                rgb: src.frames.frame(cam, r),
                width: src.frames.width,
                height: src.frames.height,
            };
            let cameras: Vec<ImageRef> = (0..io.cameras).map(|c| frame(c, row)).collect();
            let mut proprio = w.proprio.clone();
            let ee: Option<[f32; 3]> = self.spec.relative_position_offset.map(|off| {
                let last = &w.proprio[(io.history - 1) * io.proprio_dim..];
                [last[off], last[off + 1], last[off + 2]]
            });
            self.stats.normalize_proprio(&mut proprio)?;
            if cfg.proprio_noise > 0.0 {
                let normal =
                    rand_distr::Normal::new(0.0f32, cfg.proprio_noise).expect("positive std");
                for v in proprio.iter_mut() {
                    *v += rand_distr::Distribution::sample(&normal, &mut rng);
                }
            }
            match self.spec.instruction {
                InstructionMode::Future => {
                    let cam = self.instruction_camera(src, row, &mut rng);
                    inputs.push(
                        &cameras,
                        &proprio,
                        InstructionInput::Image {
                            image: frame(cam, w.future_row),
                            bbox: [0.0, 0.0, 1.0, 1.0],
                        },
                    )?;
                    if let Some(f) = &src.flows {
                        let budget = f.meta.config.budget;
                        let clip = src.flow_camera[cam].and_then(|c| f.clips.get(&(row, c)));
                        let (points, mut valid) = match clip {
                            Some(c) if c.usable => (
                                c.points.clone(),
                                c.valid.iter().map(|&v| v as u8 as f32).collect::<Vec<_>>(),
                            ),
                            _ => (vec![0.0; budget * io.flow_frames * 3], vec![0.0; budget]),
                        };
                        let live: Vec<usize> = (0..budget).filter(|&i| valid[i] > 0.5).collect();
                        let n_drop = ((live.len() as f64) * drop).round() as usize;
                        for i in
                            rand::seq::index::sample(&mut rng, live.len(), n_drop.min(live.len()))
                                .into_iter()
                        {
                            valid[live[i]] = 0.0;
                        }
                        flows_kept.0 += live.len() - n_drop.min(live.len());
                        flows_kept.1 += live.len();
                        inputs.push_flows(&points, &valid)?;
                    }
                }
                InstructionMode::Crop => {
                    let boxes = self.boxes(src, row)?;
                    match choose_crop(&boxes, self.spec.crop_camera) {
                        Some((cam, bbox)) => inputs.push(
                            &cameras,
                            &proprio,
                            InstructionInput::Crop {
                                image: cameras[cam],
                                bbox,
                                expand: self.spec.crop_expand,
                            },
                        )?,
                        None => inputs.push(
                            &cameras,
                            &proprio,
                            InstructionInput::Image {
                                image: cameras[self.spec.crop_camera],
                                bbox: [0.0, 0.0, 1.0, 1.0],
                            },
                        )?,
                    };
                }
                InstructionMode::None => {
                    inputs.push(&cameras, &proprio, InstructionInput::Blank)?;
                }
            }
            for (t, pad) in w.action_pad.iter().enumerate() {
                let mut a = w.actions[t * io.action_dim..(t + 1) * io.action_dim].to_vec();
                if let Some(ee) = ee {
                    for d in 0..3 {
                        a[d] -= ee[d];
                    }
                }
                normalize(&mut a, &self.stats.action_mean, &self.stats.action_std);
                actions.extend(a);
                action_valid.push(if *pad { 0.0 } else { 1.0 });
            }
            if let Some(stages) = stage.as_mut() {
                let s = src.ds.ints(&self.config.stage_key).map(|v| v[row]).unwrap_or(0);
                stages.push(s.clamp(0, self.stages as i64 - 1));
            }
        }
        Ok(HostBatch { inputs, actions, action_valid, stage, flows_kept })
    }

    /// Camera whose future frame (and flows) instruct a pre-training sample: a random one of
    /// the policy cameras with a usable clip at `row` (any camera without flows).
    fn instruction_camera(&self, src: &SourceDataset, row: usize, rng: &mut ChaCha8Rng) -> usize {
        let n = self.io.cameras;
        let usable: Vec<usize> = match &src.flows {
            Some(f) => (0..n)
                .filter(|&c| {
                    src.flow_camera[c]
                        .and_then(|fc| f.clips.get(&(row, fc)))
                        .is_some_and(|clip| clip.usable)
                })
                .collect(),
            None => (0..n).collect(),
        };
        if usable.is_empty() {
            rng.gen_range(0..n)
        } else {
            usable[rng.gen_range(0..usable.len())]
        }
    }

    /// Target boxes of the policy cameras at `row`.
    fn boxes(&self, src: &SourceDataset, row: usize) -> Result<Vec<[f32; 4]>> {
        if let Some(table) = &src.box_table {
            return Ok(table.row(row).to_vec());
        }
        let key = &self.config.box_key;
        let (values, dim) = src.ds.vector(key).ok_or_else(|| {
            TrainError::Usage(format!(
                "{}: no `{key}` feature with target boxes for the crop instruction (use --instruction future|none, or a dataset from `vip collect`)",
                src.ds.root.display()
            ))
        })?;
        let row_boxes = &values[row * dim..(row + 1) * dim];
        Ok(src
            .box_camera
            .iter()
            .map(|&c| {
                if (c + 1) * 4 <= dim {
                    [
                        row_boxes[4 * c],
                        row_boxes[4 * c + 1],
                        row_boxes[4 * c + 2],
                        row_boxes[4 * c + 3],
                    ]
                } else {
                    [-1.0; 4]
                }
            })
            .collect())
    }
}

impl HostBatch {
    /// The batch as tensors on `device` (host buffers move into the tensors, no copy).
    pub fn into_batch(self, device: &Device) -> Result<Batch> {
        let b = self.inputs.len();
        let (observation, instruction) = self.inputs.into_tensors(device)?;
        let chunk = self.action_valid.len() / b.max(1);
        let action_dim = self.actions.len() / (b * chunk).max(1);
        Ok(Batch {
            observation,
            instruction,
            actions: Tensor::from_data(
                TensorData::new(self.actions, [b, chunk, action_dim]),
                device,
            ),
            action_valid: Tensor::from_data(TensorData::new(self.action_valid, [b, chunk]), device),
            stage: self.stage.map(|s| Tensor::from_data(TensorData::new(s, [b]), device)),
        })
    }
}

fn normalize(v: &mut [f32], mean: &[f32], std: &[f32]) {
    for (i, x) in v.iter_mut().enumerate() {
        *x = (*x - mean[i]) / std[i];
    }
}

/// `rows` without the idle ones: rows whose action stays within [`IDLE_TOLERANCE`] for the
/// next [`IDLE_LOOKAHEAD`] steps of the same episode.
fn drop_idle_rows(ds: &LeRobotDataset, action_key: &str, rows: Vec<usize>) -> Vec<usize> {
    let Some((actions, dim)) = ds.vector(action_key) else { return rows };
    let n = ds.num_frames();
    let idle = |r: usize| {
        let end = r + IDLE_LOOKAHEAD;
        if end >= n || ds.episode_of(end) != ds.episode_of(r) {
            return false;
        }
        let a0 = &actions[r * dim..(r + 1) * dim];
        (r + 1..=end).all(|k| {
            actions[k * dim..(k + 1) * dim]
                .iter()
                .zip(a0)
                .all(|(a, b)| (a - b).abs() < IDLE_TOLERANCE)
        })
    };
    rows.into_iter().filter(|&r| !idle(r)).collect()
}

/// Policy cameras: the configured ones, or the first `n` camera features (front first).
fn resolve_cameras(ds: &LeRobotDataset, wanted: &[String], n: usize) -> Result<Vec<String>> {
    let all = camera_features(ds);
    if all.is_empty() {
        return Err(TrainError::Usage(format!("{} has no camera features", ds.root.display())));
    }
    if !wanted.is_empty() {
        return wanted
            .iter()
            .map(|w| {
                ds.resolve_camera(w).ok_or_else(|| {
                    TrainError::Usage(format!(
                        "camera `{w}` is not in {} (it has {all:?})",
                        ds.root.display()
                    ))
                })
            })
            .collect();
    }
    let mut ordered = all.clone();
    if let Some(p) = ordered.iter().position(|c| c.ends_with(".front")) {
        let front = ordered.remove(p);
        ordered.insert(0, front);
    }
    ordered.truncate(n.max(1));
    Ok(ordered)
}

/// The simulator task of a dataset collected by `vip collect` (`vip_task` in `meta/info.json`).
fn sim_task(ds: &LeRobotDataset) -> Option<String> {
    ds.info.extra.get(vip_data::info::SIM_TASK_KEY).and_then(|v| v.as_str()).map(str::to_string)
}

/// Mean/std normalisation of the action and the concatenated state features.
fn norm_stats(ds: &LeRobotDataset, window: &WindowConfig) -> Result<NormStats> {
    let (_, action_dim) = ds
        .vector(&window.action_key)
        .ok_or_else(|| TrainError::Usage(format!("no feature `{}`", window.action_key)))?;
    let a = Normalizer::from_stats(ds.stats.get(&window.action_key), action_dim, NormMode::MeanStd);
    let mut stats = NormStats {
        action_mean: a.shift,
        action_std: a.scale,
        proprio_mean: vec![],
        proprio_std: vec![],
    };
    for key in &window.state_keys {
        let (_, d) =
            ds.vector(key).ok_or_else(|| TrainError::Usage(format!("no feature `{key}`")))?;
        let n = Normalizer::from_stats(ds.stats.get(key), d, NormMode::MeanStd);
        stats.proprio_mean.extend(n.shift);
        stats.proprio_std.extend(n.scale);
    }
    Ok(stats)
}

/// Replaces the position part of the action statistics by that of `action(t+k) − ee(t)` over
/// the chunk (every 3rd row of the first dataset).
fn relative_stats(ds: &LeRobotDataset, window: &WindowConfig, stats: &mut NormStats) -> Result<()> {
    let (a, ad) = ds
        .vector(&window.action_key)
        .ok_or_else(|| TrainError::Usage(format!("no feature `{}`", window.action_key)))?;
    let (ee, ed) = ds
        .vector("observation.ee_pose")
        .ok_or_else(|| TrainError::Usage("no feature `observation.ee_pose`".into()))?;
    let (mut sum, mut sq, mut n) = ([0f64; 3], [0f64; 3], 0usize);
    for e in &ds.episodes {
        for r in (e.from_index..e.to_index).step_by(3) {
            for k in 0..window.chunk {
                let t = (r + k).min(e.to_index - 1);
                for d in 0..3 {
                    let v = (a[t * ad + d] - ee[r * ed + d]) as f64;
                    sum[d] += v;
                    sq[d] += v * v;
                }
                n += 1;
            }
        }
    }
    for d in 0..3 {
        let mean = sum[d] / n.max(1) as f64;
        let std = (sq[d] / n.max(1) as f64 - mean * mean).max(0.0).sqrt();
        stats.action_mean[d] = mean as f32;
        stats.action_std[d] = if std > 1e-6 { std as f32 } else { 1.0 };
    }
    Ok(())
}

/// Background threads assembling the batches of steps `start, start + 1, …` in order.
pub struct Loader {
    receivers: Vec<Receiver<Result<HostBatch>>>,
    next: usize,
    stop: Arc<AtomicBool>,
    handles: Vec<JoinHandle<()>>,
    /// Time the consumer spent blocked waiting for batches.
    pub waited: Duration,
}

impl Loader {
    /// Starts `workers` threads; worker `w` builds steps `start + w`, `start + w + workers`, ….
    pub fn new(
        data: Arc<TrainData>,
        batch_size: usize,
        seed: u64,
        start: usize,
        workers: usize,
        prefetch: usize,
    ) -> Self {
        let workers = workers.max(1);
        let stop = Arc::new(AtomicBool::new(false));
        let mut receivers = Vec::new();
        let mut handles = Vec::new();
        let all: Arc<Vec<usize>> = Arc::new((0..data.len()).collect());
        for w in 0..workers {
            let (tx, rx) = bounded(prefetch.max(1));
            let (data, stop, all) = (data.clone(), stop.clone(), all.clone());
            handles.push(std::thread::spawn(move || {
                let mut cache = None;
                let mut step = start + w;
                while !stop.load(Ordering::Relaxed) {
                    let samples = batch_rows(&all, batch_size, seed, step, &mut cache);
                    if tx.send(data.assemble(step, &samples)).is_err() {
                        break;
                    }
                    step += workers;
                }
            }));
            receivers.push(rx);
        }
        Self { receivers, next: 0, stop, handles, waited: Duration::ZERO }
    }

    /// The next step's batch (blocks until a worker has it).
    pub fn next_batch(&mut self) -> Result<HostBatch> {
        let t = Instant::now();
        let rx = &self.receivers[self.next % self.receivers.len()];
        self.next += 1;
        let out = rx.recv().map_err(|_| TrainError::Usage("data loader stopped".into()))?;
        self.waited += t.elapsed();
        out
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.receivers.clear();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}
