//! `vip pretrain` and `vip finetune`: the two training stages of VIP, one loop
//! (`vip_train::trainer`), a progress bar and a JSON summary.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use vip_nn::checkpoint::{self, InstructionMode};
use vip_nn::import::VitFormat;
use vip_nn::policies::{paper_preset, PolicyConfig, Transfer};
use vip_nn::resnet::ResNetConfig;
use vip_nn::tokens::PixelMaskKind;
use vip_nn::DeviceSpec;
use vip_train::run::resolve_checkpoint;
use vip_train::trainer::{self, TrainEvent, TrainPlan};
use vip_train::{Stage, TrainConfig};

use super::args::{parse_image_size, policy_kind_parser, PresetArg};
use super::{load_preset, progress_bar};

/// Options both stages share.
#[derive(Args, Debug)]
pub struct CommonArgs {
    /// Training dataset (LeRobot v3.0 folder); repeat for a mix. The first one's statistics
    /// normalise actions and proprioception.
    #[arg(long = "dataset", required_unless_present = "resume")]
    datasets: Vec<PathBuf>,
    /// Run folder to create (checkpoints/, metrics.jsonl, run.json); with --resume, the run to continue.
    /// A folder whose run was stopped before its first checkpoint is started again by the same command.
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out from its last checkpoint, with the settings saved in its run.json
    /// (from step 0 if it was stopped before its first checkpoint; nothing to do if it finished).
    #[arg(long)]
    resume: bool,
    /// Policy kind, trained with its paper-size preset (virt: virt-s14; the others: the preset
    /// of the same name). Default: the CPU-sized virt-tiny preset.
    #[arg(long, conflicts_with = "preset", value_parser = policy_kind_parser())]
    policy: Option<String>,
    /// Policy preset name or a preset TOML file.
    #[arg(long, value_parser = PresetArg)]
    preset: Option<String>,
    /// Training settings TOML (the fields of vip_train::TrainConfig); flags below override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Optimiser steps.
    #[arg(long)]
    steps: Option<usize>,
    /// Samples per step.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Peak learning rate (AdamW, after warm-up; cosine decay by default).
    #[arg(long)]
    lr: Option<f64>,
    /// Warm-up steps.
    #[arg(long)]
    warmup_steps: Option<usize>,
    /// Seed of weights, shuffling and masking.
    #[arg(long)]
    seed: Option<u64>,
    /// Checkpoint every N steps (and at the end).
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Write a metrics line every N steps.
    #[arg(long)]
    log_every: Option<usize>,
    /// Data-loading threads.
    #[arg(long)]
    workers: Option<usize>,
    /// Policy cameras, comma-separated (`front,hand` or full feature names); default: the
    /// preset's camera count, front first.
    #[arg(long, value_delimiter = ',')]
    cameras: Option<Vec<String>>,
    /// Override the preset's action chunk length T.
    #[arg(long)]
    chunk: Option<usize>,
    /// Override the preset's proprioception history length (1 = the current state only).
    #[arg(long)]
    history: Option<usize>,
    /// Override the preset's policy image size, WIDTHxHEIGHT (camera frames are resized to it).
    #[arg(long, value_parser = parse_image_size)]
    image_size: Option<(usize, usize)>,
    /// Override the preset's instruction image size, WIDTHxHEIGHT (crops are resized to it).
    #[arg(long, value_parser = parse_image_size)]
    instruction_size: Option<(usize, usize)>,
    /// Gaussian noise (std, in normalised units) added to the proprioception of training samples.
    #[arg(long)]
    proprio_noise: Option<f32>,
    /// Predict end-effector positions relative to the current one (needs observation.ee_pose).
    #[arg(long)]
    relative_actions: bool,
    /// Leave out the samples where the demonstrator holds still (the action stays within 1 mm
    /// for 4 steps): a policy that sees only the current state cannot tell how long a pause has
    /// lasted.
    #[arg(long)]
    skip_idle: bool,
    /// Train on the first ⌈F · E⌉ of each dataset's E episodes (0 < F <= 1; the data-scaling
    /// study); the normalisation statistics stay the whole dataset's.
    #[arg(long)]
    episode_fraction: Option<f64>,
    /// VIRT: encode the images with a ResNet18 (torchvision's widths, BatchNorm) instead of the
    /// ViT, each position of its last feature map a token: the ablation without DINOv2 (paper
    /// Table 3's first row). Set when the policy is built (pre-training or --from-scratch).
    #[arg(long)]
    resnet_encoder: bool,
    /// VIRT: train with a plain L1 loss instead of the Laplacian uncertainty (the ablation).
    #[arg(long)]
    no_uncertainty: bool,
    /// VIRT: how training camera images are masked (the paper's: random pixels, ratio 0.5).
    #[arg(long, value_enum)]
    pixel_mask: Option<PixelMaskArg>,
    /// VIRT: fraction τ of the pixels --pixel-mask hides.
    #[arg(long)]
    pixel_mask_ratio: Option<f64>,
    /// Memory-map decoded frames in this folder instead of holding them in memory.
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Where to train (cpu, wgpu, wgpu:N, cuda, cuda:N; default cpu); several, comma-separated,
    /// train data-parallel: each step's batch is split over them and their gradients summed on
    /// the first. wgpu and cuda need a binary built with that feature (README, Devices). With
    /// --resume: continue there (checkpoints do not depend on the device; run.json is updated).
    #[arg(
        long,
        visible_alias = "devices",
        value_delimiter = ',',
        value_name = "DEVICE[,DEVICE...]"
    )]
    device: Option<Vec<DeviceSpec>>,
    /// Start VIRT's ViT encoder from these weights (DINOv2 layouts: Hugging Face `Dinov2Model`,
    /// timm or torch-hub; .safetensors or .pth, as `vip nn features` reads). The position
    /// embedding is resized to the policy's grid; every other tensor must match the preset's
    /// encoder. run.json records the file's sha256. With --from, the pre-trained checkpoint's
    /// encoder replaces them.
    #[arg(long)]
    encoder_weights: Option<PathBuf>,
    /// Layout of --encoder-weights (default: detected from the tensor names).
    #[arg(long, value_enum, requires = "encoder_weights")]
    encoder_format: Option<VitFormat>,
    /// Stop this call after N steps in total (the run stays resumable).
    #[arg(long, hide = true)]
    stop_after: Option<usize>,
    /// Print one JSON object last.
    #[arg(long)]
    json: bool,
}

