//! Seeded evaluation episodes in the simulator: one simulator per worker thread, the policy
//! on the calling thread answering the workers' requests in batches.
//!
//! Episode `k` uses seed `seed + k` (the default first seed, 100 000, is far from the seeds
//! `vip collect` uses for training data). A worker renders the policy cameras, builds the
//! instruction (the target's crop from the segmentation, the expert's future frame, or
//! nothing), asks for an action chunk, executes it (whole, or part with `execute_steps`, or
//! ACT-style temporal ensembling), and re-plans. For multi-stage tasks the crop follows the
//! stage the policy predicts (VIRT's stage head), or the simulator's ground truth for
//! policies without one.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::{bounded, unbounded, Receiver, Sender};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use vip_collect::observe::{
    action_vector, camera_index, state_feature, target_boxes, STATE_FEATURES,
};
use vip_data::media::{Mp4Writer, RgbImage};
use vip_nn::checkpoint::{DataSpec, InstructionMode};
use vip_nn::preprocess::{expand_box, ImageRef, InstructionInput};
use vip_nn::runner::{PolicyBackend, RunnerInput, RunnerOutput};
use vip_sim::camera::{CameraRig, RenderOptions};
use vip_sim::env::{Action, TabletopEnv, CONTROL_HZ};
use vip_sim::expert::Expert;
use vip_sim::perturb::Perturbation;
use vip_sim::scene::CAMERA_NAMES;
use vip_sim::task::{in_container, TaskKind};

use crate::error::{EvalError, Result};
use crate::stats::wilson_interval;

/// Default first evaluation seed (training data from `vip collect` starts at 0).
pub const DEFAULT_EVAL_SEED: u64 = 100_000;

/// What to evaluate and how.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// Task.
    pub task: TaskKind,
    /// Episodes.
    pub episodes: usize,
    /// Seed of episode 0.
    pub seed: u64,
    /// Instruction (default: what the checkpoint was trained with).
    pub instruction: Option<InstructionMode>,
    /// Image perturbation applied to every camera image the policy sees.
    pub perturb: Perturbation,
    /// Parallel simulators.
    pub workers: usize,
    /// Write an MP4 of every `video_every`-th episode (0: none) into `out_dir/videos/`.
    pub video_every: usize,
    /// Folder for videos (required when `video_every > 0`).
    pub out_dir: Option<PathBuf>,
    /// ACT-style temporal ensembling: re-plan every step, average the overlapping chunks.
    pub ensemble: bool,
    /// Steps of each chunk executed before re-planning (default: the whole chunk).
    pub execute_steps: Option<usize>,
    /// Evaluate a checkpoint on a task it was not trained for.
    pub allow_task_mismatch: bool,
    /// Switch crops by the simulator's ground-truth stage even when the policy predicts one.
    pub oracle_stage: bool,
    /// How predicted gripper openings become commands.
    pub gripper: GripperMode,
}

/// How predicted gripper openings become commands (end-effector policies).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GripperMode {
    /// [`GripperLatch`]: close when the prediction falls clearly below the fingers' measured
    /// opening, open when it rises clearly above; closed is a firm 0, open follows the
    /// prediction.
    #[default]
    Latch,
    /// Open fully above [`GRIPPER_THRESHOLD`], close below it.
    Binary,
    /// The predicted opening as is.
    Continuous,
}

impl std::str::FromStr for GripperMode {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "latch" => Ok(Self::Latch),
            "binary" => Ok(Self::Binary),
            "continuous" => Ok(Self::Continuous),
            other => {
                Err(format!("unknown gripper mode `{other}`: expected latch, binary or continuous"))
            }
        }
    }
}

/// A prediction this far (m) below / above the measured finger opening is an intent to close /
/// open. Larger than the policies' gripper error on held-out demonstrations (about 4 mm),
/// smaller than the first steps of the expert's closing and opening ramps.
pub const GRIPPER_INTENT_MARGIN: f64 = 0.008;

