//! `vip eval`: a checkpoint in the simulator over seeded episodes.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use vip_eval::eval::{
    evaluate, markdown, write_report, EvalConfig, GripperMode, DEFAULT_EVAL_SEED,
};
use vip_nn::checkpoint::InstructionMode;
use vip_nn::runner::{PolicyBackend, PolicyRunner};
use vip_sim::perturb::Perturbation;
use vip_sim::task::TaskKind;
use vip_train::run::resolve_checkpoint;

use super::progress_bar;

/// Arguments of `vip eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Checkpoint: a model.safetensors file, a checkpoint folder or a run folder (its last checkpoint).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Task (default: the one the checkpoint was trained on).
    #[arg(long)]
    task: Option<TaskKind>,
    /// Episodes; episode k uses seed S + k.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Seed of episode 0 (the default is far from the training seeds of `vip collect`).
    #[arg(long, default_value_t = DEFAULT_EVAL_SEED)]
    seed: u64,
    /// Instruction: crop (the target's crop from the simulator's segmentation), future (the
    /// expert's future frame: an oracle), none. Default: what the checkpoint was trained with.
    #[arg(long)]
    instruction: Option<InstructionMode>,
    /// Camera perturbation: none, brightness[:FACTOR] (0.6), noise[:SIGMA] (10), blur.
    #[arg(long, default_value = "none")]
    perturb: Perturbation,
    /// Parallel simulators (default: all cores).
    #[arg(long)]
    workers: Option<usize>,
    /// Record every M-th episode as an MP4 with the instruction box drawn (0: none).
    #[arg(long, default_value_t = 0)]
    video_every: usize,
    /// Folder for eval.json, eval.md and videos (default: an `eval-<task>` folder next to the checkpoint).
    #[arg(long)]
    out: Option<PathBuf>,
    /// ACT-style temporal ensembling (a policy call every step). Smoother, but an event each new
    /// chunk puts a few steps ahead (virt-small's release of the cube) is averaged away.
    #[arg(long)]
    ensemble: bool,
    /// Steps of each predicted chunk to execute before re-planning (default: the whole chunk).
    #[arg(long)]
    execute_steps: Option<usize>,
    /// Evaluate on a task the checkpoint was not trained on.
    #[arg(long)]
    allow_task_mismatch: bool,
    /// Switch crops by the simulator's ground-truth stage instead of the predicted one.
    #[arg(long)]
    oracle_stage: bool,
    /// How predicted gripper openings become commands: latch (close when the prediction falls
    /// 8 mm below the measured opening, open when it rises 8 mm above), binary (open/closed at
    /// 2.5 cm) or continuous (as predicted).
    #[arg(long, value_enum, default_value_t = GripperMode::Latch)]
    gripper: GripperMode,
    /// Instead of closed-loop episodes: drive the first episode with the scripted expert and
    /// print the policy's mean absolute error against the expert's actions (robot units).
    #[arg(long)]
    open_loop: bool,
    /// Print one JSON object last.
    #[arg(long)]
    json: bool,
}

/// Runs `vip eval`.
pub fn run(a: EvalArgs) -> Result<()> {
    let path = resolve_checkpoint(&a.checkpoint)?;
    let runner = PolicyRunner::load(&path, &burn::prelude::Device::flex())
        .with_context(|| format!("loading {}", path.display()))?;
    let task = match a.task {
        Some(t) => t,
        None => {
            let name = runner
                .spec()
                .task
                .clone()
                .context("the checkpoint does not name its task: pass --task")?;
            name.parse::<TaskKind>()?
        }
    };
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| path.parent().unwrap_or(&path).join(format!("eval-{}", task.name())));
    let mut cfg = EvalConfig::new(task, a.episodes);
    cfg.seed = a.seed;
    cfg.instruction = a.instruction;
    cfg.perturb = a.perturb;
    cfg.workers = a.workers.unwrap_or_else(super::default_workers);
    cfg.video_every = a.video_every;
    cfg.out_dir = Some(out.clone());
    cfg.ensemble = a.ensemble;
    cfg.execute_steps = a.execute_steps;
    cfg.allow_task_mismatch = a.allow_task_mismatch;
    cfg.oracle_stage = a.oracle_stage;
    cfg.gripper = a.gripper;
    if a.open_loop {
        let (err, n) = vip_eval::eval::open_loop_error(&runner, &cfg, cfg.seed)?;
        println!("{}", serde_json::json!({ "seed": cfg.seed, "steps": n, "mean_abs_error": err }));
        return Ok(());
    }
    let bar = progress_bar(a.episodes as u64, "eval");
    let report = evaluate(&runner, &cfg, &|done, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    write_report(&out, &report, &path.display().to_string())?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", markdown(&report, &path.display().to_string()));
        println!("\nreport: {}", out.join("eval.md").display());
    }
    Ok(())
}
