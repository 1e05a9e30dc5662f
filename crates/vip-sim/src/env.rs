//! The tabletop environment: seeded reset, 30 Hz control with end-effector or joint-position
//! actions, robot state, staged reward and success.
//!
//! State lives in MuJoCo's model and data; [`TabletopEnv::step`] is a plain function of them
//! and the action. Rendering is separate ([`crate::camera::CameraRig`]) because its GL
//! context is bound to one thread, while physics-only rollouts run anywhere.

use std::sync::Arc;

use mujoco_rs::prelude::*;
use nalgebra::{UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ik::{quat_from_xmat, IkSolver};
use crate::mjcf::{scene_xml, SceneSpec};
use crate::object::ObjectGeometry;
use crate::robot::{ARM_DOF, GRIPPER_MAX_WIDTH, HOME_QPOS};
use crate::scene::BoxColor;
use crate::task::{sample_layout, EpisodeLayout, Instruction, TaskKind};
use crate::SimError;

/// Control (policy) rate (Hz).
pub const CONTROL_HZ: f64 = 30.0;
/// Physics steps ([`crate::mjcf::PHYSICS_TIMESTEP`]) per control step.
pub const SUBSTEPS: usize = 20;
/// Largest cube speed (m/s) at which a placed cube counts as at rest.
pub const REST_SPEED: f64 = 0.05;

/// A command for one control step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Action {
    /// Tool-centre-point target: position (m), orientation quaternion (w, x, y, z) and
    /// gripper opening (m, 0 = closed, 0.08 = open). Mapped to joints by DLS IK.
    EndEffector {
        /// Target position.
        pos: [f64; 3],
        /// Target orientation (w, x, y, z).
        quat: [f64; 4],
        /// Target opening between the fingers.
        gripper: f64,
    },
    /// Joint position targets for the seven arm joints plus the gripper opening (m).
    Joint {
        /// Arm joint targets (rad).
        q: [f64; ARM_DOF],
        /// Target opening between the fingers.
        gripper: f64,
    },
}

impl Action {
    /// Builds an action from a flat vector: 8 values are an end-effector action
    /// (xyz, wxyz, gripper) when `end_effector` is true, else joint targets (7 + gripper).
    pub fn from_slice(values: &[f64], end_effector: bool) -> Result<Self, SimError> {
        if values.len() != 8 {
            return Err(SimError::BadAction(format!("expected 8 values, got {}", values.len())));
        }
        if values.iter().any(|v| !v.is_finite()) {
            return Err(SimError::BadAction("non-finite value".into()));
        }
        Ok(if end_effector {
            Action::EndEffector {
                pos: [values[0], values[1], values[2]],
                quat: [values[3], values[4], values[5], values[6]],
                gripper: values[7],
            }
        } else {
            let mut q = [0.0; ARM_DOF];
            q.copy_from_slice(&values[..ARM_DOF]);
            Action::Joint { q, gripper: values[7] }
        })
    }
}

/// Proprioception: what the robot knows about itself.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    /// Arm joint positions (rad).
    pub joint_pos: [f64; ARM_DOF],
    /// Opening between the fingers (m).
    pub gripper: f64,
    /// Tool-centre-point position (m).
    pub ee_pos: [f64; 3],
    /// Tool-centre-point orientation (w, x, y, z).
    pub ee_quat: [f64; 4],
}

/// Result of one control step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepInfo {
    /// Control steps taken so far in this episode.
    pub step: usize,
    /// Staged reward now (0..=max).
    pub reward: u32,
    /// Task completed (full reward, cubes released and at rest).
    pub success: bool,
    /// Episode over (success or time limit).
    pub done: bool,
}

/// Indices into MuJoCo's arrays, looked up once.
#[derive(Debug, Clone)]
pub(crate) struct SceneIds {
    pub qpos_adr: [usize; ARM_DOF],
    pub dof_adr: [usize; ARM_DOF],
    pub finger_qpos_adr: [usize; 2],
    pub tcp_site: usize,
    pub cube_bodies: Vec<(BoxColor, usize)>,
    pub cube_qpos_adr: Vec<usize>,
    pub cube_dof_adr: Vec<usize>,
    pub finger_bodies: [usize; 2],
}