/// Open/closed state of [`GripperMode::Latch`].
///
/// A demonstration closes the gripper with a ramp, so its first commanded steps are only a
/// little below the current opening. A fixed threshold (binary mode) turns those steps back
/// into "open", the fingers do not move, the policy sees the same state and predicts the
/// same start of the ramp: it waits at the cube forever. Comparing the prediction with the
/// measured opening reads the ramp's direction instead, and latching keeps the grasp firm.
#[derive(Debug, Clone, Copy, Default)]
pub struct GripperLatch {
    closed: bool,
}

impl GripperLatch {
    /// The command for a predicted opening given the measured one (both m).
    pub fn command(&mut self, predicted: f64, measured: f64) -> f64 {
        if predicted < measured - GRIPPER_INTENT_MARGIN {
            self.closed = true;
        } else if predicted > measured + GRIPPER_INTENT_MARGIN {
            self.closed = false;
        }
        if self.closed {
            0.0
        } else {
            predicted.max(measured)
        }
    }
}

impl EvalConfig {
    /// `episodes` episodes of `task` with every other setting at its default.
    pub fn new(task: TaskKind, episodes: usize) -> Self {
        Self {
            task,
            episodes,
            seed: DEFAULT_EVAL_SEED,
            instruction: None,
            perturb: Perturbation::None,
            workers: 1,
            video_every: 0,
            out_dir: None,
            ensemble: false,
            execute_steps: None,
            allow_task_mismatch: false,
            oracle_stage: false,
            gripper: GripperMode::default(),
        }
    }
}

/// One episode's outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeResult {
    /// Episode index.
    pub episode: usize,
    /// Its seed.
    pub seed: u64,
    /// Task predicate met.
    pub success: bool,
    /// Staged reward at the end.
    pub reward: u32,
    /// Control steps run.
    pub length: usize,
    /// Policy calls.
    pub inferences: usize,
    /// Times the instruction crop moved to another object.
    pub stage_switches: usize,
    /// Final position of the (first) target object: a fingerprint of the whole trajectory.
    pub final_target_pos: [f64; 3],
    /// Video of the episode, if recorded.
    pub video: Option<String>,
}

/// What `vip eval` reports.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// Task.
    pub task: String,
    /// Policy kind.
    pub policy: String,
    /// Instruction used.
    pub instruction: InstructionMode,
    /// Perturbation used.
    pub perturbation: Perturbation,
    /// Seed of episode 0.
    pub seed: u64,
    /// Episodes run.
    pub episodes: usize,
    /// Successful episodes.
    pub successes: usize,
    /// `successes / episodes`.
    pub success_rate: f64,
    /// 95 % Wilson interval of the success rate.
    pub success_ci95: (f64, f64),
    /// Mean final staged reward divided by the task's maximum.
    pub mean_reward: f64,
    /// Mean episode length (control steps).
    pub mean_length: f64,
    /// Policy calls per second at batch 1 (one request, on this machine).
    pub inference_hz: f64,
    /// Control steps per second per simulator, end to end (render + policy + physics).
    pub control_hz: f64,
    /// Parallel simulators.
    pub workers: usize,
    /// Wall seconds.
    pub seconds: f64,
    /// Every episode.
    pub results: Vec<EpisodeResult>,
}

/// An inference request as it travels between threads.
struct Request {
    cameras: Vec<Vec<u8>>,
    size: (usize, usize),
    proprio: Vec<f32>,
    instruction: OwnedInstruction,
}

#[derive(Clone)]
enum OwnedInstruction {
    Crop { camera: usize, bbox: [f32; 4], expand: f32 },
    Image { rgb: Vec<u8>, bbox: [f32; 4] },
    Blank,
}

impl Request {
    fn input(&self) -> RunnerInput<'_> {
        let (w, h) = self.size;
        fn img(rgb: &[u8], (width, height): (usize, usize)) -> ImageRef<'_> {
            ImageRef { rgb, width, height }
        }
        let cameras: Vec<ImageRef> = self.cameras.iter().map(|c| img(c, (w, h))).collect();
        let instruction = match &self.instruction {
            OwnedInstruction::Crop { camera, bbox, expand } => {
                InstructionInput::Crop { image: cameras[*camera], bbox: *bbox, expand: *expand }
            }
            OwnedInstruction::Image { rgb, bbox } => {
                InstructionInput::Image { image: img(rgb, (w, h)), bbox: *bbox }
            }
            OwnedInstruction::Blank => InstructionInput::Blank,
        };
        RunnerInput { cameras, proprio: self.proprio.clone(), instruction }
    }
}

