//! Flag blocks and parsers shared by several commands, so that one idea has one spelling, one
//! parser and one help text everywhere: `--image-size`, `--checkpoint`, `--server`/`--token`,
//! `--device`, and the episode settings of `vip eval` and `vip rollout`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use vip_eval::eval::{EvalConfig, GripperMode, StageSource, DEFAULT_EVAL_SEED};
use vip_nn::checkpoint::InstructionMode;
use vip_nn::runner::PolicyBackend;
use vip_nn::DeviceSpec;
use vip_sim::perturb::Perturbation;
use vip_sim::task::TaskKind;

/// Environment variable read for the server token when `--token` is not given.
pub const TOKEN_ENV: &str = "VIP_SERVE_TOKEN";

/// The one `--image-size WIDTHxHEIGHT` parser (each side 16 to the simulator's maximum).
pub fn parse_image_size(s: &str) -> Result<(usize, usize), String> {
    vip_sim::camera::parse_image_size(s).map_err(|e| e.to_string())
}

/// What every command that takes a policy accepts as `--checkpoint`: a `model.safetensors`
/// file, a checkpoint folder, or a run folder (its newest complete checkpoint, `last`).
pub fn resolve_checkpoint(path: &Path) -> Result<PathBuf> {
    Ok(vip_train::run::resolve_checkpoint(path)?)
}

/// The help of every `--device` flag.
pub const DEVICE_HELP: &str = "Where the model runs: cpu (burn's flex backend, the default), wgpu \
(wgpu's best adapter; a software one such as lavapipe on a machine without a GPU), wgpu:N (the N-th \
discrete GPU), cuda or cuda:N. wgpu and cuda need a binary built with that feature: \
cargo build --release -p vip --features wgpu (README, Devices)";

/// `--device`: where a model runs.
#[derive(Args, Debug, Clone, Copy, Default)]
pub struct DeviceArgs {
    #[arg(long, default_value = "cpu", value_name = "cpu|wgpu[:N]|cuda[:N]", help = DEVICE_HELP)]
    pub device: DeviceSpec,
}

impl DeviceArgs {
    /// The burn device (a one-line error when this binary lacks its backend).
    pub fn device(&self) -> Result<burn::prelude::Device> {
        Ok(self.device.device()?)
    }
}

/// A running `vip serve` to talk to.
#[derive(Args, Debug, Clone)]
pub struct ServerTarget {
    /// Address of a running `vip serve`, e.g. ws://127.0.0.1:8000.
    #[arg(long, value_name = "ws://HOST:PORT")]
    pub server: Option<String>,
    /// Shared token of the server (default: the VIP_SERVE_TOKEN environment variable, which
    /// keeps it out of the process list).
    #[arg(long)]
    pub token: Option<String>,
}

impl ServerTarget {
    /// `--token`, else `VIP_SERVE_TOKEN`; an empty token means none.
    pub fn token(&self) -> Option<String> {
        self.token.clone().or_else(|| std::env::var(TOKEN_ENV).ok()).filter(|t| !t.is_empty())
    }
}

/// How evaluation episodes run: the same flags for `vip eval` (the policy in this process) and
/// `vip rollout` (the policy behind a server).
#[derive(Args, Debug, Clone)]
pub struct EpisodeArgs {
    /// Task (default: the one the checkpoint was trained on).
    #[arg(long)]
    pub task: Option<TaskKind>,
    /// Episodes; episode k uses seed S + k.
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Seed of episode 0 (the default is far from the training seeds of `vip collect`).
    #[arg(long, default_value_t = DEFAULT_EVAL_SEED)]
    pub seed: u64,
    /// Instruction. Default: what the checkpoint was trained with (for `future`: the oracle,
    /// or the world model when --world-model is given).
    #[arg(long, value_enum)]
    pub instruction: Option<EvalInstruction>,
    /// World model (run folder of `vip worldmodel train`, or its file) predicting the future
    /// frame from the current one: the `future` instruction.
    #[arg(long)]
    pub world_model: Option<PathBuf>,
    /// Camera perturbation: none, brightness[:FACTOR] (0.6), noise[:SIGMA] (10), blur.
    #[arg(long, default_value = "none")]
    pub perturb: Perturbation,
    /// Parallel simulators (default: all cores).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Record every M-th episode as an MP4 with the instruction box drawn (0: none).
    #[arg(long, default_value_t = 0)]
    pub video_every: usize,
    /// ACT-style temporal ensembling (a policy call every step). Smoother, but an event each new
    /// chunk puts a few steps ahead (virt-small's release of the cube) is averaged away.
    #[arg(long)]
    pub ensemble: bool,
    /// Steps of each predicted chunk to execute before re-planning (default: the whole chunk).
    #[arg(long)]
    pub execute_steps: Option<usize>,
    /// Evaluate on a task the checkpoint was not trained on.
    #[arg(long)]
    pub allow_task_mismatch: bool,
    /// Where the next object of a multi-stage task (stacking: A, then B) comes from: `rule`
    /// stands for a source outside the policy, as in the paper (once A lies released at its
    /// goal the instruction shows B); `head` reads the policy's stage head (VIRT with stages > 0).
    #[arg(long, value_enum, default_value_t = StageSource::Rule)]
    pub stage_source: StageSource,
    /// How predicted gripper openings become commands: latch (close when the prediction falls
    /// 8 mm below the measured opening, open when it rises 8 mm above), binary (open/closed at
    /// 2.5 cm) or continuous (as predicted).
    #[arg(long, value_enum, default_value_t = GripperMode::Latch)]
    pub gripper: GripperMode,
    /// Where the policy (vip eval) and the world model run.
    #[command(flatten)]
    pub device: DeviceArgs,
}

