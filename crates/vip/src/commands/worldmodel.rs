//! `vip worldmodel`: the future-frame predictor of the paper's Table 2 "Future" row. `train`
//! fits it on a dataset, `eval` judges it on held-out episodes; `vip eval --instruction future
//! --world-model RUN` instructs a policy with its predictions.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use vip_nn::worldmodel::WorldModelRunner;
use vip_train::worldmodel::{self, quality, FutureFrames, WorldModelTrainConfig};

use super::args::{parse_image_size, DeviceArgs};
use super::{print_result, progress_bar};

/// Arguments of `vip worldmodel`.
#[derive(Args, Debug)]
pub struct WorldModelArgs {
    #[command(subcommand)]
    command: WorldModelCommand,
}

#[derive(Subcommand, Debug)]
enum WorldModelCommand {
    /// Train a world model: from one camera's frame t and the robot state (no action), the
    /// frame t+K. A small conditional U-Net (three resolutions, the state as FiLM at the
    /// bottleneck, the output added to the input frame), not the paper's one-step diffusion
    /// translator. Writes world_model.safetensors and run.json into --out; the last
    /// --held-out episodes are not trained on.
    Train(TrainArgs),
    /// Judge a world model: PSNR and SSIM of its predictions against the true frame t+K, beside
    /// "the future equals the present" (frame t itself), per episode with a bootstrap 95 %
    /// interval of the gain; and a contact sheet (input | truth | prediction per row).
    Eval(EvalArgs),
}

#[derive(Args, Debug)]
struct TrainArgs {
    /// LeRobot dataset (e.g. from `vip collect`) with the camera and `observation.state`.
    #[arg(long)]
    dataset: PathBuf,
    /// Run folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Camera to predict (default: the `.front` camera, the policies' default crop camera).
    #[arg(long)]
    camera: Option<String>,
    /// Steps ahead (K); must equal the future offset of the policies it instructs (30 in
    /// `vip pretrain` and `vip finetune`, `future_offset` in a run's run.json).
    #[arg(long, default_value_t = 30)]
    horizon: usize,
    /// Model size WIDTHxHEIGHT, multiples of 4 (default: the camera's, rounded down).
    #[arg(long, value_parser = parse_image_size)]
    size: Option<(usize, usize)>,
    /// U-Net channels at full, half and quarter resolution (multiples of 8).
    #[arg(long, value_delimiter = ',', default_values_t = [16, 32, 64])]
    widths: Vec<usize>,
    /// Optimisation steps.
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// Pairs per step.
    #[arg(long, default_value_t = 16)]
    batch_size: usize,
    /// AdamW learning rate (constant).
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Seed of the weights and the batches.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Episodes at the end of the dataset kept out of training (judged by `eval`).
    #[arg(long, default_value_t = 10)]
    held_out: usize,
    #[command(flatten)]
    device: DeviceArgs,
    /// Print the run summary as one line of JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct EvalArgs {
    /// World-model run folder (or its world_model.safetensors).
    #[arg(long)]
    run: PathBuf,
    /// Dataset to judge on (default: the run's own, on its held-out episodes); another
    /// dataset is judged on all its episodes.
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Judge every N-th pair of each episode.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Contact sheet PNG (default: contact_sheet.png in the run folder).
    #[arg(long)]
    sheet: Option<PathBuf>,
    /// Pairs on the contact sheet.
    #[arg(long, default_value_t = 6)]
    sheet_rows: usize,
    #[command(flatten)]
    device: DeviceArgs,
    /// Print the report as one line of JSON.
    #[arg(long)]
    json: bool,
}

/// Runs `vip worldmodel`.
pub fn run(a: WorldModelArgs) -> Result<()> {
    match a.command {
        WorldModelCommand::Train(a) => train(a),
        WorldModelCommand::Eval(a) => eval(a),
    }
}