enum ToPolicy {
    Infer(usize, Request),
    Done(std::result::Result<EpisodeResult, EvalError>),
}

/// How the simulator is fed to this policy: cameras, state, actions, instruction.
#[derive(Debug, Clone)]
struct Plumbing {
    cameras: Vec<usize>,
    size: (usize, usize),
    state_keys: Vec<String>,
    end_effector: bool,
    instruction: InstructionMode,
    crop_camera: usize,
    crop_expand: f32,
    future_offset: usize,
    history: usize,
    chunk: usize,
    action_dim: usize,
    has_stage_head: bool,
}

fn plumbing(backend: &dyn PolicyBackend, cfg: &EvalConfig) -> Result<Plumbing> {
    let spec: &DataSpec = backend.spec();
    let io = backend.io();
    if let Some(task) = &spec.task {
        if task != cfg.task.name() && !cfg.allow_task_mismatch {
            return Err(EvalError::Usage(format!(
                "the checkpoint was trained on `{task}`, not `{}`: evaluate it with --task {task} (or pass --allow-task-mismatch)",
                cfg.task.name()
            )));
        }
    }
    let cameras = spec
        .cameras
        .iter()
        .map(|c| {
            camera_index(c).ok_or_else(|| {
                EvalError::Usage(format!(
                    "the checkpoint's camera `{c}` is not a simulator camera ({}); it was trained on another camera set",
                    CAMERA_NAMES.join(", ")
                ))
            })
        })
        .collect::<Result<Vec<_>>>()?;
    if cameras.len() != io.cameras {
        return Err(EvalError::Usage(format!(
            "checkpoint lists {} cameras but the policy takes {}",
            cameras.len(),
            io.cameras
        )));
    }
    for k in &spec.state_keys {
        if !STATE_FEATURES.contains(&k.as_str()) {
            return Err(EvalError::Usage(format!(
                "the checkpoint's state feature `{k}` is not one the simulator provides (observation.state, observation.ee_pose)"
            )));
        }
    }
    let end_effector = match spec.action_key.as_str() {
        "action" => true,
        "action.joint" => false,
        other => {
            return Err(EvalError::Usage(format!(
            "the checkpoint's action `{other}` is not a simulator action (action, action.joint)"
        )))
        }
    };
    if io.action_dim != 8 {
        return Err(EvalError::Usage(format!(
            "the policy predicts {}-d actions; the simulator takes 8",
            io.action_dim
        )));
    }
    Ok(Plumbing {
        cameras,
        size: spec.source_size.unwrap_or((io.image_width, io.image_height)),
        state_keys: spec.state_keys.clone(),
        end_effector,
        instruction: cfg.instruction.unwrap_or(spec.instruction),
        crop_camera: spec.crop_camera,
        crop_expand: spec.crop_expand,
        future_offset: spec.future_offset,
        history: io.history,
        chunk: io.chunk,
        action_dim: io.action_dim,
        has_stage_head: backend.kind() == "virt" && !cfg.oracle_stage,
    })
}