/// One simulated tabletop: model, data, task and episode counters.
pub struct TabletopEnv {
    task: TaskKind,
    spec: SceneSpec,
    model: Arc<MjModel>,
    data: MjData<Arc<MjModel>>,
    ik: IkSolver,
    ids: SceneIds,
    layout: EpisodeLayout,
    joint_target: [f64; ARM_DOF],
    step: usize,
    reward: u32,
    success: bool,
}

fn id(model: &MjModel, kind: MjtObjBase, name: &str) -> Result<usize, SimError> {
    model
        .name_to_id(kind, name)
        .ok_or_else(|| SimError::Model(format!("the scene has no {kind:?} named '{name}'")))
}

/// Compiles the scene of `spec` and looks up the indices the env needs.
fn build_scene(spec: &SceneSpec) -> Result<(Arc<MjModel>, SceneIds), SimError> {
    let xml = scene_xml(spec);
    let model =
        Arc::new(MjModel::from_xml_string(&xml).map_err(|e| SimError::Model(e.to_string()))?);
    let m: &MjModel = &model;
    let mut qpos_adr = [0; ARM_DOF];
    let mut dof_adr = [0; ARM_DOF];
    for i in 0..ARM_DOF {
        let j = id(m, MjtObjBase::mjOBJ_JOINT, &format!("joint{}", i + 1))?;
        qpos_adr[i] = m.jnt_qposadr()[j] as usize;
        dof_adr[i] = m.jnt_dofadr()[j] as usize;
    }
    let fl = id(m, MjtObjBase::mjOBJ_JOINT, "finger_left")?;
    let fr = id(m, MjtObjBase::mjOBJ_JOINT, "finger_right")?;
    let mut cube_bodies = Vec::new();
    let mut cube_qpos_adr = Vec::new();
    let mut cube_dof_adr = Vec::new();
    for c in &spec.cubes {
        cube_bodies.push((*c, id(m, MjtObjBase::mjOBJ_BODY, &c.body_name())?));
        let j = id(m, MjtObjBase::mjOBJ_JOINT, &format!("{}_joint", c.body_name()))?;
        cube_qpos_adr.push(m.jnt_qposadr()[j] as usize);
        cube_dof_adr.push(m.jnt_dofadr()[j] as usize);
    }
    let ids = SceneIds {
        qpos_adr,
        dof_adr,
        finger_qpos_adr: [m.jnt_qposadr()[fl] as usize, m.jnt_qposadr()[fr] as usize],
        tcp_site: id(m, MjtObjBase::mjOBJ_SITE, "tcp")?,
        cube_bodies,
        cube_qpos_adr,
        cube_dof_adr,
        finger_bodies: [
            id(m, MjtObjBase::mjOBJ_BODY, "left_finger")?,
            id(m, MjtObjBase::mjOBJ_BODY, "right_finger")?,
        ],
    };
    Ok((model, ids))
}

impl TabletopEnv {
    /// Builds the scene for `task` with an offscreen buffer of the default size.
    pub fn new(task: TaskKind) -> Result<Self, SimError> {
        Self::with_offscreen(task, (640, 480))
    }

    /// Builds the scene for `task` with an offscreen buffer that holds `width` x `height`
    /// camera images (and at least 640x480, what the viewer and contact sheets use).
    pub fn for_images(task: TaskKind, width: usize, height: usize) -> Result<Self, SimError> {
        Self::with_offscreen(task, (width.max(640), height.max(480)))
    }