impl EpisodeArgs {
    /// `--task`, else the task the policy was trained on.
    pub fn task(&self, backend: &dyn PolicyBackend) -> Result<TaskKind> {
        match self.task {
            Some(t) => Ok(t),
            None => Ok(backend
                .spec()
                .task
                .clone()
                .context("the checkpoint does not name its task: pass --task")?
                .parse::<TaskKind>()?),
        }
    }

    /// The evaluation settings for `task`, writing videos into `out`.
    pub fn config(&self, task: TaskKind, out: PathBuf) -> Result<EvalConfig> {
        let mut cfg = EvalConfig::new(task, self.episodes);
        cfg.seed = self.seed;
        match (self.instruction, &self.world_model) {
            (Some(EvalInstruction::Future), None) => anyhow::bail!(
                "--instruction future takes its frame from a world model: add --world-model RUN (vip worldmodel train), or use --instruction future-oracle for the expert's true future"
            ),
            (Some(EvalInstruction::FutureOracle), Some(_)) => anyhow::bail!(
                "--instruction future-oracle shows the expert's true future; drop --world-model, or use --instruction future"
            ),
            (None, Some(_)) => cfg.instruction = Some(InstructionMode::Future),
            (i, _) => cfg.instruction = i.map(EvalInstruction::mode),
        }
        cfg.world_model = self.world_model.clone();
        cfg.device = self.device.device;
        cfg.perturb = self.perturb;
        cfg.workers = self.workers.unwrap_or_else(super::default_workers);
        cfg.video_every = self.video_every;
        cfg.out_dir = Some(out);
        cfg.ensemble = self.ensemble;
        cfg.execute_steps = self.execute_steps;
        cfg.allow_task_mismatch = self.allow_task_mismatch;
        cfg.stage_source = self.stage_source;
        cfg.gripper = self.gripper;
        Ok(cfg)
    }
}

/// What instructs the policy in `vip eval` and `vip rollout`.
#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum EvalInstruction {
    /// The target's crop from the simulator's segmentation.
    Crop,
    /// The world model's prediction of the crop camera's future frame (needs --world-model).
    Future,
    /// The scripted expert's true future frame of the same seed: an oracle, no paper row.
    FutureOracle,
    /// None (a blank image).
    None,
    /// The task's words, per stage (policies fine-tuned with `--instruction text`).
    Text,
}

impl EvalInstruction {
    /// The instruction mode the policy is fed with.
    pub fn mode(self) -> InstructionMode {
        match self {
            Self::Crop => InstructionMode::Crop,
            Self::Future | Self::FutureOracle => InstructionMode::Future,
            Self::None => InstructionMode::None,
            Self::Text => InstructionMode::Text,
        }
    }
}

/// `--preset`: a preset name (the registry's, `vip_nn::policies::PRESETS`, listed by `--help`)
/// or a preset TOML file; [`load_preset`] reads it.
#[derive(Clone, Debug)]
pub struct PresetArg;

impl clap::builder::TypedValueParser for PresetArg {
    type Value = String;

    fn parse_ref(
        &self,
        cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &std::ffi::OsStr,
    ) -> Result<String, clap::Error> {
        clap::builder::NonEmptyStringValueParser::new().parse_ref(cmd, arg, value)
    }

    fn possible_values(
        &self,
    ) -> Option<Box<dyn Iterator<Item = clap::builder::PossibleValue> + '_>> {
        Some(Box::new(
            vip_nn::policies::PRESETS.iter().map(|n| clap::builder::PossibleValue::new(*n)),
        ))
    }
}

/// `--policy`: a policy kind that has a paper-size preset (`vip_nn::policies::PAPER_PRESETS`).
pub fn policy_kind_parser() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(
        vip_nn::policies::PAPER_PRESETS.iter().map(|(k, _)| *k),
    )
}
