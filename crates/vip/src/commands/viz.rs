//! `vip viz`: figures of what a policy does inside, e.g. `vip viz attention` (the paper's Fig. 1).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use vip_data::media::RgbImage;
use vip_eval::eval::{attention_map, EvalConfig, DEFAULT_EVAL_SEED};
use vip_nn::runner::{PolicyBackend, PolicyRunner};
use vip_sim::task::TaskKind;

use super::args::{resolve_checkpoint, DeviceArgs};

/// Arguments of `vip viz`.
#[derive(Args, Debug)]
pub struct VizArgs {
    #[command(subcommand)]
    command: VizCommand,
}

#[derive(Subcommand, Debug)]
enum VizCommand {
    /// Where VIRT's action queries look (the last decoder layer's cross-attention over each
    /// camera's patches) at the first step of a seeded episode: one row per checkpoint, the
    /// camera frames above their heat maps. Give a text- and a crop-instructed checkpoint to
    /// compare them, as the paper's Fig. 1 does.
    Attention(AttentionArgs),
}

#[derive(Args, Debug)]
struct AttentionArgs {
    /// VIRT policies (model.safetensors, checkpoint or run folders), one row each, in order.
    #[arg(long, required = true)]
    checkpoint: Vec<PathBuf>,
    /// Task (default: the first checkpoint's).
    #[arg(long)]
    task: Option<TaskKind>,
    /// Episode seed (the layout the policies see).
    #[arg(long, default_value_t = DEFAULT_EVAL_SEED)]
    seed: u64,
    /// Pixels per camera pixel in the figure.
    #[arg(long, default_value_t = 4)]
    scale: usize,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArgs,
}

/// Runs `vip viz`.
pub fn run(a: VizArgs) -> Result<()> {
    match a.command {
        VizCommand::Attention(a) => attention(a),
    }
}

fn attention(a: AttentionArgs) -> Result<()> {
    if !(1..=16).contains(&a.scale) {
        bail!("--scale {}: give 1 to 16", a.scale);
    }
    let mut rows = Vec::new();
    let mut task = a.task;
    for c in &a.checkpoint {
        let path = resolve_checkpoint(c)?;
        let runner = PolicyRunner::load(&path, &a.device.device()?)
            .with_context(|| format!("loading {}", path.display()))?;
        let t = match task {
            Some(t) => t,
            None => runner
                .spec()
                .task
                .clone()
                .context("the checkpoint does not name its task: pass --task")?
                .parse::<TaskKind>()?,
        };
        task = Some(t);
        let mut cfg = EvalConfig::new(t, 1);
        cfg.seed = a.seed;
        let map = attention_map(&runner, &cfg).with_context(|| path.display().to_string())?;
        println!(
            "row {}: {} ({}; {:.0} % of the attention on camera patches)",
            rows.len() + 1,
            path.display(),
            map.instruction,
            100.0 * map.camera_share
        );
        rows.push(map.image.upscale(a.scale));
    }
    let width = rows.iter().map(|r| r.width).max().unwrap_or(0);
    let gap = 2 * a.scale;
    let height = rows.iter().map(|r| r.height + gap).sum::<usize>() - gap;
    let mut figure = RgbImage::new(width, height);
    figure.data.fill(255);
    let mut y = 0;
    for r in &rows {
        figure.blit(&r.data, r.width, r.height, 0, y);
        y += r.height + gap;
    }
    figure.save_png(&a.out)?;
    println!("{}", a.out.display());
    Ok(())
}