    /// Builds the scene for `task`; `offscreen` bounds the render size of any camera rig.
    pub fn with_offscreen(task: TaskKind, offscreen: (usize, usize)) -> Result<Self, SimError> {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let layout = sample_layout(task, &mut rng);
        let spec = SceneSpec::for_layout(&layout, offscreen);
        let (model, ids) = build_scene(&spec)?;
        let data = MjData::new(model.clone());
        let ik = IkSolver::new(model.clone(), ids.tcp_site, ids.qpos_adr, ids.dof_adr);
        let mut env = Self {
            task,
            spec,
            model,
            data,
            ik,
            ids,
            layout,
            joint_target: HOME_QPOS,
            step: 0,
            reward: 0,
            success: false,
        };
        env.reset(0);
        Ok(env)
    }

    /// Starts a new episode: the layout and instruction are a function of `seed` alone.
    pub fn reset(&mut self, seed: u64) -> EpisodeLayout {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let layout = sample_layout(self.task, &mut rng);
        self.reset_to(layout.clone());
        layout
    }

    /// Starts a new episode from an explicit layout. A layout whose scene differs from the
    /// current one (every `pretrain_mix` episode) recompiles the model, so camera rigs
    /// re-create their render contexts on their next frame.
    ///
    /// # Panics
    /// When MuJoCo refuses the generated scene: a bug in the scene generator, as layouts
    /// only hold values it was made for.
    pub fn reset_to(&mut self, layout: EpisodeLayout) {
        let spec = SceneSpec::for_layout(&layout, self.spec.offscreen);
        if spec != self.spec {
            let (model, ids) = build_scene(&spec)
                .unwrap_or_else(|e| panic!("scene of a {} layout: {e}", layout.task));
            self.data = MjData::new(model.clone());
            self.ik = IkSolver::new(model.clone(), ids.tcp_site, ids.qpos_adr, ids.dof_adr);
            self.model = model;
            self.ids = ids;
            self.spec = spec;
        }
        self.data.reset();
        {
            let qpos = self.data.qpos_mut();
            for (i, adr) in self.ids.qpos_adr.iter().enumerate() {
                qpos[*adr] = HOME_QPOS[i];
            }
            for adr in self.ids.finger_qpos_adr {
                qpos[adr] = GRIPPER_MAX_WIDTH / 2.0;
            }
            for (k, (color, p)) in layout.cubes.iter().enumerate() {
                let a = self.ids.cube_qpos_adr[k];
                let half = p[2] / 2.0;
                let z = layout.geometry(*color).resting_z();
                qpos[a..a + 7].copy_from_slice(&[p[0], p[1], z, half.cos(), 0.0, 0.0, half.sin()]);
            }
        }
        self.joint_target = HOME_QPOS;
        self.apply_ctrl(GRIPPER_MAX_WIDTH);
        self.data.forward();
        self.layout = layout;
        self.step = 0;
        self.reward = 0;
        self.success = false;
    }

    /// Puts the scene in a recorded state (arm joints, gripper opening, cube poses as
    /// `[x, y, z, qw, qx, qy, qz]`) with zero velocity, for replaying a dataset's frames.
    pub fn set_state(
        &mut self,
        joint_pos: &[f64; ARM_DOF],
        gripper: f64,
        cubes: &[(BoxColor, [f64; 7])],
    ) {
        {
            let qpos = self.data.qpos_mut();
            for (i, adr) in self.ids.qpos_adr.iter().enumerate() {
                qpos[*adr] = joint_pos[i];
            }
            for adr in self.ids.finger_qpos_adr {
                qpos[adr] = (gripper / 2.0).clamp(0.0, GRIPPER_MAX_WIDTH / 2.0);
            }
            for (color, pose) in cubes {
                if let Some(k) = self.ids.cube_bodies.iter().position(|(c, _)| c == color) {
                    let a = self.ids.cube_qpos_adr[k];
                    qpos[a..a + 7].copy_from_slice(pose);
                }
            }
        }
        self.data.qvel_mut().fill(0.0);
        self.data.forward();
    }

