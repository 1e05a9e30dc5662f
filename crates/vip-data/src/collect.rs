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
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use crossbeam_channel::bounded;
use vip_sim::camera::{body_bbox, CameraRig, RenderOptions};
use vip_sim::env::{Action, TabletopEnv, CONTROL_HZ};
use vip_sim::expert::Expert;
use vip_sim::ik::quat_from_xmat;
use vip_sim::scene::{BoxColor, CAMERA_NAMES};
use vip_sim::task::TaskKind;

use crate::error::{DataError, Result};
use crate::info::{FeatureSpec, Features};
use crate::writer::{ColumnData, DatasetWriter, EpisodeRecord, Storage, WriterOptions};

/// Names of the joint-state dimensions.
pub const STATE_NAMES: [&str; 8] =
    ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "joint7", "gripper"];
/// Names of an end-effector pose.
pub const EE_POSE_NAMES: [&str; 7] = ["x", "y", "z", "qw", "qx", "qy", "qz"];
/// Names of an end-effector action.
pub const EE_ACTION_NAMES: [&str; 8] = ["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"];
/// Feature name of camera `name`.
pub fn camera_key(name: &str) -> String {
    format!("observation.images.{name}")
}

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

/// The features of a simulator dataset at `width` x `height`.
pub fn sim_features(width: usize, height: usize) -> Features {
    let mut f = Features::default();
    for cam in CAMERA_NAMES {
        f.insert(&camera_key(cam), FeatureSpec::image(height, width));
    }
    f.insert("observation.state", FeatureSpec::vector(&STATE_NAMES));
    f.insert("observation.ee_pose", FeatureSpec::vector(&EE_POSE_NAMES));
    f.insert("action", FeatureSpec::vector(&EE_ACTION_NAMES));
    f.insert("action.joint", FeatureSpec::vector(&STATE_NAMES));
    let bbox_names: Vec<String> = CAMERA_NAMES
        .iter()
        .flat_map(|c| ["x1", "y1", "x2", "y2"].map(|k| format!("{c}.{k}")))
        .collect();
    f.insert(
        "sim.target_bbox",
        FeatureSpec::vector(&bbox_names.iter().map(String::as_str).collect::<Vec<_>>()),
    );
    f.insert("sim.stage", FeatureSpec::scalar("int64"));
    f.insert("sim.target_object", FeatureSpec::scalar("int64"));
    let pose_names: Vec<String> = BoxColor::ALL
        .iter()
        .flat_map(|c| EE_POSE_NAMES.map(|k| format!("{}.{k}", c.name())))
        .collect();
    f.insert(
        "sim.object_poses",
        FeatureSpec::vector(&pose_names.iter().map(String::as_str).collect::<Vec<_>>()),
    );
    let cam_names: Vec<String> =
        CAMERA_NAMES.iter().flat_map(|c| EE_POSE_NAMES.map(|k| format!("{c}.{k}"))).collect();
    f.insert(
        "sim.camera_poses",
        FeatureSpec::vector(&cam_names.iter().map(String::as_str).collect::<Vec<_>>()),
    );
    f.insert("next.reward", FeatureSpec::scalar("float32"));
    f.insert("next.success", FeatureSpec::scalar("bool"));
    f.insert("next.done", FeatureSpec::scalar("bool"));
    f
}

/// Per-frame recorder of one episode.
#[derive(Default)]
struct Recorder {
    cols: BTreeMap<&'static str, Vec<f32>>,
    ints: BTreeMap<&'static str, Vec<i64>>,
    flags: BTreeMap<&'static str, Vec<bool>>,
    cameras: Vec<Vec<u8>>,
    frames: usize,
}

