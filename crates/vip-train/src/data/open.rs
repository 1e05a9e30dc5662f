//! Opening the training mix, step by step: the datasets, the policy cameras and state
//! features, the normalisation, the data spec checkpoints keep, and each dataset's training
//! rows, frames, flows and boxes.

use std::path::{Path, PathBuf};

use vip_data::frames::FrameStore;
use vip_data::window::{NormMode, Normalizer, WindowConfig, WindowSampler};
use vip_data::LeRobotDataset;
use vip_flow::store::{missing_episodes, FlowSidecar};
use vip_nn::checkpoint::{DataSpec, InstructionMode, NormStats};
use vip_nn::policy::PolicyIo;
use vip_nn::text::SentenceEncoder;

use super::{SourceDataset, TrainData};
use crate::config::{Stage, TrainConfig, IDLE_LOOKAHEAD, IDLE_TOLERANCE};
use crate::error::{Result, TrainError};
use vip_flow::boxes::{camera_size, read_box_file, BoxTable};

/// What every dataset of the mix is checked against and opened with (resolved on the first).
struct MixPlan<'a> {
    config: &'a TrainConfig,
    /// Policy cameras, in order.
    cameras: &'a [String],
    window: &'a WindowConfig,
    /// Action and proprioception widths of the first dataset.
    dims: (usize, usize),
    /// The first dataset (named in messages).
    first: &'a Path,
    /// Fine-tuning on target crops, so every dataset needs boxes.
    crop: bool,
    cache_dir: Option<&'a Path>,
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
        let opened = paths
            .iter()
            .map(|p| LeRobotDataset::open(p))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let first = &opened[0];
        let cameras = resolve_cameras(first, &config.cameras, io.cameras)?;
        let state_keys = state_keys(first, config);
        let window = window(config, io, &state_keys);
        let dims = dims(first, &window)?;
        let mut stats = norm_stats(first, &window)?;
        let relative = relative_position_offset(first, config, &window, &mut stats)?;
        let spec = data_spec(first, config, &cameras, &state_keys, relative)?;
        let crop = spec.instruction == InstructionMode::Crop;
        check_box_files(config, paths.len(), crop)?;
        let plan = MixPlan {
            config,
            cameras: &cameras,
            window: &window,
            dims,
            first: &paths[0],
            crop,
            cache_dir,
        };
        let mut sets = Vec::new();
        let mut items = Vec::new();
        let mut flow_frames = None;
        for (i, (path, ds)) in paths.iter().zip(opened).enumerate() {
            let (set, rows) = SourceDataset::open(&plan, i, path, ds, &mut flow_frames)?;
            items.extend(rows.into_iter().map(|r| (i, r)));
            sets.push(set);
        }
        let mut io = io.clone();
        io.cameras = cameras.len();
        (io.action_dim, io.proprio_dim) = dims;
        if let Some(k) = flow_frames {
            io.flow_frames = k;
        }
        let mut spec = spec;
        let text = match spec.instruction {
            InstructionMode::Text => {
                let enc = SentenceEncoder::open(
                    &SentenceEncoder::default_dir(),
                    &burn::prelude::Device::flex(),
                )?;
                spec.text_encoder = Some(enc.sha256().to_string());
                Some(enc)
            }
            _ => None,
        };
        let data =
            Self { sets, items, io, spec, stats, stages, text, config: config.clone(), window };
        if let Some(enc) = &data.text {
            // Every sentence once, up front: a row without a task string fails here, and the
            // loader threads only read the encoder's cache.
            let mut texts: Vec<&str> = Vec::new();
            for &(set, row) in &data.items {
                texts.push(data.sentence(set, row)?);
            }
            texts.sort_unstable();
            texts.dedup();
            enc.embed(&texts)?;
        }
        Ok(data)
    }

    /// The sentence of a text-instructed sample: its episode's task string; in a dataset with
    /// stages (`stage_key`), the part of the row's stage ([`vip_nn::text::stage_text`]).
    pub(super) fn sentence(&self, set: usize, row: usize) -> Result<&str> {
        let ds = &self.sets[set].ds;
        let task = ds.task_of_row(row).ok_or_else(|| {
            TrainError::Usage(format!(
                "{}: row {row} has no task string; --instruction text needs one per episode",
                ds.root.display()
            ))
        })?;
        Ok(match ds.ints(&self.config.stage_key) {
            Some(stages) => vip_nn::text::stage_text(task, stages[row].max(0) as usize),
            None => task,
        })
    }

    /// The sub-task stage of a row (`stage_key`, 0 without the column).
    pub(super) fn stage_of(&self, set: usize, row: usize) -> i64 {
        self.sets[set].ds.ints(&self.config.stage_key).map(|v| v[row]).unwrap_or(0)
    }
}