    fn apply_ctrl(&mut self, gripper: f64) {
        let half = (gripper / 2.0).clamp(0.0, GRIPPER_MAX_WIDTH / 2.0);
        let target = self.joint_target;
        let ctrl = self.data.ctrl_mut();
        ctrl[..ARM_DOF].copy_from_slice(&target);
        ctrl[ARM_DOF] = half;
        ctrl[ARM_DOF + 1] = half;
    }

    /// Advances one control step (1/30 s) under `action`.
    pub fn step(&mut self, action: &Action) -> Result<StepInfo, SimError> {
        let gripper = match *action {
            Action::EndEffector { pos, quat, gripper } => {
                let n = quat.iter().map(|v| v * v).sum::<f64>().sqrt();
                if n.is_nan()
                    || n <= 1e-6
                    || pos.iter().chain(quat.iter()).any(|v| !v.is_finite())
                    || !gripper.is_finite()
                {
                    return Err(SimError::BadAction(format!(
                        "end-effector target {pos:?} {quat:?} {gripper}"
                    )));
                }
                let quat = quat.map(|v| v / n);
                let (q, _err) = self.ik.solve(&self.joint_target, pos, quat);
                self.joint_target = q;
                gripper
            }
            Action::Joint { q, gripper } => {
                if q.iter().any(|v| !v.is_finite()) || !gripper.is_finite() {
                    return Err(SimError::BadAction(format!("joint target {q:?} {gripper}")));
                }
                for (i, (lo, hi)) in crate::robot::JOINT_LIMITS.iter().enumerate() {
                    self.joint_target[i] = q[i].clamp(*lo, *hi);
                }
                gripper
            }
        };
        self.apply_ctrl(gripper);
        for _ in 0..SUBSTEPS {
            self.data.step();
        }
        self.step += 1;
        self.reward = self.layout.reward(|c| self.cube_pos(c));
        self.success = self.reward == self.task.max_reward() && self.placed_cubes_released();
        Ok(self.info())
    }

    /// Counters and outcome so far.
    pub fn info(&self) -> StepInfo {
        StepInfo { step: self.step, reward: self.reward, success: self.success, done: self.done() }
    }

    /// Episode over: success, or the task's time limit reached.
    pub fn done(&self) -> bool {
        self.success || self.step >= self.task.max_steps()
    }

    /// Task completed.
    pub fn success(&self) -> bool {
        self.success
    }

    /// Current staged reward.
    pub fn reward(&self) -> u32 {
        self.reward
    }

    /// The cubes the instruction names are out of the fingers and at rest.
    fn placed_cubes_released(&self) -> bool {
        let ins = self.layout.instruction;
        let targets: Vec<BoxColor> = std::iter::once(ins.target).chain(ins.on_top).collect();
        targets.iter().all(|c| self.released(*c))
    }

    /// Is cube `color` out of the fingers and at rest (what "put down" means to an onlooker)?
    pub fn released(&self, color: BoxColor) -> bool {
        !self.cube_touches_fingers(color) && self.cube_speed(color) < REST_SPEED
    }

    /// Is any finger geom in contact with cube `color`?
    pub fn cube_touches_fingers(&self, color: BoxColor) -> bool {
        let Some(body) = self.cube_body(color) else { return false };
        let geom_body = self.model.geom_bodyid();
        self.data.contact().iter().any(|c| {
            let b0 = geom_body[c.geom[0] as usize] as usize;
            let b1 = geom_body[c.geom[1] as usize] as usize;
            (b0 == body && self.ids.finger_bodies.contains(&b1))
                || (b1 == body && self.ids.finger_bodies.contains(&b0))
        })
    }

    fn cube_body(&self, color: BoxColor) -> Option<usize> {
        self.ids.cube_bodies.iter().find(|(c, _)| *c == color).map(|(_, b)| *b)
    }

    fn cube_index(&self, color: BoxColor) -> Option<usize> {
        self.ids.cube_bodies.iter().position(|(c, _)| *c == color)
    }

