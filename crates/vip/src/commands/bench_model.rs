//! `vip bench model`: forward time (inference) and training-step time (the step training runs,
//! `vip_train::optim::step` — loss, backward, global-norm clipping, AdamW) of a policy preset on
//! a device (`--device`, burn's flex CPU backend by default).

use super::args::{parse_image_size, DeviceArgs, PresetArg};
use super::{load_preset, print_result};
use std::time::Instant;

use anyhow::Result;
use burn::module::Module;
use clap::{Args, Subcommand};
use serde::Serialize;
use vip_nn::policies::PolicyConfig;
use vip_nn::policy::{Batch, Policy};
use vip_train::optim::{adamw, step};
use vip_train::TrainConfig;

/// Arguments of `vip bench`.
#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(subcommand)]
    command: BenchCommand,
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// Time a policy's forward pass (batch 1) and training step (batch 8) on a device.
    Model(ModelArgs),
    /// Load-test a policy server: N concurrent clients on loopback, p50/p99 latency and throughput.
    Serve(super::serve::ServeBenchArgs),
}

/// Arguments of `vip bench model`.
#[derive(Args, Debug)]
struct ModelArgs {
    /// Preset name or a preset TOML file.
    #[arg(long, value_parser = PresetArg)]
    preset: String,
    /// Override the number of cameras.
    #[arg(long)]
    cameras: Option<usize>,
    /// Override the camera image size, WIDTHxHEIGHT.
    #[arg(long, value_parser = parse_image_size)]
    image_size: Option<(usize, usize)>,
    /// Timed repetitions of each measurement (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 3)]
    iters: usize,
    /// Samples of the timed forward pass.
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Samples of the timed training step.
    #[arg(long, default_value_t = 8)]
    train_batch: usize,
    #[command(flatten)]
    device: DeviceArgs,
    /// Sparse point flows per sample in the benchmark batches.
    #[arg(long, default_value_t = 32)]
    flows: usize,
    /// Print one JSON object last instead of the human summary.
    #[arg(long)]
    json: bool,
}

/// What `vip bench model --json` prints.
#[derive(Serialize, Debug)]
struct ModelReport {
    preset: String,
    kind: &'static str,
    device: String,
    threads: usize,
    cameras: usize,
    image: String,
    chunk: usize,
    parameters: usize,
    iters: usize,
    batch: usize,
    forward_ms: f64,
    train_batch: usize,
    train_step_ms: f64,
}

/// Runs `vip bench`.
pub fn run(args: BenchArgs) -> Result<()> {
    match args.command {
        BenchCommand::Model(a) => model(a),
        BenchCommand::Serve(a) => super::serve::bench(a),
    }
}

/// Applies `--cameras` / `--image-size` to the preset.
fn override_shapes(
    config: &mut PolicyConfig,
    cameras: Option<usize>,
    size: Option<(usize, usize)>,
) {
    let io = config.io_mut();
    if let Some(n) = cameras {
        io.cameras = n;
    }
    if let Some((w, h)) = size {
        io.image_width = w;
        io.image_height = h;
    }
}

fn median_ms(iters: usize, mut f: impl FnMut()) -> f64 {
    f(); // warm-up: allocator, thread pool, lazy weights
    let mut times: Vec<f64> = (0..iters.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(|a, b| a.total_cmp(b));
    times[times.len() / 2]
}

fn model(a: ModelArgs) -> Result<()> {
    let mut config = load_preset(&a.preset)?;
    override_shapes(&mut config, a.cameras, a.image_size);
    config.validate()?;
    let shapes = config.io().clone();
    let stages = config.stages();

    if a.batch == 0 || a.train_batch == 0 || a.batch > 4096 || a.train_batch > 4096 {
        anyhow::bail!("--batch and --train-batch must be in 1..=4096");
    }
    let device = a.device.device()?;
    device.seed(0);
    let policy = config.init(&device)?;
    let parameters = policy.num_params();
    let batch1 = Batch::random(&shapes, a.batch, a.flows, stages, &device);
    let forward_ms = median_ms(a.iters, || {
        let out = policy.predict_chunk(&batch1.observation, &batch1.instruction);
        let _ = out.into_data(); // wait for the result
    });
    drop(policy);

    let train_device = device.autodiff();
    let mut policy = Some(config.init(&train_device)?);
    let batch8 = Batch::random(&shapes, a.train_batch, a.flows, stages, &train_device);
    // The default training settings (AdamW betas, weight decay, clipping) at a small rate.
    let train = TrainConfig::default();
    let mut optim = adamw(&train);
    let train_ms = median_ms(a.iters, || {
        let policy_now = policy.take().expect("policy");
        let (p, out) = step(policy_now, &mut optim, &batch8, 1e-5, train.clip_grad_norm);
        let _ = out.loss.total.into_data();
        policy = Some(p);
    });

    let report = ModelReport {
        preset: a.preset.clone(),
        kind: config.kind(),
        device: a.device.device.to_string(),
        threads: rayon::current_num_threads(),
        cameras: shapes.cameras,
        image: format!("{}x{}", shapes.image_width, shapes.image_height),
        chunk: shapes.chunk,
        parameters,
        iters: a.iters,
        batch: a.batch,
        forward_ms,
        train_batch: a.train_batch,
        train_step_ms: train_ms,
    };
    print_result(a.json, &report, || {
        println!(
            "{} ({}, {} params, {} cameras {}, on {}): forward {:.1} ms (batch {}), train step {:.1} ms (batch {}), median of {}",
            report.preset, report.kind, report.parameters, report.cameras, report.image, report.device,
            forward_ms, a.batch, train_ms, a.train_batch, a.iters
        );
        Ok(())
    })
}