impl SourceDataset {
    /// Opens dataset `i` of the mix (at `path`) after checking it against the first: its
    /// sizes, cameras, flows and boxes; decodes its frames. Returns it with its training rows.
    /// `flow_frames` holds the flows' time samples of the datasets so far (they must agree).
    fn open(
        plan: &MixPlan,
        i: usize,
        path: &Path,
        ds: LeRobotDataset,
        flow_frames: &mut Option<usize>,
    ) -> Result<(Self, Vec<usize>)> {
        check_dims(plan, path, &ds)?;
        let box_camera = camera_indices(plan, path, &ds)?;
        let (flows, flow_camera) = open_flows(plan, path, &ds, flow_frames)?;
        let rows = training_rows(plan, path, &ds, flows.as_ref(), &flow_camera)?;
        let box_table = box_table(plan, i, path, &ds)?;
        let (w, h) = camera_size(&ds, &plan.cameras[0])?;
        let frames = FrameStore::build(&ds, plan.cameras, w, h, plan.cache_dir)?;
        Ok((Self { ds, frames, flows, flow_camera, box_camera, box_table }, rows))
    }
}

fn camera_features(ds: &LeRobotDataset) -> Vec<String> {
    ds.info.features.cameras().map(|(n, _)| n.to_string()).collect()
}

/// Proprioception features: the configured ones, or `observation.state` (plus
/// `observation.ee_pose` when the dataset has it).
fn state_keys(ds: &LeRobotDataset, config: &TrainConfig) -> Vec<String> {
    if !config.state_keys.is_empty() {
        return config.state_keys.clone();
    }
    let mut keys = vec!["observation.state".to_string()];
    if ds.vector("observation.ee_pose").is_some() {
        keys.push("observation.ee_pose".into());
    }
    keys
}

/// The training windows: raw (unnormalised) action chunks and proprioception histories of
/// the policy's lengths.
fn window(config: &TrainConfig, io: &PolicyIo, state_keys: &[String]) -> WindowConfig {
    WindowConfig {
        future_offset: config.future_offset,
        chunk: io.chunk,
        history: io.history,
        action_key: config.action_key.clone(),
        state_keys: state_keys.to_vec(),
        norm: NormMode::Identity,
    }
}

/// Action and proprioception widths of a dataset's windows.
fn dims(ds: &LeRobotDataset, window: &WindowConfig) -> Result<(usize, usize)> {
    let probe = WindowSampler::new(ds, window.clone())?;
    Ok((probe.action_dim(), probe.state_dim()))
}

/// With relative actions: the offset of `observation.ee_pose` in the proprioception, after
/// replacing the position statistics of the actions by those of the relative positions.
fn relative_position_offset(
    ds: &LeRobotDataset,
    config: &TrainConfig,
    window: &WindowConfig,
    stats: &mut NormStats,
) -> Result<Option<usize>> {
    if !config.relative_actions {
        return Ok(None);
    }
    let mut off = 0;
    let mut found = None;
    for k in &window.state_keys {
        if k == "observation.ee_pose" {
            found = Some(off);
        }
        off += ds.vector(k).map_or(0, |v| v.1);
    }
    let off = found.ok_or_else(|| {
        TrainError::Usage("relative actions need `observation.ee_pose` among the state features (--config state_keys)".into())
    })?;
    relative_stats(ds, window, stats)?;
    Ok(Some(off))
}