    /// Linear speed of a cube (m/s); 0 for a cube not in the scene.
    pub fn cube_speed(&self, color: BoxColor) -> f64 {
        let Some(k) = self.cube_index(color) else { return 0.0 };
        let a = self.ids.cube_dof_adr[k];
        let v = &self.data.qvel()[a..a + 3];
        (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
    }

    /// Centre of cube `color` (far away for a cube not in the scene).
    pub fn cube_pos(&self, color: BoxColor) -> [f64; 3] {
        match self.cube_body(color) {
            Some(b) => self.data.xpos()[b],
            None => [f64::NAN; 3],
        }
    }

    /// Orientation (w, x, y, z) of cube `color`.
    pub fn cube_quat(&self, color: BoxColor) -> [f64; 4] {
        match self.cube_body(color) {
            Some(b) => self.data.xquat()[b],
            None => [1.0, 0.0, 0.0, 0.0],
        }
    }

    /// Yaw of cube `color` about world z (rad).
    pub fn cube_yaw(&self, color: BoxColor) -> f64 {
        let q = self.cube_quat(color);
        let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        let x_axis = uq * Vector3::x();
        x_axis.y.atan2(x_axis.x)
    }

    /// Proprioception now.
    pub fn robot_state(&self) -> RobotState {
        let qpos = self.data.qpos();
        let mut joint_pos = [0.0; ARM_DOF];
        for (i, adr) in self.ids.qpos_adr.iter().enumerate() {
            joint_pos[i] = qpos[*adr];
        }
        let gripper = qpos[self.ids.finger_qpos_adr[0]] + qpos[self.ids.finger_qpos_adr[1]];
        let ee_pos = self.data.site_xpos()[self.ids.tcp_site];
        let q = quat_from_xmat(&self.data.site_xmat()[self.ids.tcp_site]);
        RobotState { joint_pos, gripper, ee_pos, ee_quat: [q.w, q.i, q.j, q.k] }
    }

    /// The joint targets last sent to the actuators (after IK for end-effector actions).
    pub fn joint_target(&self) -> [f64; ARM_DOF] {
        self.joint_target
    }

    /// The episode's layout and instruction.
    pub fn layout(&self) -> &EpisodeLayout {
        &self.layout
    }

    /// The instruction of this episode.
    pub fn instruction(&self) -> Instruction {
        self.layout.instruction
    }

    /// The task.
    pub fn task(&self) -> TaskKind {
        self.task
    }

    /// Control steps taken in this episode.
    pub fn steps(&self) -> usize {
        self.step
    }

    /// MuJoCo's model (for cameras and body lookups).
    pub fn model(&self) -> &Arc<MjModel> {
        &self.model
    }

    /// MuJoCo's data, read-only.
    pub fn data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }

    pub(crate) fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }

    /// Physics steps only (no control, no rendering): for benchmarks.
    pub fn step_physics(&mut self, n: usize) {
        for _ in 0..n {
            self.data.step();
        }
    }

    /// Shape and size of object `color` (the cube for the evaluation tasks).
    pub fn object_geometry(&self, color: BoxColor) -> ObjectGeometry {
        self.layout.geometry(color)
    }

    /// Height of object `color`'s centre when it rests on the table.
    pub fn resting_z(&self, color: BoxColor) -> f64 {
        self.object_geometry(color).resting_z()
    }

    /// Is object `color` where the first stage puts it (the container, or the mark for
    /// `pretrain_mix`)?
    pub fn at_place_goal(&self, color: BoxColor) -> bool {
        self.layout.at_place_goal(color, self.cube_pos(color))
    }

    /// Body id of cube `color`, if present.
    pub fn cube_body_id(&self, color: BoxColor) -> Option<usize> {
        self.cube_body(color)
    }

    /// Colours of the cubes in the scene.
    pub fn cube_colors(&self) -> Vec<BoxColor> {
        self.ids.cube_bodies.iter().map(|(c, _)| *c).collect()
    }
}