impl Recorder {
    fn push(&mut self, key: &'static str, v: &[f32]) {
        self.cols.entry(key).or_default().extend_from_slice(v);
    }
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// Robot-state features the simulator records (and evaluation can rebuild).
pub const STATE_FEATURES: [&str; 2] = ["observation.state", "observation.ee_pose"];

/// The value of a robot-state feature as `vip collect` records it: `observation.state` (7
/// joints + gripper opening) or `observation.ee_pose` (position + wxyz quaternion); `None` for
/// other names. Evaluation builds the policy's proprioception with the same function.
pub fn state_feature(s: &vip_sim::env::RobotState, key: &str) -> Option<Vec<f32>> {
    match key {
        "observation.state" => {
            let mut v = f32s(&s.joint_pos);
            v.push(s.gripper as f32);
            Some(v)
        }
        "observation.ee_pose" => {
            let mut v = f32s(&s.ee_pos);
            v.extend(f32s(&s.ee_quat));
            Some(v)
        }
        _ => None,
    }
}

/// Normalised box `x1, y1, x2, y2` of cube `target` in each camera image (from its
/// segmentation; `-1`s where it is not visible or the image has no segmentation), as
/// `sim.target_bbox` stores them.
pub fn target_boxes(
    env: &TabletopEnv,
    cameras: &[vip_sim::camera::CameraImage],
    w: usize,
    h: usize,
    target: BoxColor,
) -> Vec<[f32; 4]> {
    let body = env.cube_body_id(target).map(|b| b as i32);
    cameras
        .iter()
        .map(|cam| {
            match cam.segmentation.as_ref().zip(body).and_then(|(seg, b)| body_bbox(seg, w, b)) {
                Some([x1, y1, x2, y2]) => [
                    x1 as f32 / w as f32,
                    y1 as f32 / h as f32,
                    x2 as f32 / w as f32,
                    y2 as f32 / h as f32,
                ],
                None => [-1.0; 4],
            }
        })
        .collect()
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
    let (w, h) = (rig.width(), rig.height());
    let mut rec = Recorder { cameras: vec![Vec::new(); CAMERA_NAMES.len()], ..Default::default() };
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
        let s = env.robot_state();
        let stage = expert.stage().min(layout.instruction.on_top.map_or(0, |_| 1));
        let target = layout.instruction.object_at_stage(stage);
        // Observation at t.
        for (ci, cam) in frames.cameras.iter().enumerate() {
            rec.cameras[ci].extend_from_slice(&cam.rgb);
        }
        for key in STATE_FEATURES {
            rec.push(key, &state_feature(&s, key).expect("known feature"));
        }
        let bbox: Vec<f32> = target_boxes(env, &frames.cameras, w, h, target).concat();
        rec.push("sim.target_bbox", &bbox);
        rec.ints.entry("sim.stage").or_default().push(stage as i64);
        rec.ints
            .entry("sim.target_object")
            .or_default()
            .push(BoxColor::ALL.iter().position(|c| *c == target).unwrap_or(0) as i64);
        let mut poses = vec![0.0f32; BoxColor::ALL.len() * 7];
        for (k, c) in BoxColor::ALL.iter().enumerate() {
            if env.cube_body_id(*c).is_some() {
                let p = env.cube_pos(*c);
                let q = env.cube_quat(*c);
                poses[k * 7..k * 7 + 7]
                    .copy_from_slice(&[p[0], p[1], p[2], q[0], q[1], q[2], q[3]].map(|v| v as f32));
            }
        }
        rec.push("sim.object_poses", &poses);
        let mut cams = Vec::with_capacity(28);
        for ci in 0..CAMERA_NAMES.len() {
            let m = vip_sim::camera::camera_model(env, ci, w, h);
            let q = quat_from_xmat(&m.rotation);
            cams.extend(
                [m.position[0], m.position[1], m.position[2], q.w, q.i, q.j, q.k].map(|v| v as f32),
            );
        }
        rec.push("sim.camera_poses", &cams);
        // Action executed from t, and its result.
        let Action::EndEffector { pos, quat, gripper } = action else {
            unreachable!("the expert commands the end effector")
        };
        let mut a = f32s(&pos);
        a.extend(f32s(&quat));
        a.push(gripper as f32);
        rec.push("action", &a);
        let info = env.step(&action)?;
        let mut aj = f32s(&env.joint_target());
        aj.push(gripper as f32);
        rec.push("action.joint", &aj);
        rec.push("next.reward", &[info.reward as f32]);
        rec.flags.entry("next.success").or_default().push(info.success);
        rec.flags.entry("next.done").or_default().push(false);
        rec.frames += 1;
    }
    if let Some(last) = rec.flags.entry("next.done").or_default().last_mut() {
        *last = true;
    }
    let mut columns: BTreeMap<String, ColumnData> = BTreeMap::new();
    for (k, v) in rec.cols {
        columns.insert(k.to_string(), ColumnData::F32(v));
    }
    for (k, v) in rec.ints {
        columns.insert(k.to_string(), ColumnData::I64(v));
    }
    for (k, v) in rec.flags {
        columns.insert(k.to_string(), ColumnData::Bool(v));
    }
    let cameras = CAMERA_NAMES.iter().zip(rec.cameras).map(|(n, v)| (camera_key(n), v)).collect();
    Ok((EpisodeRecord { task: layout.text(), length: rec.frames, columns, cameras }, env.success()))
}

