//! `vip collect`: scripted-expert demonstrations from the simulator, written as a LeRobot
//! v3.0 dataset. Workers (one simulator and camera rig each, on their own thread) run
//! episodes in parallel; one writer thread puts them on disk in episode order, so the
//! dataset is the same whatever the number of workers.
//!
//! Besides the cameras, state and actions, every frame carries the simulator's ground
//! truth that later stages need: the sub-task stage, the current target cube and its box in
//! each camera (from segmentation), all cube poses and all camera poses.
//!
//! `pretrain_mix` goes through the same writer with the same features: its 2–5 objects fill
//! the five cube slots (absent ones are zero poses), the target slot is `sim.target_object`
//! and the stage is always 0.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use crossbeam_channel::bounded;
use vip_core::thread::{catch, join_all};
use vip_data::info::{DatasetInfo, COLLECT_KEY, SIM_TASK_KEY};
use vip_data::{DatasetWriter, EpisodeRecord, Storage, WriterOptions};
use vip_sim::camera::{validate_image_size, CameraRig, RenderOptions};
use vip_sim::env::{TabletopEnv, CONTROL_HZ};
use vip_sim::expert::Expert;
use vip_sim::task::TaskKind;

use crate::observe::sim_features;
use crate::record::EpisodeRecorder;
use crate::{CollectError, Result};

/// What to collect.
#[derive(Debug, Clone)]
pub struct CollectConfig {
    /// Task.
    pub task: TaskKind,
    /// Episodes attempted; episode k uses seed `seed + k`.
    pub episodes: usize,
    /// First seed.
    pub seed: u64,
    /// Camera image size (width, height).
    pub image_size: (usize, usize),
    /// Camera storage.
    pub storage: Storage,
    /// Parallel simulators.
    pub workers: usize,
    /// Output dataset folder (must not exist).
    pub out: PathBuf,
    /// Seconds the expert keeps going after the task succeeds (within the task's step
    /// limit), so that demonstrations show the whole release and retreat and not only its
    /// first steps: success is declared the moment the fingers let go.
    pub tail_seconds: f64,
}

/// Default [`CollectConfig::tail_seconds`]: covers the expert's opening ramp (at most 0.4 s)
/// and the start of its retreat, so action chunks at the release are complete.
pub const DEFAULT_TAIL_SECONDS: f64 = 0.5;

impl CollectConfig {
    /// `episodes` episodes of `task` into `out` with `vip collect`'s defaults: seeds from 0,
    /// 154x112 H.264 video, the default tail, one simulator.
    pub fn new(task: TaskKind, episodes: usize, out: impl Into<PathBuf>) -> Self {
        Self {
            task,
            episodes,
            seed: 0,
            image_size: (154, 112),
            storage: Storage::Video(vip_data::media::VideoCodec::H264),
            workers: 1,
            out: out.into(),
            tail_seconds: DEFAULT_TAIL_SECONDS,
        }
    }
}

impl CollectConfig {
    /// What decides the dataset's content (not the number of workers), as recorded in
    /// `meta/info.json` under [`COLLECT_KEY`].
    fn settings(&self) -> serde_json::Value {
        serde_json::json!({
            "task": self.task.name(),
            "episodes": self.episodes,
            "seed": self.seed,
            "image_size": [self.image_size.0, self.image_size.1],
            "storage": format!("{:?}", self.storage),
            "tail_seconds": self.tail_seconds,
        })
    }
}

/// The summary of a dataset at `cfg.out` that this collection, with the same settings, has
/// already written (run again after it finished, or killed after publishing); `None` if there is
/// none (then the writer refuses an existing folder).
fn already_collected(cfg: &CollectConfig, settings: &serde_json::Value) -> Option<CollectSummary> {
    let text = std::fs::read(cfg.out.join("meta/info.json")).ok()?;
    let info: DatasetInfo = serde_json::from_slice(&text).ok()?;
    let done = info.extra.get(COLLECT_KEY)?;
    if done.get("settings")? != settings {
        return None;
    }
    Some(CollectSummary {
        dataset: cfg.out.display().to_string(),
        task: cfg.task.to_string(),
        episodes: info.total_episodes,
        frames: info.total_frames,
        failed_seeds: serde_json::from_value(done.get("failed_seeds")?.clone()).ok()?,
        seconds: 0.0,
    })
}