/// Runs the episodes; `progress(done, total)` after each.
pub fn evaluate(
    backend: &dyn PolicyBackend,
    cfg: &EvalConfig,
    progress: &dyn Fn(usize, usize),
) -> Result<EvalReport> {
    if cfg.episodes == 0 {
        return Err(EvalError::Usage("--episodes must be at least 1".into()));
    }
    if cfg.video_every > 0 && cfg.out_dir.is_none() {
        return Err(EvalError::Usage("videos need an output folder (--out)".into()));
    }
    let plumbing = Arc::new(plumbing(backend, cfg)?);
    if let Some(dir) = &cfg.out_dir {
        std::fs::create_dir_all(dir.join("videos")).map_err(|e| EvalError::io(dir, e))?;
    }
    let t0 = Instant::now();
    let workers = cfg.workers.clamp(1, cfg.episodes);
    let next = Arc::new(AtomicUsize::new(0));
    let abort = Arc::new(AtomicBool::new(false));
    let (to_policy, from_workers) = unbounded::<ToPolicy>();
    let mut replies: Vec<Sender<std::result::Result<RunnerOutput, String>>> = Vec::new();
    let mut handles = Vec::new();
    for w in 0..workers {
        let (tx, rx) = bounded(1);
        replies.push(tx);
        let (to_policy, next, abort, cfg, plumbing) =
            (to_policy.clone(), next.clone(), abort.clone(), cfg.clone(), plumbing.clone());
        handles.push(std::thread::spawn(move || {
            worker(w, &cfg, &plumbing, &next, &abort, &to_policy, &rx)
        }));
    }
    drop(to_policy);
    let mut results = Vec::new();
    let mut first_error = None;
    let mut sample: Option<Request> = None;
    while let Ok(msg) = from_workers.recv() {
        let mut batch = Vec::new();
        let mut handle = |msg: ToPolicy, batch: &mut Vec<(usize, Request)>| match msg {
            ToPolicy::Infer(w, r) => batch.push((w, r)),
            ToPolicy::Done(Ok(r)) => {
                results.push(r);
                progress(results.len(), cfg.episodes);
            }
            ToPolicy::Done(Err(e)) => {
                abort.store(true, Ordering::Relaxed);
                first_error.get_or_insert(e);
            }
        };
        handle(msg, &mut batch);
        while let Ok(more) = from_workers.try_recv() {
            handle(more, &mut batch);
        }
        if batch.is_empty() {
            continue;
        }
        let inputs: Vec<RunnerInput> = batch.iter().map(|(_, r)| r.input()).collect();
        match backend.infer(&inputs) {
            Ok(outputs) => {
                for ((w, _), out) in batch.iter().zip(outputs) {
                    let _ = replies[*w].send(Ok(out));
                }
            }
            Err(e) => {
                abort.store(true, Ordering::Relaxed);
                for (w, _) in &batch {
                    let _ = replies[*w].send(Err(e.to_string()));
                }
            }
        }
        drop(inputs);
        if sample.is_none() {
            sample = batch.pop().map(|(_, r)| r);
        }
    }
    for h in handles {
        let _ = h.join();
    }
    if let Some(e) = first_error {
        return Err(e);
    }
    let seconds = t0.elapsed().as_secs_f64();
    results.sort_by_key(|r| r.episode);
    let inference_hz = match &sample {
        Some(r) => inference_hz(backend, r)?,
        None => f64::NAN,
    };
    let n = results.len();
    let successes = results.iter().filter(|r| r.success).count();
    let steps: usize = results.iter().map(|r| r.length).sum();
    Ok(EvalReport {
        task: cfg.task.name().to_string(),
        policy: backend.kind().to_string(),
        instruction: plumbing.instruction,
        perturbation: cfg.perturb,
        seed: cfg.seed,
        episodes: n,
        successes,
        success_rate: successes as f64 / n as f64,
        success_ci95: wilson_interval(successes, n),
        mean_reward: results.iter().map(|r| r.reward as f64).sum::<f64>()
            / (n as f64 * cfg.task.max_reward() as f64),
        mean_length: steps as f64 / n as f64,
        inference_hz,
        control_hz: steps as f64 / (seconds * workers as f64),
        workers,
        seconds,
        results,
    })
}

/// Policy calls per second at batch 1 (median of 10 after a warm-up).
fn inference_hz(backend: &dyn PolicyBackend, r: &Request) -> Result<f64> {
    let input = [r.input()];
    backend.infer(&input)?;
    let mut times: Vec<f64> = (0..10)
        .map(|_| {
            let t = Instant::now();
            backend.infer(&input).map(|_| t.elapsed().as_secs_f64())
        })
        .collect::<std::result::Result<_, _>>()?;
    times.sort_by(|a, b| a.total_cmp(b));
    Ok(1.0 / times[times.len() / 2])
}