/// What the policy is trained on, as checkpoints keep it: cameras, features, instruction,
/// crop camera and the source image size (of the first dataset `ds`).
fn data_spec(
    ds: &LeRobotDataset,
    config: &TrainConfig,
    cameras: &[String],
    state_keys: &[String],
    relative_position_offset: Option<usize>,
) -> Result<DataSpec> {
    let crop_camera = if config.crop_camera.is_empty() {
        0
    } else {
        let wanted = ds.resolve_camera(&config.crop_camera);
        cameras.iter().position(|c| Some(c) == wanted.as_ref()).ok_or_else(|| {
            TrainError::Usage(format!(
                "crop camera `{}` is not one of the policy cameras {cameras:?}",
                config.crop_camera
            ))
        })?
    };
    let instruction = match config.stage {
        Stage::Pretrain if config.use_future => InstructionMode::Future,
        Stage::Pretrain => InstructionMode::None,
        Stage::Finetune => config.instruction,
    };
    Ok(DataSpec {
        cameras: cameras.to_vec(),
        state_keys: state_keys.to_vec(),
        action_key: config.action_key.clone(),
        fps: ds.info.fps as f64,
        task: sim_task(ds),
        instruction,
        crop_camera,
        crop_expand: config.crop_expand,
        future_offset: config.future_offset,
        source_size: Some(camera_size(ds, &cameras[0])?),
        relative_position_offset,
        text_encoder: None, // set once the encoder is open (TrainData::open)
    })
}

/// Fine-tuning on crops with box files: one file per dataset.
fn check_box_files(config: &TrainConfig, datasets: usize, crop: bool) -> Result<()> {
    if crop && !config.boxes.is_empty() && config.boxes.len() != datasets {
        return Err(TrainError::Usage(format!(
            "{} box files for {datasets} datasets: give one --boxes per --dataset, in the same order",
            config.boxes.len(),
        )));
    }
    Ok(())
}

/// Refuses a dataset whose action or proprioception width differs from the first's.
fn check_dims(plan: &MixPlan, path: &Path, ds: &LeRobotDataset) -> Result<()> {
    let sampler = WindowSampler::new(ds, plan.window.clone())
        .map_err(|e| TrainError::Usage(format!("{}: {e}", path.display())))?;
    let (action_dim, proprio_dim) = plan.dims;
    if (sampler.action_dim(), sampler.state_dim()) != plan.dims {
        return Err(TrainError::Usage(format!(
            "{}: actions/proprioception are {}/{}-dimensional, {} has {action_dim}/{proprio_dim}",
            path.display(),
            sampler.action_dim(),
            sampler.state_dim(),
            plan.first.display()
        )));
    }
    Ok(())
}

/// For each policy camera, its index among the dataset's cameras (the order of its per-camera
/// target boxes); an error names a missing camera.
fn camera_indices(plan: &MixPlan, path: &Path, ds: &LeRobotDataset) -> Result<Vec<usize>> {
    let all = camera_features(ds);
    plan.cameras
        .iter()
        .map(|c| {
            all.iter().position(|a| a == c).ok_or_else(|| {
                TrainError::Usage(format!(
                    "{}: has no camera `{c}` (it has {all:?})",
                    path.display()
                ))
            })
        })
        .collect()
}

/// Pre-training with flows: the dataset's flow sidecar and, for each policy camera, its index
/// among the sidecar's cameras. Otherwise no flows.
fn open_flows(
    plan: &MixPlan,
    path: &Path,
    ds: &LeRobotDataset,
    flow_frames: &mut Option<usize>,
) -> Result<(Option<FlowSidecar>, Vec<Option<usize>>)> {
    let config = plan.config;
    if !(config.stage == Stage::Pretrain && config.use_flows) {
        return Ok((None, vec![None; plan.cameras.len()]));
    }
    let f = FlowSidecar::open(path).map_err(|e| {
        TrainError::Usage(format!("{e} (pre-training needs point flows: run `vip flows --dataset {}` first, or pass --no-flows)", path.display()))
    })?;
    // A half-done extraction (killed, or one shard of several) must not quietly pre-train on
    // the episodes that happen to have flows.
    let missing = missing_episodes(ds);
    if !missing.is_empty() {
        return Err(TrainError::Usage(format!(
            "{}: {} of {} episodes have no flows yet (first: episode {}); finish them with `vip flows --dataset {}`",
            path.display(),
            missing.len(),
            ds.episodes.len(),
            missing[0],
            path.display()
        )));
    }
    let s = f.meta.config.time_samples;
    if flow_frames.is_some_and(|k| k != s) {
        return Err(TrainError::Usage(format!(
            "{}: flows have {s} time samples, the first dataset's differ",
            path.display()
        )));
    }
    *flow_frames = Some(s);
    let flow_camera =
        plan.cameras.iter().map(|c| f.meta.cameras.iter().position(|m| m == c)).collect();
    Ok((Some(f), flow_camera))
}