/// What a collection produced.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CollectSummary {
    /// Dataset folder.
    pub dataset: String,
    /// Task.
    pub task: String,
    /// Episodes written.
    pub episodes: usize,
    /// Frames written.
    pub frames: usize,
    /// Seeds whose expert episode failed (not written).
    pub failed_seeds: Vec<u64>,
    /// Wall time (s).
    pub seconds: f64,
}

/// Runs one expert episode with cameras, returning its record and whether it succeeded.
fn record_episode(
    env: &mut TabletopEnv,
    rig: &mut CameraRig,
    seed: u64,
    tail_steps: usize,
) -> Result<(EpisodeRecord, bool)> {
    let layout = env.reset(seed);
    let mut expert = Expert::new(env, seed);
    let mut rec = EpisodeRecorder::new();
    let mut tail_left = tail_steps;
    loop {
        if env.done() {
            // After success the expert keeps going for the tail, within the step limit.
            if !env.success() || tail_left == 0 || env.steps() >= env.task().max_steps() {
                break;
            }
            tail_left -= 1;
        }
        let frames = rig.render(env)?;
        let action = expert.act(env);
        let stage = expert.stage().min(layout.instruction.on_top.map_or(0, |_| 1));
        rec.step(env, &frames, stage, &action)?;
    }
    Ok((rec.finish(layout.text()), env.success()))
}

/// The settings of a simulator dataset of `task` at `w` x `h`: its features, rate, robot name
/// and the simulator task in `meta/info.json` (what evaluation and flows read back).
pub fn writer_options(task: TaskKind, w: usize, h: usize, storage: Storage) -> WriterOptions {
    let mut options =
        WriterOptions::new(CONTROL_HZ as u32, "vip_sim_panda", sim_features(w, h), storage);
    options.extra_info.insert(SIM_TASK_KEY.into(), task.name().into());
    options
}

