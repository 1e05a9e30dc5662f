//! Exact flows from the simulator. A query pixel is lifted to 3-D with the depth buffer and
//! attached to the body the segmentation names there; at every other frame the body's pose
//! carries it, the camera model projects it, and it is visible when the depth buffer there
//! agrees. The scene is rebuilt per frame from what the dataset recorded (joints, gripper,
//! cube poses), so any collected dataset can be processed after the fact.
//!
//! The evaluation tasks share one fixed scene (five cubes, fixed cameras). A `pretrain_mix`
//! episode has a scene of its own (objects, cameras, container), a function of its seed
//! alone: the seeds follow from what `vip collect` records in `meta/info.json` (the first
//! seed, the episodes attempted and the seeds that failed), each episode's scene is rebuilt
//! from its seed, and checked against the camera and object poses recorded at its first frame.

use std::sync::Arc;

use vip_data::info::{COLLECT_KEY, SIM_TASK_KEY};
use vip_data::LeRobotDataset;
use vip_sim::camera::{camera_model, CameraModel, CameraRig, RenderOptions};
use vip_sim::env::TabletopEnv;
use vip_sim::scene::{BoxColor, CAMERA_NAMES, PERIPHERAL_CAMERAS};
use vip_sim::task::TaskKind;

use crate::tracker::{Clip, Query, Tracker, Tracks};
use crate::{FlowError, Result};

/// Depth disagreement (m) above which a projected point counts as occluded.
pub const OCCLUSION_TOLERANCE_M: f32 = 0.01;

/// Largest difference (m) between the camera and object positions of a rebuilt
/// `pretrain_mix` scene and those its dataset recorded (as f32) for the scene to be the same.
pub const SCENE_MATCH_TOLERANCE: f64 = 1e-4;

/// Ground-truth tracker over a simulator dataset.
pub struct SimTracker {
    ds: Arc<LeRobotDataset>,
    env: TabletopEnv,
    scenes: Scenes,
    rig: CameraRig,
    /// The views of the last clip, by (row, camera): extraction tracks each clip twice (the
    /// grid, then points around the moving ones) over the same frames.
    last_views: Vec<((usize, usize), Arc<View>)>,
    camera_index: Vec<usize>,
    width: usize,
    height: usize,
}

/// Where the scene of a row comes from.
enum Scenes {
    /// The evaluation tasks' fixed scene, built once.
    Fixed,
    /// `pretrain_mix`: episode `ds.episodes[e]` was collected with seed `seeds[e]`; `loaded`
    /// is the episode whose scene the env holds.
    Mix { seeds: Vec<u64>, loaded: Option<usize> },
}

struct View {
    model: CameraModel,
    depth: Vec<f32>,
    segmentation: Vec<i32>,
    body_pose: Vec<([f64; 3], [f64; 9])>,
}

impl SimTracker {
    /// A tracker for `cameras` (feature names `observation.images.<name>`) of a dataset
    /// written by `vip collect`, at `width` x `height`.
    pub fn new(
        ds: Arc<LeRobotDataset>,
        cameras: &[String],
        width: usize,
        height: usize,
    ) -> Result<Self> {
        for key in ["observation.state", "sim.object_poses"] {
            if ds.vector(key).is_none() {
                return Err(FlowError::Usage(format!(
                    "the sim tracker needs '{key}' (datasets written by `vip collect`); {} lacks it: use --tracker klt",
                    ds.root.display()
                )));
            }
        }
        let camera_index = cameras
            .iter()
            .map(|c| {
                let name = c.strip_prefix("observation.images.").unwrap_or(c);
                CAMERA_NAMES
                    .iter()
                    .position(|n| *n == name)
                    .ok_or_else(|| FlowError::Usage(format!("'{c}' is not a simulator camera")))
            })
            .collect::<Result<Vec<_>>>()?;
        let (mut env, scenes) = if is_pretrain_mix(&ds) {
            let seeds = episode_seeds(&ds)?;
            let env = TabletopEnv::for_images(TaskKind::PretrainMix, width, height)?;
            (env, Scenes::Mix { seeds, loaded: None })
        } else {
            // Five cubes always; cubes a task does not use are parked out of sight.
            let env = TabletopEnv::for_images(TaskKind::TransportBox, width, height)?;
            check_fixed_cameras(&ds, &env)?;
            (env, Scenes::Fixed)
        };
        let rig = CameraRig::new(
            &mut env,
            width,
            height,
            RenderOptions { depth: true, segmentation: true },
        )?;
        Ok(Self { ds, env, scenes, rig, last_views: Vec::new(), camera_index, width, height })
    }

