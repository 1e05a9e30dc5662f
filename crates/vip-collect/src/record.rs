//! One episode as the dataset stores it, recorded step by step: what the cameras saw, the
//! robot state, the action and its result, and the simulator's ground truth (stage, target
//! cube and its box in each camera, every cube and camera pose). The scripted expert
//! (`vip collect`) and a person at the keyboard (`vip teleop`) record through this one type,
//! so both write the same features.

use std::collections::BTreeMap;

use vip_data::{ColumnData, EpisodeRecord};
use vip_sim::camera::{camera_model, Frames};
use vip_sim::env::{Action, StepInfo, TabletopEnv};
use vip_sim::ik::quat_from_xmat;
use vip_sim::scene::{BoxColor, CAMERA_NAMES};

use crate::observe::{
    action_vector, camera_key, f32s, state_feature, target_boxes, STATE_FEATURES,
};
use crate::{CollectError, Result};

/// Frame-aligned columns of one episode, filled one control step at a time.
#[derive(Default)]
pub struct EpisodeRecorder {
    cols: BTreeMap<&'static str, Vec<f32>>,
    ints: BTreeMap<&'static str, Vec<i64>>,
    flags: BTreeMap<&'static str, Vec<bool>>,
    cameras: Vec<Vec<u8>>,
    frames: usize,
}

impl EpisodeRecorder {
    /// An empty episode.
    pub fn new() -> Self {
        Self { cameras: vec![Vec::new(); CAMERA_NAMES.len()], ..Default::default() }
    }

    /// Frames recorded so far.
    pub fn len(&self) -> usize {
        self.frames
    }

    /// Whether nothing was recorded yet.
    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    fn push(&mut self, key: &'static str, v: &[f32]) {
        self.cols.entry(key).or_default().extend_from_slice(v);
    }

    /// Records the observation at t (`frames`, rendered from `env` now, with segmentation for
    /// the target's boxes), then executes `action` (an end-effector action) and records its
    /// result. `stage` is the sub-task whose object is the target (0 unless stacking).
    pub fn step(
        &mut self,
        env: &mut TabletopEnv,
        frames: &Frames,
        stage: usize,
        action: &Action,
    ) -> Result<StepInfo> {
        let Action::EndEffector { gripper, .. } = *action else {
            return Err(CollectError::Usage(
                "episodes are recorded from end-effector actions".into(),
            ));
        };
        let (w, h) = (frames.width, frames.height);
        let s = env.robot_state();
        let target = env.layout().instruction.object_at_stage(stage);
        for (ci, cam) in frames.cameras.iter().enumerate() {
            self.cameras[ci].extend_from_slice(&cam.rgb);
        }
        for key in STATE_FEATURES {
            self.push(key, &state_feature(&s, key).expect("known feature"));
        }
        let bbox: Vec<f32> = target_boxes(env, &frames.cameras, w, h, target).concat();
        self.push("sim.target_bbox", &bbox);
        self.ints.entry("sim.stage").or_default().push(stage as i64);
        self.ints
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
        self.push("sim.object_poses", &poses);
        let mut cams = Vec::with_capacity(28);
        for ci in 0..CAMERA_NAMES.len() {
            let m = camera_model(env, ci, w, h);
            let q = quat_from_xmat(&m.rotation);
            cams.extend(
                [m.position[0], m.position[1], m.position[2], q.w, q.i, q.j, q.k].map(|v| v as f32),
            );
        }
        self.push("sim.camera_poses", &cams);
        // The action executed from t, and its result.
        self.push("action", &f32s(&action_vector(action)));
        let info = env.step(action)?;
        let mut aj = f32s(&env.joint_target());
        aj.push(gripper as f32);
        self.push("action.joint", &aj);
        self.push("next.reward", &[info.reward as f32]);
        self.flags.entry("next.success").or_default().push(info.success);
        self.flags.entry("next.done").or_default().push(false);
        self.frames += 1;
        Ok(info)
    }

    /// The episode, its last frame marked done, under the task string `task`.
    pub fn finish(mut self, task: String) -> EpisodeRecord {
        if let Some(last) = self.flags.entry("next.done").or_default().last_mut() {
            *last = true;
        }
        let mut columns: BTreeMap<String, ColumnData> = BTreeMap::new();
        for (k, v) in self.cols {
            columns.insert(k.to_string(), ColumnData::F32(v));
        }
        for (k, v) in self.ints {
            columns.insert(k.to_string(), ColumnData::I64(v));
        }
        for (k, v) in self.flags {
            columns.insert(k.to_string(), ColumnData::Bool(v));
        }
        let cameras =
            CAMERA_NAMES.iter().zip(self.cameras).map(|(n, v)| (camera_key(n), v)).collect();
        EpisodeRecord { task, length: self.frames, columns, cameras }
    }
}