fn worker(
    w: usize,
    cfg: &EvalConfig,
    p: &Plumbing,
    next: &AtomicUsize,
    abort: &AtomicBool,
    to_policy: &Sender<ToPolicy>,
    replies: &Receiver<std::result::Result<RunnerOutput, String>>,
) {
    let (width, height) = p.size;
    let setup = || -> Result<(TabletopEnv, CameraRig)> {
        let mut env = TabletopEnv::with_offscreen(cfg.task, (width.max(640), height.max(480)))?;
        let rig = CameraRig::new(
            &mut env,
            width,
            height,
            RenderOptions { depth: false, segmentation: true },
        )?;
        Ok((env, rig))
    };
    let (mut env, mut rig) = match setup() {
        Ok(x) => x,
        Err(e) => {
            let _ = to_policy.send(ToPolicy::Done(Err(e)));
            return;
        }
    };
    loop {
        let k = next.fetch_add(1, Ordering::Relaxed);
        if k >= cfg.episodes || abort.load(Ordering::Relaxed) {
            break;
        }
        let r = run_episode(w, k, cfg, p, &mut env, &mut rig, to_policy, replies);
        let failed = r.is_err();
        if to_policy.send(ToPolicy::Done(r)).is_err() || failed {
            break;
        }
    }
}

fn state_vector(env: &TabletopEnv, keys: &[String]) -> Vec<f32> {
    let s = env.robot_state();
    keys.iter().flat_map(|k| state_feature(&s, k).expect("checked in plumbing")).collect()
}

/// Frames of the crop camera along the expert's episode of this seed (the "future" oracle).
fn expert_future_frames(
    p: &Plumbing,
    env: &mut TabletopEnv,
    rig: &mut CameraRig,
    seed: u64,
) -> Result<Vec<Vec<u8>>> {
    env.reset(seed);
    let mut expert = Expert::new(env, seed);
    let cam = p.cameras[p.crop_camera];
    let mut frames = Vec::new();
    while !env.done() {
        frames.push(rig.render_camera(env, cam)?.rgb);
        let a = expert.act(env);
        env.step(&a)?;
    }
    frames.push(rig.render_camera(env, cam)?.rgb);
    Ok(frames)
}