    /// Makes the env hold the scene of dataset row `row`'s episode.
    fn load_scene(&mut self, row: usize) -> Result<()> {
        let Scenes::Mix { seeds, loaded } = &mut self.scenes else { return Ok(()) };
        let e = self.ds.episodes.partition_point(|ep| ep.to_index <= row);
        if *loaded == Some(e) {
            return Ok(());
        }
        let seed = *seeds.get(e).ok_or_else(|| {
            FlowError::Usage(format!("row {row} is past the end of {}", self.ds.root.display()))
        })?;
        *loaded = None;
        self.env.reset(seed);
        check_scene(&self.ds, e, seed, &self.env)?;
        *loaded = Some(e);
        Ok(())
    }

    fn set_row(&mut self, row: usize) -> Result<()> {
        self.load_scene(row)?;
        let (state, sd) = self.ds.vector("observation.state").expect("checked");
        let (poses, pd) = self.ds.vector("sim.object_poses").expect("checked");
        let s = &state[row * sd..(row + 1) * sd];
        let mut q = [0.0; 7];
        for i in 0..7 {
            q[i] = s[i] as f64;
        }
        let p = &poses[row * pd..(row + 1) * pd];
        let cubes: Vec<(BoxColor, [f64; 7])> = BoxColor::ALL
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let v = &p[k * 7..k * 7 + 7];
                let present = v.iter().any(|x| *x != 0.0);
                let mut pose = [5.0 + k as f64, 5.0, -1.0, 1.0, 0.0, 0.0, 0.0];
                if present {
                    for (dst, src) in pose.iter_mut().zip(v) {
                        *dst = *src as f64;
                    }
                }
                (*c, pose)
            })
            .collect();
        self.env.set_state(&q, s[7] as f64, &cubes);
        Ok(())
    }

    fn view(&mut self, row: usize, camera: usize) -> Result<View> {
        self.set_row(row)?;
        let ci = self.camera_index[camera];
        let img = self.rig.render_camera(&mut self.env, ci)?;
        let model = camera_model(&self.env, ci, self.width, self.height);
        let d = self.env.data();
        let body_pose = d.xpos().iter().zip(d.xmat().iter()).map(|(p, m)| (*p, *m)).collect();
        Ok(View {
            model,
            depth: img.depth.expect("depth on"),
            segmentation: img.segmentation.expect("seg on"),
            body_pose,
        })
    }
}

/// Was `ds` collected from the `pretrain_mix` scenario (`meta/info.json`'s `vip_task`)?
fn is_pretrain_mix(ds: &LeRobotDataset) -> bool {
    ds.info.extra.get(SIM_TASK_KEY).and_then(|v| v.as_str()) == Some(TaskKind::PretrainMix.name())
}

