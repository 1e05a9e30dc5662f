//! How the simulator is fed to a policy: which simulator cameras at which size, which robot
//! state, which instruction, and the requests built from them. The mapping from simulator
//! state to features is `vip_collect::observe`, the one collection recorded the training
//! data with.

use std::path::{Path, PathBuf};

use vip_collect::observe::{camera_index, state_feature, target_boxes, STATE_FEATURES};
use vip_nn::checkpoint::{DataSpec, InstructionMode};
use vip_nn::preprocess::choose_crop;
use vip_nn::runner::{OwnedImage, OwnedInstruction, OwnedRunnerInput, PolicyBackend};
use vip_nn::worldmodel::WorldModelRunner;
use vip_sim::camera::CameraImage;
use vip_sim::env::TabletopEnv;
use vip_sim::scene::{BoxColor, CAMERA_NAMES};

use super::config::EvalConfig;
use super::stage::StageSource;
use crate::error::{EvalError, Result};

/// How the simulator is fed to this policy: cameras, state, actions, instruction.
#[derive(Debug, Clone)]
pub(super) struct Plumbing {
    pub cameras: Vec<usize>,
    pub size: (usize, usize),
    pub state_keys: Vec<String>,
    pub end_effector: bool,
    pub instruction: InstructionMode,
    pub crop_camera: usize,
    pub crop_expand: f32,
    pub future_offset: usize,
    /// The world model predicting the future instruction (checked against the policy here;
    /// each worker loads its own copy).
    pub world_model: Option<PathBuf>,
    pub history: usize,
    pub chunk: usize,
    pub action_dim: usize,
    pub stage_source: StageSource,
}

/// The plumbing of `backend`'s policy in `cfg`'s task, or why the policy cannot run there.
pub(super) fn plumbing(backend: &dyn PolicyBackend, cfg: &EvalConfig) -> Result<Plumbing> {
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
    let text = |m: InstructionMode| m == InstructionMode::Text;
    if let Some(asked) = cfg.instruction {
        if text(asked) != text(spec.instruction) {
            return Err(EvalError::Usage(format!(
                "--instruction {asked}: the policy was trained with `{}`; a policy reads text only if it was fine-tuned on text (--instruction text), and only text then",
                spec.instruction
            )));
        }
    }
    if cfg.stage_source == StageSource::Head && backend.stages() == 0 {
        return Err(EvalError::Usage(
            "--stage-source head: this policy has no stage head (its config has stages = 0); use --stage-source rule".into(),
        ));
    }
    let instruction = cfg.instruction.unwrap_or(spec.instruction);
    if let Some(path) = &cfg.world_model {
        check_world_model(path, spec, instruction)?;
    }
    Ok(Plumbing {
        cameras,
        size: spec.source_size.unwrap_or((io.image_width, io.image_height)),
        state_keys: spec.state_keys.clone(),
        end_effector,
        instruction,
        crop_camera: spec.crop_camera,
        crop_expand: spec.crop_expand,
        future_offset: spec.future_offset,
        world_model: cfg.world_model.clone(),
        history: io.history,
        chunk: io.chunk,
        action_dim: io.action_dim,
        stage_source: cfg.stage_source,
    })
}

/// A world model can instruct this policy: the instruction is the future frame, and the model
/// predicts the policy's crop camera the policy's future offset ahead from a state the
/// simulator provides.
fn check_world_model(path: &Path, spec: &DataSpec, instruction: InstructionMode) -> Result<()> {
    if instruction != InstructionMode::Future {
        return Err(EvalError::Usage(format!(
            "--world-model predicts the future frame, but the instruction is `{instruction}`: use --instruction future"
        )));
    }
    let info = WorldModelRunner::load(path, &burn::prelude::Device::flex())?.info;
    let camera = &spec.cameras[spec.crop_camera];
    if &info.camera != camera {
        return Err(EvalError::Usage(format!(
            "the world model predicts `{}`, the policy's instruction camera is `{camera}`: train one on that camera (vip worldmodel train --camera)",
            info.camera
        )));
    }
    if info.horizon != spec.future_offset {
        return Err(EvalError::Usage(format!(
            "the world model predicts {} steps ahead, the policy was trained on futures {} steps ahead: train one with --horizon {}",
            info.horizon, spec.future_offset, spec.future_offset
        )));
    }
    if !STATE_FEATURES.contains(&info.state_key.as_str()) {
        return Err(EvalError::Usage(format!(
            "the world model's state `{}` is not one the simulator provides",
            info.state_key
        )));
    }
    Ok(())
}

impl Plumbing {
    /// The policy's robot-state vector now.
    pub fn state_vector(&self, env: &TabletopEnv) -> Vec<f32> {
        let s = env.robot_state();
        self.state_keys
            .iter()
            .flat_map(|k| state_feature(&s, k).expect("checked in plumbing"))
            .collect()
    }

    /// An owned camera image at the policy's size.
    pub fn image(&self, rgb: Vec<u8>) -> OwnedImage {
        let (width, height) = self.size;
        OwnedImage { rgb, width, height }
    }

    /// The whole of `rgb` as the instruction image.
    pub fn whole_image(&self, rgb: Vec<u8>) -> OwnedInstruction {
        OwnedInstruction::Image { image: self.image(rgb), bbox: [0.0, 0.0, 1.0, 1.0] }
    }

    /// The crop instruction for `target`: its box in the crop camera, or in another policy
    /// camera that sees it, else the whole crop-camera frame.
    pub fn crop_instruction(
        &self,
        env: &TabletopEnv,
        frames: &[CameraImage],
        target: BoxColor,
    ) -> OwnedInstruction {
        let (width, height) = self.size;
        let boxes = target_boxes(env, frames, width, height, target);
        match choose_crop(&boxes, self.crop_camera) {
            Some((camera, bbox)) => {
                OwnedInstruction::Crop { camera, bbox, expand: self.crop_expand }
            }
            None => self.whole_image(frames[self.crop_camera].rgb.clone()),
        }
    }

    /// The request for the policy cameras' `frames`, the state `history` and `instruction`.
    pub fn request(
        &self,
        frames: &[CameraImage],
        history: &[Vec<f32>],
        instruction: OwnedInstruction,
    ) -> OwnedRunnerInput {
        OwnedRunnerInput {
            cameras: frames.iter().map(|f| self.image(f.rgb.clone())).collect(),
            proprio: history.concat(),
            instruction,
        }
    }
}
