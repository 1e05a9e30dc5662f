//! What to evaluate and how: [`EvalConfig`] and its defaults.

use std::path::PathBuf;

use vip_nn::checkpoint::InstructionMode;
use vip_sim::perturb::Perturbation;
use vip_sim::task::TaskKind;

use super::gripper::GripperMode;
use super::stage::StageSource;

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
    /// With the `future` instruction: the world model (run folder or file, from `vip
    /// worldmodel train`) whose prediction from the current frame is the instruction. None:
    /// the scripted expert's true future frame (an oracle).
    pub world_model: Option<PathBuf>,
    /// Where the world model runs (the policy runs where its backend was loaded).
    pub device: vip_nn::DeviceSpec,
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
    /// Where the next object of a multi-stage task comes from (default: the rule standing for
    /// a source outside the policy).
    pub stage_source: StageSource,
    /// How predicted gripper openings become commands.
    pub gripper: GripperMode,
}

impl EvalConfig {
    /// `episodes` episodes of `task` with every other setting at its default.
    pub fn new(task: TaskKind, episodes: usize) -> Self {
        Self {
            task,
            episodes,
            seed: DEFAULT_EVAL_SEED,
            instruction: None,
            world_model: None,
            device: vip_nn::DeviceSpec::Cpu,
            perturb: Perturbation::None,
            workers: 1,
            video_every: 0,
            out_dir: None,
            ensemble: false,
            execute_steps: None,
            allow_task_mismatch: false,
            stage_source: StageSource::Rule,
            gripper: GripperMode::default(),
        }
    }
}