/// The seed of each episode of a `pretrain_mix` dataset, in `ds.episodes` order: `vip collect`
/// runs seeds `seed .. seed + episodes` and writes those that did not fail, in order.
fn episode_seeds(ds: &LeRobotDataset) -> Result<Vec<u64>> {
    let lacking = || {
        FlowError::Usage(format!(
            "{}: meta/info.json lacks the episodes' seeds (`{COLLECT_KEY}` with settings.seed, settings.episodes and failed_seeds, which older versions of `vip collect` did not write): the sim tracker cannot rebuild its pretrain_mix scenes; collect it again or use --tracker klt",
            ds.root.display()
        ))
    };
    let collect = ds.info.extra.get(COLLECT_KEY).ok_or_else(lacking)?;
    let number = |path: &str| collect.pointer(path).and_then(|v| v.as_u64()).ok_or_else(lacking);
    let (first, attempted) = (number("/settings/seed")?, number("/settings/episodes")?);
    let failed: Vec<u64> = collect
        .get("failed_seeds")
        .and_then(|v| serde_json::from_value(v.clone()).ok())
        .ok_or_else(lacking)?;
    let written: Vec<u64> =
        (first..first.saturating_add(attempted)).filter(|s| !failed.contains(s)).collect();
    ds.episodes
        .iter()
        .map(|e| {
            usize::try_from(e.episode_index).ok().and_then(|i| written.get(i).copied()).ok_or_else(
                || {
                    FlowError::Usage(format!(
                        "{} episode {} has no seed: `{COLLECT_KEY}` in meta/info.json accounts for {} episodes; use --tracker klt",
                        ds.root.display(),
                        e.episode_index,
                        written.len()
                    ))
                },
            )
        })
        .collect()
}

/// Checks that the env's scene, just reset to `seed`, is the one episode `ds.episodes[e]` was
/// recorded in: the front, left and right cameras and every object at its first frame.
fn check_scene(ds: &LeRobotDataset, e: usize, seed: u64, env: &TabletopEnv) -> Result<()> {
    let ep = &ds.episodes[e];
    let row = ep.from_index;
    let mut differs: Option<String> = None;
    if let Some((cams, dim)) = ds.vector("sim.camera_poses") {
        for ci in 0..PERIPHERAL_CAMERAS.len() {
            let recorded = &cams[row * dim + ci * 7..row * dim + ci * 7 + 3];
            let rebuilt = camera_model(env, ci, 1, 1).position;
            if recorded
                .iter()
                .zip(rebuilt)
                .any(|(r, b)| (*r as f64 - b).abs() > SCENE_MATCH_TOLERANCE)
            {
                differs = Some(format!("camera {}", CAMERA_NAMES[ci]));
            }
        }
    }
    let (poses, dim) = ds.vector("sim.object_poses").expect("checked in new");
    for (k, c) in BoxColor::ALL.iter().enumerate() {
        let recorded = &poses[row * dim + k * 7..row * dim + k * 7 + 3];
        let same = match env.cube_body_id(*c) {
            Some(_) => recorded
                .iter()
                .zip(env.cube_pos(*c))
                .all(|(r, b)| (*r as f64 - b).abs() <= SCENE_MATCH_TOLERANCE),
            None => recorded.iter().all(|v| *v == 0.0),
        };
        if !same {
            differs = Some(format!("object {k}"));
        }
    }
    match differs {
        None => Ok(()),
        Some(what) => Err(FlowError::Usage(format!(
            "{} episode {}: the pretrain_mix scene of its seed {seed} does not match the recording ({what} differs; collected by another version of vip?): collect it again or use --tracker klt",
            ds.root.display(),
            ep.episode_index
        ))),
    }
}

/// The tracker rebuilds the evaluation tasks' fixed scene (cubes, fixed cameras) for datasets
/// not marked `pretrain_mix`; one recorded with other camera poses would get wrong flows, so
/// it is refused.
fn check_fixed_cameras(ds: &LeRobotDataset, env: &TabletopEnv) -> Result<()> {
    let Some((poses, dim)) = ds.vector("sim.camera_poses") else { return Ok(()) };
    let fixed = camera_model(env, 0, 1, 1).position;
    for e in &ds.episodes {
        let recorded = &poses[e.from_index * dim..e.from_index * dim + 3];
        if recorded.iter().zip(fixed).any(|(r, f)| (*r as f64 - f).abs() > 1e-3) {
            return Err(FlowError::Usage(format!(
                "{} episode {} was recorded with moved cameras, and meta/info.json does not say `{SIM_TASK_KEY}: pretrain_mix`: the sim tracker cannot rebuild its scene; use --tracker klt",
                ds.root.display(),
                e.episode_index
            )));
        }
    }
    Ok(())
}