/// Arguments of `vip pretrain`.
#[derive(Args, Debug)]
pub struct PretrainArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// Train on the future frame alone (the "F" ablation): no point flows.
    #[arg(long)]
    no_flows: bool,
    /// Train on the point flows alone (the "S" ablation): no future frame as instruction.
    #[arg(long, conflicts_with = "no_flows")]
    no_future: bool,
}

/// How VIRT masks its training images (`--pixel-mask`).
#[derive(ValueEnum, Clone, Copy, Debug)]
enum PixelMaskArg {
    /// No masking.
    None,
    /// Independent pixels (the paper's).
    Random,
    /// GridMask squares.
    Grid,
    /// Whole 14x14 patches.
    Patch,
}

impl From<PixelMaskArg> for PixelMaskKind {
    fn from(a: PixelMaskArg) -> Self {
        match a {
            PixelMaskArg::None => PixelMaskKind::None,
            PixelMaskArg::Random => PixelMaskKind::Random,
            PixelMaskArg::Grid => PixelMaskKind::Grid,
            PixelMaskArg::Patch => PixelMaskKind::Patch,
        }
    }
}

/// Arguments of `vip finetune`.
#[derive(Args, Debug)]
pub struct FinetuneArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// Pre-trained checkpoint (file, checkpoint folder or run folder): its encoder and decoder
    /// are loaded, the rest starts fresh. The preset defaults to the checkpoint's.
    #[arg(long, conflicts_with = "from_scratch", required_unless_present_any = ["from_scratch", "resume"])]
    from: Option<PathBuf>,
    /// Start from random weights (the "without pre-training" rows).
    #[arg(long)]
    from_scratch: bool,
    /// What --from loads: encoder-decoder (the policy's choice, as the authors' code: VIRT's
    /// encoder, input projection and decoder) or all-but-heads (everything except the output
    /// heads). run.json's `started_from` lists what was loaded and what started fresh.
    #[arg(long, value_enum, default_value_t = Transfer::EncoderDecoder, conflicts_with = "from_scratch")]
    transfer: Transfer,
    /// Instruction: crop (target crop from the dataset's boxes), future (ground-truth future
    /// frame), none, or text (VIRT only: the episode's task string, per stage the part split at
    /// ", then ", as an all-MiniLM-L6-v2 embedding from `make setup`'s
    /// third_party/text/all-minilm-l6-v2, or the folder $VIP_TEXT_ENCODER names).
    #[arg(long, default_value = "crop")]
    instruction: InstructionMode,
    /// Camera the target crop comes from (default: the first policy camera).
    #[arg(long)]
    crop_camera: Option<String>,
    /// Enlarge the target box by this factor about its centre before cropping.
    #[arg(long)]
    crop_expand: Option<f32>,
    /// Target boxes from a box file instead of the dataset's `sim.target_bbox`: CSV with the
    /// header `episode_index,frame_index,camera,x1,y1,x2,y2` (pixels of that camera's images;
    /// more columns are ignored), e.g. your labels or `vip boxes --detector` output. Give one
    /// per --dataset, in the same order.
    #[arg(long)]
    boxes: Vec<PathBuf>,
}