fn train(a: TrainArgs) -> Result<()> {
    let widths: [usize; 3] = a
        .widths
        .as_slice()
        .try_into()
        .map_err(|_| anyhow::anyhow!("--widths takes three numbers, e.g. 16,32,64"))?;
    let config = WorldModelTrainConfig {
        camera: a.camera.unwrap_or_default(),
        horizon: a.horizon,
        size: a.size,
        widths,
        steps: a.steps,
        batch_size: a.batch_size,
        lr: a.lr,
        seed: a.seed,
        held_out: a.held_out,
        device: a.device.device,
    };
    let bar = progress_bar(a.steps as u64, "world model");
    let run = worldmodel::train(&a.dataset, &config, &a.out, |step, loss| {
        bar.set_position(step as u64);
        bar.set_message(format!("loss {loss:.5}"));
    })
    .with_context(|| format!("training a world model on {}", a.dataset.display()))?;
    bar.finish_and_clear();
    print_result(a.json, &run, || {
        println!(
            "world model of {} (K = {}) in {}: loss {:.5} -> {:.5} over {} steps ({:.0} s, {} pairs); held out: episodes {:?}",
            run.camera,
            run.config.horizon,
            a.out.display(),
            run.loss_first,
            run.loss_last,
            run.config.steps,
            run.seconds,
            run.train_pairs,
            run.held_out_episodes
        );
        Ok(())
    })
}

fn eval(a: EvalArgs) -> Result<()> {
    let model = WorldModelRunner::load(&a.run, &a.device.device()?)?;
    let run_dir = if a.run.is_dir() {
        a.run.clone()
    } else {
        a.run.parent().map(PathBuf::from).unwrap_or_default()
    };
    let (dataset, held_out) = match &a.dataset {
        Some(d) => (d.clone(), None),
        None => {
            let run = worldmodel::read_run(&run_dir)
                .context("no --dataset given, so the run's own held-out episodes are judged")?;
            (run.dataset, Some(run.held_out_episodes))
        }
    };
    let (w, h) = (model.info.config.width, model.info.config.height);
    let data = FutureFrames::open(&dataset, &model.info.camera, Some((w, h)))
        .with_context(|| format!("reading {}", dataset.display()))?;
    let episodes: Vec<usize> = match held_out {
        Some(list) => {
            let found: Vec<usize> = (0..data.ds.episodes.len())
                .filter(|&e| list.contains(&data.ds.episodes[e].episode_index))
                .collect();
            if found.len() != list.len() {
                bail!(
                    "{} no longer holds the run's held-out episodes {list:?}; pass --dataset",
                    dataset.display()
                );
            }
            found
        }
        None => (0..data.ds.episodes.len()).collect(),
    };
    if episodes.is_empty() {
        bail!("no episodes to judge (the run held none out: pass --dataset)");
    }
    let sheet = a.sheet.clone().unwrap_or_else(|| run_dir.join("contact_sheet.png"));
    let report =
        quality::evaluate(&model, &data, &episodes, a.stride, Some((&sheet, a.sheet_rows)))?;
    print_result(a.json, &report, || {
        println!(
            "{} episodes, {} pairs of {} (K = {}):\n  PSNR  world model {:.2} dB, copy of the present {:.2} dB, gain {:+.2} dB [{:+.2}, {:+.2}]\n  SSIM  world model {:.4}, copy of the present {:.4}, gain {:+.4} [{:+.4}, {:+.4}]\ncontact sheet (input | truth | prediction): {}",
            report.episodes.len(),
            report.pairs,
            report.camera,
            report.horizon,
            report.psnr,
            report.copy_psnr,
            report.psnr - report.copy_psnr,
            report.psnr_gain_ci95.0,
            report.psnr_gain_ci95.1,
            report.ssim,
            report.copy_ssim,
            report.ssim - report.copy_ssim,
            report.ssim_gain_ci95.0,
            report.ssim_gain_ci95.1,
            sheet.display()
        );
        Ok(())
    })
}
