//! `vip eval`: a checkpoint in the simulator over seeded episodes.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use vip_eval::eval::{evaluate, markdown, write_report};
use vip_nn::runner::PolicyRunner;

use super::args::{resolve_checkpoint, EpisodeArgs};
use super::{print_result, progress_bar};

/// Arguments of `vip eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Policy: a model.safetensors file, a checkpoint folder or a run folder (its last checkpoint).
    #[arg(long)]
    checkpoint: PathBuf,
    #[command(flatten)]
    episodes: EpisodeArgs,
    /// Folder for eval.json, eval.md and videos (default: an `eval-<task>` folder next to the checkpoint).
    #[arg(long)]
    out: Option<PathBuf>,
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
    let runner = PolicyRunner::load(&path, &a.episodes.device.device()?)
        .with_context(|| format!("loading {}", path.display()))?;
    let task = a.episodes.task(&runner)?;
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| path.parent().unwrap_or(&path).join(format!("eval-{}", task.name())));
    let cfg = a.episodes.config(task, out.clone())?;
    if a.open_loop {
        let (err, n) = vip_eval::eval::open_loop_error(&runner, &cfg, cfg.seed)?;
        println!("{}", serde_json::json!({ "seed": cfg.seed, "steps": n, "mean_abs_error": err }));
        return Ok(());
    }
    let bar = progress_bar(cfg.episodes as u64, "eval");
    let report = evaluate(&runner, &cfg, &|done, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    write_report(&out, &report, &path.display().to_string())?;
    print_result(a.json, &report, || {
        print!("{}", markdown(&report, &path.display().to_string()));
        println!("\nreport: {}", out.join("eval.md").display());
        Ok(())
    })
}