/// The rows samples are drawn from: with flows, those with a usable clip on some policy
/// camera; without the idle ones when `skip_idle`. An error when none is left.
fn training_rows(
    plan: &MixPlan,
    path: &Path,
    ds: &LeRobotDataset,
    flows: Option<&FlowSidecar>,
    flow_camera: &[Option<usize>],
) -> Result<Vec<usize>> {
    let rows: Vec<usize> = match flows {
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
    let config = plan.config;
    let rows = if config.skip_idle { drop_idle_rows(ds, &config.action_key, rows) } else { rows };
    let kept = kept_episodes(ds.episodes.len(), config.episode_fraction);
    let rows: Vec<usize> = rows.into_iter().filter(|&r| ds.episode_of(r) < kept).collect();
    if rows.is_empty() {
        return Err(TrainError::Usage(format!(
            "{}: no usable training rows (every flow clip of the policy cameras is static or unusable)",
            path.display()
        )));
    }
    Ok(rows)
}

/// How many of a dataset's `episodes` a run with `episode_fraction` trains on: ⌈f · E⌉, at
/// least one (a product that misses an integer by rounding, like 0.1 · 70, counts as it).
fn kept_episodes(episodes: usize, fraction: f64) -> usize {
    ((fraction * episodes as f64 - 1e-9).ceil() as usize).clamp(1, episodes.max(1))
}

/// Fine-tuning on crops: the target boxes of dataset `i` from its box file, when one is given;
/// an error when the dataset has neither a box file nor the `box_key` feature.
fn box_table(
    plan: &MixPlan,
    i: usize,
    path: &Path,
    ds: &LeRobotDataset,
) -> Result<Option<BoxTable>> {
    let config = plan.config;
    let table = match config.boxes.get(i) {
        Some(file) if plan.crop => {
            Some(BoxTable::build(ds, plan.cameras, &read_box_file(file)?, file)?)
        }
        _ => None,
    };
    if plan.crop && table.is_none() && ds.vector(&config.box_key).is_none() {
        return Err(TrainError::Usage(format!(
            "{}: no `{}` feature with target boxes for the crop instruction: pass a box file (--boxes, e.g. from `vip boxes --detector`), or use --instruction future|none",
            path.display(),
            config.box_key
        )));
    }
    Ok(table)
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
pub(crate) fn resolve_cameras(
    ds: &LeRobotDataset,
    wanted: &[String],
    n: usize,
) -> Result<Vec<String>> {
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

/// Mean/std normalisation of the action and the concatenated state features, from the
/// dataset's `meta/stats.json`: a dataset without it (or without statistics of one of these
/// features) is refused rather than trained on raw values.
fn norm_stats(ds: &LeRobotDataset, window: &WindowConfig) -> Result<NormStats> {
    let normalizer = |key: &str| -> Result<Normalizer> {
        let (_, dim) =
            ds.vector(key).ok_or_else(|| TrainError::Usage(format!("no feature `{key}`")))?;
        let stats = ds.feature_stats(key)?;
        Normalizer::from_stats(stats, dim, NormMode::MeanStd).map_err(|e| {
            TrainError::Usage(format!(
                "{}: feature '{key}': {e}",
                ds.root.join("meta/stats.json").display()
            ))
        })
    };
    let a = normalizer(&window.action_key)?;
    let mut stats = NormStats {
        action_mean: a.shift,
        action_std: a.scale,
        proprio_mean: vec![],
        proprio_std: vec![],
    };
    for key in &window.state_keys {
        let n = normalizer(key)?;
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
    if ad < 3 || ed < 3 {
        return Err(TrainError::Usage(format!(
            "{}: relative actions need a position (3 values) first in `{}` ({ad} values) and `observation.ee_pose` ({ed} values)",
            ds.root.display(),
            window.action_key
        )));
    }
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

#[cfg(test)]
mod tests {
    use super::kept_episodes;

    #[test]
    fn a_fraction_keeps_the_first_ceil_of_the_episodes() {
        assert_eq!(kept_episodes(50, 0.1), 5);
        assert_eq!(kept_episodes(70, 0.1), 7);
        assert_eq!(kept_episodes(100, 0.5), 50);
        assert_eq!(kept_episodes(3, 0.5), 2);
        assert_eq!(kept_episodes(3, 0.01), 1);
        assert_eq!(kept_episodes(3, 1.0), 3);
    }
}