/// Applies --chunk / --image-size / --instruction-size and VIRT's loss and masking flags to a
/// policy config.
fn override_policy(mut config: PolicyConfig, a: &CommonArgs) -> Result<PolicyConfig> {
    let virt_only = a.no_uncertainty
        || a.pixel_mask.is_some()
        || a.pixel_mask_ratio.is_some()
        || a.resnet_encoder;
    match &mut config {
        PolicyConfig::Virt(v) => {
            if a.resnet_encoder {
                v.resnet = Some(ResNetConfig::new());
            }
            if a.no_uncertainty {
                v.use_uncertainty = false;
            }
            if let Some(m) = a.pixel_mask {
                v.pixel_mask = m.into();
            }
            if let Some(r) = a.pixel_mask_ratio {
                v.pixel_mask_ratio = r;
            }
        }
        other if virt_only => bail!(
            "--resnet-encoder, --no-uncertainty, --pixel-mask and --pixel-mask-ratio are VIRT settings; this policy is {}",
            other.kind()
        ),
        _ => {}
    }
    let io = config.io_mut();
    if let Some(t) = a.chunk {
        io.chunk = t;
    }
    if let Some(h) = a.history {
        io.history = h;
    }
    if let Some((w, h)) = a.image_size {
        (io.image_width, io.image_height) = (w, h);
    }
    if let Some((w, h)) = a.instruction_size {
        (io.instruction_width, io.instruction_height) = (w, h);
    }
    config.validate()?;
    Ok(config)
}

fn policy_config(a: &CommonArgs, from: Option<&PathBuf>) -> Result<PolicyConfig> {
    if let Some(kind) = &a.policy {
        let name = paper_preset(kind).with_context(|| format!("unknown policy kind `{kind}`"))?;
        return load_preset(name);
    }
    if let Some(p) = &a.preset {
        return load_preset(p);
    }
    if let Some(from) = from {
        let path = resolve_checkpoint(from)?;
        return Ok(checkpoint::load(&path, &burn::prelude::Device::flex())
            .with_context(|| format!("reading the pre-trained checkpoint {}", path.display()))?
            .config);
    }
    load_preset("virt-tiny")
}

fn train_config(a: &CommonArgs, stage: Stage) -> Result<TrainConfig> {
    let mut c = match &a.config {
        Some(p) => TrainConfig::from_file(p)?,
        None => TrainConfig::default(),
    };
    c.stage = stage;
    if a.relative_actions {
        c.relative_actions = true;
    }
    if a.skip_idle {
        c.skip_idle = true;
    }
    macro_rules! set {
        ($($f:ident),*) => { $( if let Some(v) = a.$f.clone() { c.$f = v; } )* };
    }
    set!(
        proprio_noise,
        steps,
        batch_size,
        lr,
        warmup_steps,
        seed,
        checkpoint_every,
        log_every,
        workers,
        cameras,
        episode_fraction
    );
    if let Some(d) = &a.device {
        c.devices = d.clone();
    }
    c.validate()?;
    Ok(c)
}