fn mat_vec(m: &[f64; 9], v: [f64; 3]) -> [f64; 3] {
    [
        m[0] * v[0] + m[1] * v[1] + m[2] * v[2],
        m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
        m[6] * v[0] + m[7] * v[1] + m[8] * v[2],
    ]
}

fn mat_t_vec(m: &[f64; 9], v: [f64; 3]) -> [f64; 3] {
    [
        m[0] * v[0] + m[3] * v[1] + m[6] * v[2],
        m[1] * v[0] + m[4] * v[1] + m[7] * v[2],
        m[2] * v[0] + m[5] * v[1] + m[8] * v[2],
    ]
}

impl Tracker for SimTracker {
    fn name(&self) -> String {
        "sim".into()
    }

    fn chains(&self) -> bool {
        false
    }

    fn track(&mut self, clip: &Clip, queries: &[Query]) -> Result<Tracks> {
        let n = clip.rows.len();
        let mut tracks = Tracks::new(n, queries.len());
        let (w, h) = (self.width, self.height);
        if clip.width != w || clip.height != h {
            return Err(FlowError::Usage(format!(
                "sim tracker made for {w}x{h}, clip is {}x{}",
                clip.width, clip.height
            )));
        }
        let mut views: Vec<Arc<View>> = Vec::with_capacity(n);
        for &r in clip.rows {
            let key = (r, clip.camera);
            let view = match self.last_views.iter().find(|(k, _)| *k == key) {
                Some((_, v)) => v.clone(),
                None => Arc::new(self.view(r, clip.camera)?),
            };
            views.push(view);
        }
        self.last_views =
            clip.rows.iter().map(|&r| (r, clip.camera)).zip(views.iter().cloned()).collect();
        for (i, q) in queries.iter().enumerate() {
            let v0 = &views[q.t];
            let (px, py) = (
                (q.x.round() as isize).clamp(0, w as isize - 1) as usize,
                (q.y.round() as isize).clamp(0, h as isize - 1) as usize,
            );
            let body = v0.segmentation[py * w + px];
            if body < 0 {
                continue; // background: nothing to follow
            }
            // Lift to 3-D: camera coordinates (MuJoCo: x right, y up, looking along -z).
            let depth = v0.depth[py * w + px] as f64;
            let m = &v0.model;
            let (u, vv) = (q.x as f64 + 0.5, q.y as f64 + 0.5);
            let cam = [(u - m.cx) / m.fx * depth, -(vv - m.cy) / m.fy * depth, -depth];
            let r = mat_vec(&m.rotation, cam);
            let world = [m.position[0] + r[0], m.position[1] + r[1], m.position[2] + r[2]];
            let (bp, bm) = v0.body_pose[body as usize];
            let local = mat_t_vec(&bm, [world[0] - bp[0], world[1] - bp[1], world[2] - bp[2]]);
            for (t, v) in views.iter().enumerate() {
                let (bp, bm) = v.body_pose[body as usize];
                let rl = mat_vec(&bm, local);
                let p = [bp[0] + rl[0], bp[1] + rl[1], bp[2] + rl[2]];
                let (u, vv, d) = v.model.project(p);
                let (x, y) = ((u - 0.5) as f32, (vv - 0.5) as f32);
                let inside =
                    d > 0.0 && x >= 0.0 && y >= 0.0 && x <= (w - 1) as f32 && y <= (h - 1) as f32;
                let visible = inside && {
                    let (ix, iy) = (x.round() as usize, y.round() as usize);
                    (v.depth[iy * w + ix] - d as f32).abs() < OCCLUSION_TOLERANCE_M
                };
                tracks.set(t, i, (x, y), visible && t >= q.t);
            }
        }
        Ok(tracks)
    }
}