/// Collects a dataset; `progress(done, total)` is called after each episode is written.
pub fn collect(cfg: &CollectConfig, progress: impl Fn(usize, usize)) -> Result<CollectSummary> {
    let t0 = std::time::Instant::now();
    let (w, h) = cfg.image_size;
    vip_sim::camera::validate_image_size(w, h)?;
    if cfg.episodes == 0 {
        return Err(DataError::Usage("--episodes must be at least 1".into()));
    }
    if !(cfg.tail_seconds.is_finite() && cfg.tail_seconds >= 0.0) {
        return Err(DataError::Usage(format!(
            "--tail-seconds must be a number of seconds, 0 or more (got {})",
            cfg.tail_seconds
        )));
    }
    let mut options =
        WriterOptions::new(CONTROL_HZ as u32, "vip_sim_panda", sim_features(w, h), cfg.storage);
    options.extra_info.insert(crate::info::SIM_TASK_KEY.into(), cfg.task.name().into());
    let mut writer = DatasetWriter::create(&cfg.out, options)?;
    let workers = cfg.workers.clamp(1, cfg.episodes);
    let next = Arc::new(AtomicUsize::new(0));
    let abort = Arc::new(AtomicBool::new(false));
    let (tx, rx) = bounded::<Result<(usize, EpisodeRecord, bool)>>(workers);
    let mut handles = Vec::new();
    for _ in 0..workers {
        let (tx, next, abort, cfg) = (tx.clone(), next.clone(), abort.clone(), cfg.clone());
        handles.push(std::thread::spawn(move || {
            let setup = || -> Result<(TabletopEnv, CameraRig)> {
                let mut env = TabletopEnv::with_offscreen(cfg.task, (w.max(640), h.max(480)))?;
                let rig = CameraRig::new(
                    &mut env,
                    w,
                    h,
                    RenderOptions { depth: false, segmentation: true },
                )?;
                Ok((env, rig))
            };
            let (mut env, mut rig) = match setup() {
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
                let r = record_episode(
                    &mut env,
                    &mut rig,
                    cfg.seed + k as u64,
                    (cfg.tail_seconds * CONTROL_HZ).round() as usize,
                )
                .map(|(rec, ok)| (k, rec, ok));
                if tx.send(r).is_err() {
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
                            result = Err(e);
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
    for hd in handles {
        let _ = hd.join();
    }
    result?;
    let episodes = writer.num_episodes();
    if episodes == 0 {
        return Err(DataError::Usage(format!(
            "every expert episode failed (seeds {failed:?}); nothing written"
        )));
    }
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

/// Default worker count: all cores.
pub fn default_workers() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// Is `path` a finished dataset (has `meta/info.json`)?
pub fn is_dataset(path: &Path) -> bool {
    path.join("meta/info.json").is_file()
}