/// Runs `vip pretrain`.
pub fn pretrain(a: PretrainArgs) -> Result<()> {
    if a.common.resume {
        return resume(&a.common);
    }
    let mut train = train_config(&a.common, Stage::Pretrain)?;
    if a.no_flows {
        train.use_flows = false;
    }
    if a.no_future {
        train.use_future = false;
    }
    let plan = TrainPlan {
        datasets: a.common.datasets.clone(),
        policy: override_policy(policy_config(&a.common, None)?, &a.common)?,
        train,
        out: a.common.out.clone(),
        init_from: None,
        transfer: Transfer::default(),
        cache_dir: a.common.cache.clone(),
        encoder_weights: a.common.encoder_weights.clone(),
        encoder_format: a.common.encoder_format,
    };
    run_plan(&plan, &a.common)
}

/// Runs `vip finetune`.
pub fn finetune(a: FinetuneArgs) -> Result<()> {
    if a.common.resume {
        return resume(&a.common);
    }
    if a.common.resnet_encoder && a.from.is_some() {
        bail!("--resnet-encoder builds a new encoder: set it when pre-training, or with --from-scratch");
    }
    let mut train = train_config(&a.common, Stage::Finetune)?;
    train.instruction = a.instruction;
    if let Some(c) = &a.crop_camera {
        train.crop_camera = c.clone();
    }
    if let Some(e) = a.crop_expand {
        train.crop_expand = e;
    }
    if !a.boxes.is_empty() {
        if train.instruction != InstructionMode::Crop {
            bail!("--boxes gives crop boxes: it needs --instruction crop");
        }
        train.boxes =
            a.boxes.iter().map(|p| std::path::absolute(p).unwrap_or_else(|_| p.clone())).collect();
    }
    train.validate()?;
    let plan = TrainPlan {
        datasets: a.common.datasets.clone(),
        policy: override_policy(policy_config(&a.common, a.from.as_ref())?, &a.common)?,
        train,
        out: a.common.out.clone(),
        init_from: a.from.clone(),
        transfer: a.transfer,
        cache_dir: a.common.cache.clone(),
        encoder_weights: a.common.encoder_weights.clone(),
        encoder_format: a.common.encoder_format,
    };
    run_plan(&plan, &a.common)
}

fn run_plan(plan: &TrainPlan, a: &CommonArgs) -> Result<()> {
    let mut events = Progress::new(plan.train.stage.name());
    let summary = trainer::train(plan, a.stop_after, &mut |e| events.on(e))?;
    events.finish();
    report(&summary, a.json)
}

fn resume(a: &CommonArgs) -> Result<()> {
    let mut events = Progress::new("resume");
    let summary =
        trainer::resume(&a.out, a.cache.as_deref(), a.device.as_deref(), a.stop_after, &mut |e| {
            events.on(e)
        })?;
    events.finish();
    report(&summary, a.json)
}

fn report(s: &trainer::TrainSummary, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(s)?);
    } else {
        println!(
            "{} done: {} steps ({} now), loss {:.4} -> {:.4}, {:.1} samples/s, {:.1} % waiting for data; checkpoint {}",
            s.stage.name(),
            s.steps,
            s.steps_this_call,
            s.loss_first_tenth,
            s.loss_last_tenth,
            s.samples_per_s,
            100.0 * s.data_wait_fraction,
            s.checkpoint.display()
        );
        println!("plot the curves with: vip plot {}", s.run.display());
    }
    Ok(())
}

/// Progress bar fed by trainer events.
struct Progress {
    what: String,
    bar: Option<indicatif::ProgressBar>,
}

impl Progress {
    fn new(what: &str) -> Self {
        Self { what: what.to_string(), bar: None }
    }

    fn on(&mut self, e: &TrainEvent) {
        match e {
            TrainEvent::Started { start, total, samples, parameters } => {
                let bar = progress_bar(*total as u64, &self.what);
                bar.set_position(*start as u64);
                bar.println(format!(
                    "{} samples, {parameters} parameters, steps {start}..{total}",
                    samples
                ));
                self.bar = Some(bar);
            }
            TrainEvent::Step(m) => {
                if let Some(bar) = &self.bar {
                    bar.set_position(m.step as u64);
                    bar.set_message(format!(
                        "loss {:.4} lr {:.1e} {:.1} samples/s data-wait {:.0}%",
                        m.loss,
                        m.lr,
                        m.samples_per_s,
                        100.0 * m.data_wait_fraction
                    ));
                }
            }
            TrainEvent::Checkpoint(dir) => {
                if let Some(bar) = &self.bar {
                    bar.println(format!("checkpoint {}", dir.display()));
                }
            }
        }
    }

    fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