/// Collects a dataset; `progress(done, total)` is called after each episode is written.
pub fn collect(cfg: &CollectConfig, progress: impl Fn(usize, usize)) -> Result<CollectSummary> {
    let t0 = std::time::Instant::now();
    let (w, h) = cfg.image_size;
    validate_image_size(w, h)?;
    if cfg.episodes == 0 {
        return Err(CollectError::Usage("--episodes must be at least 1".into()));
    }
    if !(cfg.tail_seconds.is_finite() && cfg.tail_seconds >= 0.0) {
        return Err(CollectError::Usage(format!(
            "--tail-seconds must be a number of seconds, 0 or more (got {})",
            cfg.tail_seconds
        )));
    }
    let settings = cfg.settings();
    if let Some(done) = already_collected(cfg, &settings) {
        return Ok(done);
    }
    let mut writer = DatasetWriter::create(&cfg.out, writer_options(cfg.task, w, h, cfg.storage))?;
    let workers = cfg.workers.clamp(1, cfg.episodes);
    let next = Arc::new(AtomicUsize::new(0));
    let abort = Arc::new(AtomicBool::new(false));
    let (tx, rx) = bounded::<Result<(usize, EpisodeRecord, bool)>>(workers);
    let mut handles = Vec::new();
    for _ in 0..workers {
        let (tx, next, abort, cfg) = (tx.clone(), next.clone(), abort.clone(), cfg.clone());
        handles.push(std::thread::spawn(move || {
            let setup = || -> Result<(TabletopEnv, CameraRig)> {
                let options = RenderOptions { depth: false, segmentation: true };
                Ok(CameraRig::with_scene(cfg.task, w, h, options)?)
            };
            let panicked = |what: String, m: String| {
                CollectError::Usage(format!(
                    "{what}: the simulator panicked ({m}); nothing written"
                ))
            };
            let set_up = catch(setup).unwrap_or_else(|m| Err(panicked("setting up".into(), m)));
            let (mut env, mut rig) = match set_up {
                Ok(x) => x,
                Err(e) => {
                    let _ = tx.send(Err(e));
                    return;
                }
            };
            loop {
                let k = next.fetch_add(1, Ordering::Relaxed);
                if k >= cfg.episodes || abort.load(Ordering::Relaxed) {
                    break;
                }
                let seed = cfg.seed + k as u64;
                let tail = (cfg.tail_seconds * CONTROL_HZ).round() as usize;
                let r = catch(|| {
                    #[cfg(test)]
                    if seed == tests::PANIC_AT_SEED.load(Ordering::Relaxed) {
                        panic!("injected by the test");
                    }
                    record_episode(&mut env, &mut rig, seed, tail)
                })
                .unwrap_or_else(|m| Err(panicked(format!("episode seed {seed}"), m)))
                .map(|(rec, ok)| (k, rec, ok));
                let failed = r.is_err();
                // After a panic the simulator may be half updated: this worker stops.
                if tx.send(r).is_err() || failed {
                    break;
                }
            }
        }));
    }
    drop(tx);
    let mut pending: BTreeMap<usize, (EpisodeRecord, bool)> = BTreeMap::new();
    let mut next_to_write = 0;
    let mut failed = Vec::new();
    let mut frames = 0;
    let mut result: Result<()> = Ok(());
    for msg in rx.iter() {
        match msg {
            Ok((k, rec, ok)) => {
                pending.insert(k, (rec, ok));
                while let Some((rec, ok)) = pending.remove(&next_to_write) {
                    if ok {
                        frames += rec.length;
                        if let Err(e) = writer.add_episode(&rec) {
                            result = Err(e.into());
                        }
                    } else {
                        failed.push(cfg.seed + next_to_write as u64);
                    }
                    next_to_write += 1;
                    progress(next_to_write, cfg.episodes);
                }
            }
            Err(e) => result = Err(e),
        }
        if result.is_err() {
            abort.store(true, Ordering::Relaxed);
            break;
        }
    }
    drop(rx);
    let joined = join_all(handles);
    result?;
    joined.map_err(|m| {
        CollectError::Usage(format!("a collect worker panicked ({m}); nothing written"))
    })?;
    if next_to_write != cfg.episodes {
        return Err(CollectError::Usage(format!(
            "only {next_to_write} of {} episodes came back from the workers; nothing written",
            cfg.episodes
        )));
    }
    let episodes = writer.num_episodes();
    if episodes == 0 {
        return Err(CollectError::Usage(format!(
            "every expert episode failed (seeds {failed:?}); nothing written"
        )));
    }
    writer.set_info(
        COLLECT_KEY,
        serde_json::json!({ "settings": settings, "failed_seeds": failed.clone() }),
    );
    let root = writer.finish()?;
    Ok(CollectSummary {
        dataset: root.display().to_string(),
        task: cfg.task.to_string(),
        episodes,
        frames,
        failed_seeds: failed,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicU64, Ordering};

    use super::*;

    /// The seed whose episode panics inside its worker (test builds only).
    pub(super) static PANIC_AT_SEED: AtomicU64 = AtomicU64::new(u64::MAX);

    #[test]
    fn a_panicking_worker_fails_the_collection_and_publishes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("ds");
        let mut cfg = CollectConfig::new(TaskKind::MoveBox, 3, out.clone());
        cfg.image_size = (32, 24);
        cfg.storage = Storage::Image;
        cfg.workers = 2;
        cfg.seed = 40;
        PANIC_AT_SEED.store(41, Ordering::Relaxed);
        let err = collect(&cfg, |_, _| {}).unwrap_err().to_string();
        PANIC_AT_SEED.store(u64::MAX, Ordering::Relaxed);
        assert!(err.contains("episode seed 41") && err.contains("panicked"), "{err}");
        assert!(!err.contains('\n'), "one line: {err}");
        assert!(!out.exists(), "a short dataset was published");
    }
}
