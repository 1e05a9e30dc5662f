//! `vip nn …`: the neural-net pieces on their own, e.g. the bare DINOv2 encoder on one image
//! so that parity with a reference implementation can be checked from outside the tests.

use super::args::{parse_image_size, DeviceArgs, PresetArg};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use burn::prelude::*;
use clap::{Args, Subcommand, ValueEnum};
use vip_nn::checkpoint::{self, DataSpec, NormStats};
use vip_nn::import::{self, RawTensor, TensorMap, VitFormat};
use vip_nn::policy::{normalize_rgb, resize_bilinear_rgb};

/// Arguments of `vip nn`.
#[derive(Args, Debug)]
pub struct NnArgs {
    #[command(subcommand)]
    command: NnCommand,
}

#[derive(Subcommand, Debug)]
enum NnCommand {
    /// Run a DINOv2 encoder on one image and write its final-norm tokens (cls + patches).
    Features(FeaturesArgs),
    /// Write a checkpoint of a preset with fresh random weights and a simulator data spec
    /// (to try `vip serve` and its clients before a trained checkpoint exists).
    Init(InitArgs),
}

/// Arguments of `vip nn init`.
#[derive(Args, Debug)]
struct InitArgs {
    /// Preset name, or a preset TOML file.
    #[arg(long, value_parser = PresetArg)]
    preset: String,
    /// Seed of the random weights.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output checkpoint (.safetensors); an existing file is not overwritten.
    #[arg(long)]
    out: PathBuf,
}

/// How `vip nn features` resizes the position embedding to the image's patch grid.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum Interpolation {
    /// As the checkpoint's format does.
    Auto,
    /// torch-hub/timm: a scale factor with the +0.1 offset.
    Hub,
    /// Hugging Face: the target size.
    Hf,
}

/// Arguments of `vip nn features`.
#[derive(Args, Debug)]
struct FeaturesArgs {
    /// DINOv2 checkpoint: .safetensors or PyTorch .pth (torch-hub, timm or Hugging Face names).
    #[arg(long)]
    weights: PathBuf,
    /// Key layout of the checkpoint (default: recognised from its keys).
    #[arg(long)]
    format: Option<VitFormat>,
    /// Input image (PNG, RGB/RGBA/gray, 8 or 16 bit).
    #[arg(long)]
    image: PathBuf,
    /// Resize the image to WIDTHxHEIGHT first (bilinear, half-pixel centres, no antialiasing);
    /// default: the image's own size (pixels past a multiple of the patch size are unused).
    #[arg(long, value_parser = parse_image_size)]
    image_size: Option<(usize, usize)>,
    /// Attention heads (cannot be read from the weights; default: width / 64 as in DINOv2).
    #[arg(long)]
    heads: Option<usize>,
    /// How the position embedding is resized.
    #[arg(long, value_enum, default_value_t = Interpolation::Auto)]
    interpolation: Interpolation,
    /// Output safetensors file; the tokens are the tensor `tokens`, `[1, 1 + patches, dim]`.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArgs,
}

/// Runs `vip nn`.
pub fn run(args: NnArgs) -> Result<()> {
    match args.command {
        NnCommand::Features(a) => features(a),
        NnCommand::Init(a) => init(a),
    }
}

/// Reads a PNG as interleaved RGB bytes, `(rgb, width, height)`.
fn read_png_rgb(path: &Path) -> Result<(Vec<u8>, usize, usize)> {
    let bytes = std::fs::read(path).with_context(|| format!("opening {}", path.display()))?;
    vip_data::arrow_io::decode_png(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: not a readable PNG ({e})", path.display()))
}

fn features(a: FeaturesArgs) -> Result<()> {
    let device = a.device.device()?;
    let (_, mut vit, _) = import::vit_from_file(&a.weights, a.format, a.heads, &device)
        .with_context(|| format!("loading {}", a.weights.display()))?;
    match a.interpolation {
        Interpolation::Auto => {}
        Interpolation::Hub => vit.interpolate_offset = 0.1,
        Interpolation::Hf => vit.interpolate_offset = 0.0,
    }

    let (mut rgb, mut w, mut h) = read_png_rgb(&a.image)?;
    if let Some((tw, th)) = a.image_size {
        rgb = resize_bilinear_rgb(&rgb, w, h, tw, th);
        (w, h) = (tw, th);
    }
    let pixels = normalize_rgb(&rgb, h, w);
    let input = Tensor::<4>::from_data(TensorData::new(pixels, [1, 3, h, w]), &device);
    vit.check_input(&input.dims())?;
    let tokens = vit.forward(input);
    let shape = tokens.dims().to_vec();
    let data = tokens
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let mut out = TensorMap::new();
    out.insert("tokens".to_string(), RawTensor { shape: shape.clone(), data });
    import::write_safetensors(&a.out, &out, Default::default())?;
    eprintln!("wrote tokens {shape:?} to {}", a.out.display());
    Ok(())
}

/// The simulator's cameras in the order `vip collect` writes them.
const SIM_CAMERAS: [&str; 4] = ["front", "left", "right", "hand"];

fn init(a: InitArgs) -> Result<()> {
    let config = super::load_preset(&a.preset)?;
    config.validate()?;
    if a.out.exists() {
        bail!("{} exists; choose another --out or remove it", a.out.display());
    }
    let io = config.io().clone();
    if io.cameras > SIM_CAMERAS.len() {
        bail!(
            "preset `{}` takes {} cameras; the simulator has {}",
            a.preset,
            io.cameras,
            SIM_CAMERAS.len()
        );
    }
    let cameras = SIM_CAMERAS[..io.cameras].iter().map(|c| format!("observation.images.{c}"));
    let spec = DataSpec::crop(cameras.collect(), vip_sim::env::CONTROL_HZ);
    let device = Device::flex();
    device.seed(a.seed);
    let policy = config.init(&device)?;
    let stats = NormStats::identity(io.action_dim, io.proprio_dim);
    checkpoint::save_with_spec(&a.out, &policy, &config, &stats, Some(&spec))
        .with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!("wrote random-weight {} ({}) to {}", a.preset, config.kind(), a.out.display());
    Ok(())
}