#[allow(clippy::too_many_arguments)]
fn run_episode(
    w: usize,
    k: usize,
    cfg: &EvalConfig,
    p: &Plumbing,
    env: &mut TabletopEnv,
    rig: &mut CameraRig,
    to_policy: &Sender<ToPolicy>,
    replies: &Receiver<std::result::Result<RunnerOutput, String>>,
) -> Result<EpisodeResult> {
    let seed = cfg.seed + k as u64;
    let future = match p.instruction {
        InstructionMode::Future => Some(expert_future_frames(p, env, rig, seed)?),
        _ => None,
    };
    let layout = env.reset(seed);
    let (width, height) = p.size;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_0F_E7A1);
    let record = cfg.video_every > 0 && k % cfg.video_every == 0;
    let mut video = None;
    let video_path = cfg.out_dir.as_ref().map(|d| {
        d.join("videos").join(format!("{}_episode{:04}_seed{seed}.mp4", cfg.task.name(), k))
    });
    let first = state_vector(env, &p.state_keys);
    let mut history: Vec<Vec<f32>> = vec![first; p.history];
    let mut stage = 0usize;
    let mut switches = 0;
    let mut inferences = 0;
    let execute =
        if cfg.ensemble { 1 } else { cfg.execute_steps.unwrap_or(p.chunk).clamp(1, p.chunk) };
    let mut queue: std::collections::VecDeque<Vec<f32>> = Default::default();
    let mut ensemble: Vec<(usize, Vec<f32>)> = Vec::new();
    let mut latch = GripperLatch::default();
    let mut last_box = [0.0f32; 4];
    let stages = if layout.instruction.on_top.is_some() { 2 } else { 1 };
    while !env.done() {
        let t = env.steps();
        let need = queue.is_empty();
        if need || record {
            let mut frames = Vec::with_capacity(p.cameras.len());
            for &c in &p.cameras {
                let mut img = rig.render_camera(env, c)?;
                cfg.perturb.apply(&mut img.rgb, width, height, &mut rng);
                frames.push(img);
            }
            if need {
                if !p.has_stage_head
                    && stages > 1
                    && stage == 0
                    && in_container(env.cube_pos(layout.instruction.target))
                {
                    stage = 1;
                    switches += 1;
                }
                let target = layout.instruction.object_at_stage(stage);
                let instruction = match p.instruction {
                    InstructionMode::Crop => {
                        let boxes = target_boxes(env, &frames, width, height, target);
                        match vip_nn::preprocess::choose_crop(&boxes, p.crop_camera) {
                            Some((camera, bbox)) => {
                                OwnedInstruction::Crop { camera, bbox, expand: p.crop_expand }
                            }
                            None => OwnedInstruction::Image {
                                rgb: frames[p.crop_camera].rgb.clone(),
                                bbox: [0.0, 0.0, 1.0, 1.0],
                            },
                        }
                    }
                    InstructionMode::Future => {
                        let f = future.as_ref().expect("rendered above");
                        OwnedInstruction::Image {
                            rgb: f[(t + p.future_offset).min(f.len() - 1)].clone(),
                            bbox: [0.0, 0.0, 1.0, 1.0],
                        }
                    }
                    InstructionMode::None => OwnedInstruction::Blank,
                };
                if let OwnedInstruction::Crop { bbox, expand, .. } = &instruction {
                    last_box = expand_box(*bbox, *expand);
                }
                let req = Request {
                    cameras: frames.iter().map(|f| f.rgb.clone()).collect(),
                    size: p.size,
                    proprio: history.concat(),
                    instruction,
                };
                to_policy
                    .send(ToPolicy::Infer(w, req))
                    .map_err(|_| EvalError::Usage("evaluation stopped".into()))?;
                let out = replies
                    .recv()
                    .map_err(|_| EvalError::Usage("evaluation stopped".into()))?
                    .map_err(EvalError::Usage)?;
                inferences += 1;
                if p.has_stage_head {
                    if let Some(s) = out.stage {
                        let s = s.min(stages - 1);
                        if s != stage {
                            stage = s;
                            switches += 1;
                        }
                    }
                }
                if cfg.ensemble {
                    ensemble.push((t, out.actions.clone()));
                    ensemble.retain(|(t0, _)| t < t0 + p.chunk);
                    queue.push_back(ensembled(&ensemble, t, p.action_dim));
                } else {
                    for i in 0..execute {
                        queue.push_back(
                            out.actions[i * p.action_dim..(i + 1) * p.action_dim].to_vec(),
                        );
                    }
                }
            }
            if record {
                let tile = draw_tiles(
                    &frames,
                    width,
                    height,
                    p.crop_camera,
                    p.instruction == InstructionMode::Crop,
                    last_box,
                );
                if video.is_none() {
                    let path = video_path.as_ref().expect("checked: out_dir set");
                    video = Some(Mp4Writer::create(path, tile.width, tile.height, CONTROL_HZ)?);
                }
                video.as_mut().expect("created").write_frame(&tile.data)?;
            }
        }
        let a = queue.pop_front().expect("filled above");
        let mut values: Vec<f64> = a.iter().map(|&v| v as f64).collect();
        if p.end_effector {
            match cfg.gripper {
                GripperMode::Latch => {
                    values[7] = latch.command(values[7], env.robot_state().gripper)
                }
                GripperMode::Binary => {
                    values[7] = if values[7] > GRIPPER_THRESHOLD { 0.08 } else { 0.0 }
                }
                GripperMode::Continuous => {}
            }
            safe_end_effector(&mut values);
        }
        let action = Action::from_slice(&values, p.end_effector)?;
        env.step(&action)?;
        history.remove(0);
        history.push(state_vector(env, &p.state_keys));
    }
    let video = match video {
        Some(v) => {
            v.finish()?;
            video_path.map(|p| p.display().to_string())
        }
        None => None,
    };
    Ok(EpisodeResult {
        episode: k,
        seed,
        success: env.success(),
        reward: env.reward(),
        length: env.steps(),
        inferences,
        stage_switches: switches,
        final_target_pos: env.cube_pos(layout.instruction.target),
        video,
    })
}

