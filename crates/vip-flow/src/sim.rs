//! Exact flows from the simulator. A query pixel is lifted to 3-D with the depth buffer and
//! attached to the body the segmentation names there; at every other frame the body's pose
//! carries it, the camera model projects it, and it is visible when the depth buffer there
//! agrees. The scene is rebuilt per frame from what the dataset recorded (joints, gripper,
//! cube poses), so any collected dataset can be processed after the fact.

use std::sync::Arc;

use vip_data::LeRobotDataset;
use vip_sim::camera::{camera_model, CameraModel, CameraRig, RenderOptions};
use vip_sim::env::TabletopEnv;
use vip_sim::scene::{BoxColor, CAMERA_NAMES};
use vip_sim::task::TaskKind;

use crate::tracker::{Clip, Query, Tracker, Tracks};
use crate::{FlowError, Result};

/// Depth disagreement (m) above which a projected point counts as occluded.
pub const OCCLUSION_TOLERANCE_M: f32 = 0.01;

/// Ground-truth tracker over a simulator dataset.
pub struct SimTracker {
    ds: Arc<LeRobotDataset>,
    env: TabletopEnv,
    rig: CameraRig,
    camera_index: Vec<usize>,
    width: usize,
    height: usize,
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
        // Five cubes always; cubes a task does not use are parked out of sight.
        let mut env =
            TabletopEnv::with_offscreen(TaskKind::TransportBox, (width.max(640), height.max(480)))?;
        check_fixed_cameras(&ds, &env)?;
        let rig = CameraRig::new(
            &mut env,
            width,
            height,
            RenderOptions { depth: true, segmentation: true },
        )?;
        Ok(Self { ds, env, rig, camera_index, width, height })
    }

    fn set_row(&mut self, row: usize) {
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
    }

    fn view(&mut self, row: usize, camera: usize) -> Result<View> {
        self.set_row(row);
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

/// The tracker rebuilds the evaluation tasks' fixed scene (cubes, fixed cameras); a dataset
/// recorded with other camera poses (`pretrain_mix` jitters them per episode, and draws other
/// shapes) would get wrong flows, so it is refused.
fn check_fixed_cameras(ds: &LeRobotDataset, env: &TabletopEnv) -> Result<()> {
    let Some((poses, dim)) = ds.vector("sim.camera_poses") else { return Ok(()) };
    let fixed = camera_model(env, 0, 1, 1).position;
    for e in &ds.episodes {
        let recorded = &poses[e.from_index * dim..e.from_index * dim + 3];
        if recorded.iter().zip(fixed).any(|(r, f)| (*r as f64 - f).abs() > 1e-3) {
            return Err(FlowError::Usage(format!(
                "{} episode {} was recorded with moved cameras (a pretrain_mix dataset?): the sim tracker only rebuilds the evaluation tasks' scene; use --tracker klt",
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
        let views: Vec<View> =
            clip.rows.iter().map(|&r| self.view(r, clip.camera)).collect::<Result<_>>()?;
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