/// Open-loop check: drives episode `seed` with the scripted expert and, every step, asks the
/// policy for a chunk from the same observation the expert saw. Returns the mean absolute
/// error of the first predicted action per action dimension, in robot units (what a policy
/// that imitates well should keep small), and the number of steps compared.
pub fn open_loop_error(
    backend: &dyn PolicyBackend,
    cfg: &EvalConfig,
    seed: u64,
) -> Result<(Vec<f64>, usize)> {
    let p = plumbing(backend, cfg)?;
    let (width, height) = p.size;
    let mut env = TabletopEnv::with_offscreen(cfg.task, (width.max(640), height.max(480)))?;
    let mut rig = CameraRig::new(
        &mut env,
        width,
        height,
        RenderOptions { depth: false, segmentation: true },
    )?;
    let layout = env.reset(seed);
    let mut expert = Expert::new(&env, seed);
    let mut history: Vec<Vec<f32>> = vec![state_vector(&env, &p.state_keys); p.history];
    let mut err = vec![0f64; p.action_dim];
    let mut n = 0;
    while !env.done() {
        let frames = p
            .cameras
            .iter()
            .map(|&c| rig.render_camera(&mut env, c))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let stage = expert.stage().min(layout.instruction.on_top.map_or(0, |_| 1));
        let boxes =
            target_boxes(&env, &frames, width, height, layout.instruction.object_at_stage(stage));
        let instruction = match vip_nn::preprocess::choose_crop(&boxes, p.crop_camera) {
            Some((camera, bbox)) => OwnedInstruction::Crop { camera, bbox, expand: p.crop_expand },
            None => OwnedInstruction::Image {
                rgb: frames[p.crop_camera].rgb.clone(),
                bbox: [0.0, 0.0, 1.0, 1.0],
            },
        };
        let req = Request {
            cameras: frames.iter().map(|f| f.rgb.clone()).collect(),
            size: p.size,
            proprio: history.concat(),
            instruction,
        };
        let out = backend.infer(&[req.input()])?.remove(0);
        let action = expert.act(&env);
        let target = action_vector(&action);
        for d in 0..p.action_dim {
            err[d] += (out.actions[d] as f64 - target[d]).abs();
        }
        n += 1;
        env.step(&action)?;
        history.remove(0);
        history.push(state_vector(&env, &p.state_keys));
    }
    Ok((err.iter().map(|e| e / n.max(1) as f64).collect(), n))
}

/// Lowest tool-centre-point height a policy may command: the fingertips reach the table
/// top slightly below it (a workspace limit real deployments have too).
pub const MIN_TCP_Z: f64 = vip_sim::scene::TABLE_TOP_Z + 0.012;

/// [`GripperMode::Binary`]: predicted gripper openings above this (m) open the gripper fully,
/// below it close it.
pub const GRIPPER_THRESHOLD: f64 = 0.025;

/// Makes a predicted end-effector action executable: unit quaternion, TCP above
/// [`MIN_TCP_Z`], gripper opening within [0, 0.08] m.
pub fn safe_end_effector(values: &mut [f64]) {
    values[2] = values[2].max(MIN_TCP_Z);
    let n = values[3..7].iter().map(|v| v * v).sum::<f64>().sqrt();
    if n > 1e-6 {
        for v in &mut values[3..7] {
            *v /= n;
        }
    }
    values[7] = values[7].clamp(0.0, 0.08);
}

/// ACT's temporal ensemble: the action for step `t` averaged over every stored chunk that
/// covers it, weights `exp(-0.01 i)` with i = 0 for the oldest chunk.
fn ensembled(chunks: &[(usize, Vec<f32>)], t: usize, action_dim: usize) -> Vec<f32> {
    let mut sum = vec![0f32; action_dim];
    let mut total = 0f32;
    for (i, (t0, a)) in chunks.iter().enumerate() {
        let j = t - t0;
        if (j + 1) * action_dim > a.len() {
            continue;
        }
        let wgt = (-0.01 * i as f32).exp();
        for d in 0..action_dim {
            sum[d] += wgt * a[j * action_dim + d];
        }
        total += wgt;
    }
    sum.iter().map(|v| v / total.max(1e-12)).collect()
}

/// The policy cameras side by side, with the instruction box drawn on the crop camera.
fn draw_tiles(
    frames: &[vip_sim::camera::CameraImage],
    width: usize,
    height: usize,
    crop_camera: usize,
    draw_box: bool,
    bbox: [f32; 4],
) -> RgbImage {
    let mut out = RgbImage::new(width * frames.len(), height);
    for (i, f) in frames.iter().enumerate() {
        out.blit(&f.rgb, width, height, i * width, 0);
    }
    if draw_box {
        let px = |v: f32, n: usize| ((v * n as f32) as usize).min(n - 1);
        let (x1, y1, x2, y2) =
            (px(bbox[0], width), px(bbox[1], height), px(bbox[2], width), px(bbox[3], height));
        let off = crop_camera * width;
        let mut put = |x: usize, y: usize| {
            let i = (y * out.width + off + x) * 3;
            out.data[i..i + 3].copy_from_slice(&[255, 255, 0]);
        };
        for x in x1..=x2 {
            put(x, y1);
            put(x, y2);
        }
        for y in y1..=y2 {
            put(x1, y);
            put(x2, y);
        }
    }
    out
}

/// Writes the report as JSON (`eval.json`) and Markdown (`eval.md`) into `dir`.
pub fn write_report(dir: &Path, report: &EvalReport, checkpoint: &str) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| EvalError::io(dir, e))?;
    let json = serde_json::to_string_pretty(report).expect("serialisable");
    std::fs::write(dir.join("eval.json"), json)
        .map_err(|e| EvalError::io(dir.join("eval.json"), e))?;
    std::fs::write(dir.join("eval.md"), markdown(report, checkpoint))
        .map_err(|e| EvalError::io(dir.join("eval.md"), e))
}

/// The Markdown summary of an evaluation.
pub fn markdown(r: &EvalReport, checkpoint: &str) -> String {
    let mut s = format!(
        "# Evaluation: {} on `{}`\n\nCheckpoint: `{checkpoint}`  \nInstruction: {}; perturbation: {}; seeds {}..{}; {} workers\n\n",
        r.policy,
        r.task,
        r.instruction,
        perturbation_name(&r.perturbation),
        r.seed,
        r.seed + r.episodes as u64 - 1,
        r.workers
    );
    s += "| success rate | 95 % CI | mean reward | mean length | inference Hz (batch 1) | control Hz |\n|---|---|---|---|---|---|\n";
    s += &format!(
        "| {:.2} ({}/{}) | {:.2}–{:.2} | {:.2} | {:.0} | {:.1} | {:.1} |\n\n",
        r.success_rate,
        r.successes,
        r.episodes,
        r.success_ci95.0,
        r.success_ci95.1,
        r.mean_reward,
        r.mean_length,
        r.inference_hz,
        r.control_hz
    );
    let videos: Vec<&String> = r.results.iter().filter_map(|e| e.video.as_ref()).collect();
    if !videos.is_empty() {
        s += "Videos (the instruction crop box drawn in yellow):\n\n";
        for v in videos {
            s += &format!("- `{v}`\n");
        }
    }
    s
}

/// Short name of a perturbation (`none`, `brightness:0.6`, `noise:10`, `blur`).
pub fn perturbation_name(p: &Perturbation) -> String {
    match p {
        Perturbation::None => "none".into(),
        Perturbation::Brightness { factor } => format!("brightness:{factor}"),
        Perturbation::Noise { sigma } => format!("noise:{sigma}"),
        Perturbation::Blur => "blur".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_latch_follows_the_ramps_and_ignores_small_errors() {
        let mut g = GripperLatch::default();
        // Approach: predictions a few mm around the measured opening keep it open and follow.
        for (pred, meas) in [(0.066, 0.068), (0.072, 0.068), (0.063, 0.068)] {
            assert_eq!(g.command(pred, meas), pred.max(meas));
        }
        // The expert's closing ramp starts ~6 mm/step down from 7 cm: the ensemble's average of
        // it is well below the opening, where the binary threshold would still say "open".
        let first = 0.055;
        assert!(first > GRIPPER_THRESHOLD);
        assert_eq!(g.command(first, 0.07), 0.0);
        // Closed on the cube (4.5 cm) with predictions near 0, or even near the cube: stays shut.
        assert_eq!(g.command(0.002, 0.045), 0.0);
        assert_eq!(g.command(0.05, 0.045), 0.0);
        // The release ramp rises above the fingers: open, following the prediction.
        assert_eq!(g.command(0.058, 0.045), 0.058);
        assert_eq!(g.command(0.07, 0.05), 0.07);
    }
}
