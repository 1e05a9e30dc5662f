//! `vip dataset …`: summary, validation and loading benchmark of LeRobot v3.0 datasets.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::{Args, Subcommand};
use serde::Serialize;
use vip_data::LeRobotDataset;
use vip_nn::checkpoint::InstructionMode;
use vip_nn::policy::PolicyIo;
use vip_train::data::{Loader, TrainData};
use vip_train::TrainConfig;

use super::print_result;

/// Arguments of `vip dataset`.
#[derive(Args, Debug)]
pub struct DatasetArgs {
    #[command(subcommand)]
    command: DatasetCommand,
}

#[derive(Subcommand, Debug)]
enum DatasetCommand {
    /// Summarise a dataset: episodes, frames, fps, tasks, features, files.
    Info(InfoArgs),
    /// Validate everything and report every problem with its file (exit code 1 if any).
    Check(InfoArgs),
    /// Measure training-sample throughput: decode once, then the training loader's samples per
    /// second (fine-tuning batches with the future frame as instruction).
    Bench(BenchArgs),
}

#[derive(Args, Debug)]
struct InfoArgs {
    /// Dataset folder (the one holding meta/ and data/).
    dir: PathBuf,
    /// Print one JSON object last.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct BenchArgs {
    /// Dataset folder.
    dir: PathBuf,
    /// Samples per batch.
    #[arg(long, default_value_t = 64)]
    batch_size: usize,
    /// Batches to time.
    #[arg(long, default_value_t = 50)]
    batches: usize,
    /// Loader threads (default: all cores).
    #[arg(long)]
    workers: Option<usize>,
    /// Policy image size, WIDTHxHEIGHT, frames are resized to per sample (default: the
    /// dataset's own).
    #[arg(long, value_parser = super::args::parse_image_size)]
    image_size: Option<(usize, usize)>,
    /// Frame cache folder (default: decode into memory).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Print one JSON object last.
    #[arg(long)]
    json: bool,
}

/// Runs `vip dataset …`.
pub fn run(args: DatasetArgs) -> Result<()> {
    match args.command {
        DatasetCommand::Info(a) => info(a),
        DatasetCommand::Check(a) => check(a),
        DatasetCommand::Bench(a) => bench(a),
    }
}

#[derive(Serialize)]
struct FeatureLine {
    name: String,
    dtype: String,
    shape: Vec<usize>,
}

#[derive(Serialize)]
struct InfoReport {
    dataset: String,
    codebase_version: String,
    robot_type: Option<String>,
    fps: u32,
    episodes: usize,
    frames: usize,
    tasks: Vec<String>,
    cameras: Vec<String>,
    features: Vec<FeatureLine>,
    data_files: usize,
    droid: bool,
}

fn info(a: InfoArgs) -> Result<()> {
    let ds = LeRobotDataset::open(&a.dir)?;
    let files: std::collections::BTreeSet<_> =
        ds.episodes.iter().map(|e| (e.data_chunk, e.data_file)).collect();
    let r = InfoReport {
        dataset: a.dir.display().to_string(),
        codebase_version: ds.info.codebase_version.clone(),
        robot_type: ds.info.robot_type.clone(),
        fps: ds.info.fps,
        episodes: ds.episodes.len(),
        frames: ds.num_frames(),
        tasks: ds.tasks.clone(),
        cameras: ds
            .info
            .features
            .cameras()
            .map(|(n, f)| match f.camera_size() {
                Some((w, h)) => format!("{n} ({}, {w}x{h})", f.dtype),
                None => format!("{n} ({}, shape {:?})", f.dtype, f.shape),
            })
            .collect(),
        features: ds
            .info
            .features
            .iter()
            .map(|(n, f)| FeatureLine {
                name: n.into(),
                dtype: f.dtype.clone(),
                shape: f.shape.clone(),
            })
            .collect(),
        data_files: files.len(),
        droid: vip_data::droid::is_droid(&ds.info),
    };
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!(
        "{} (LeRobot {}, robot {})",
        r.dataset,
        r.codebase_version,
        r.robot_type.as_deref().unwrap_or("?")
    );
    println!(
        "{} episodes, {} frames at {} fps ({:.1} min), {} data file(s)",
        r.episodes,
        r.frames,
        r.fps,
        r.frames as f64 / r.fps as f64 / 60.0,
        r.data_files
    );
    println!("tasks ({}):", r.tasks.len());
    for t in r.tasks.iter().take(10) {
        println!("  {t}");
    }
    if r.tasks.len() > 10 {
        println!("  … {} more", r.tasks.len() - 10);
    }
    println!("features:");
    for f in &r.features {
        println!("  {:<40} {:<8} {:?}", f.name, f.dtype, f.shape);
    }
    Ok(())
}

fn check(a: InfoArgs) -> Result<()> {
    let problems = vip_data::check::check(&a.dir);
    if a.json {
        println!(
            "{}",
            serde_json::json!({"dataset": a.dir.display().to_string(), "valid": problems.is_empty(), "problems": problems})
        );
    } else if problems.is_empty() {
        println!("{}: valid", a.dir.display());
    } else {
        for p in &problems {
            println!("{}: {}", p.file, p.message);
        }
    }
    if !problems.is_empty() {
        bail!("{} problem(s) in {}", problems.len(), a.dir.display());
    }
    Ok(())
}

#[derive(Serialize)]
struct BenchReport {
    dataset: String,
    cameras: usize,
    image_size: String,
    frames: usize,
    decode_seconds: f64,
    decoded_frames_per_s: f64,
    batch_size: usize,
    batches: usize,
    workers: usize,
    samples_per_s: f64,
}

fn bench(a: BenchArgs) -> Result<()> {
    if a.batch_size == 0 || a.batches == 0 {
        bail!("--batch-size and --batches must be at least 1");
    }
    let ds = LeRobotDataset::open(&a.dir)?;
    let cameras = ds.info.features.cameras().count();
    let Some((_, first)) = ds.info.features.cameras().next() else {
        bail!("{} has no camera features", a.dir.display());
    };
    let Some(size) = a.image_size.or_else(|| first.camera_size()) else {
        bail!("{}: camera shape {:?} is not [height, width, 3]", a.dir.display(), first.shape);
    };
    let (w, h) = size;
    let workers = a.workers.unwrap_or_else(super::default_workers).max(1);
    // What `vip finetune --instruction future` loads: every camera, the future frame K steps
    // ahead (1 s for DROID) as instruction.
    let train = TrainConfig {
        batch_size: a.batch_size,
        workers,
        instruction: InstructionMode::Future,
        future_offset: if vip_data::droid::is_droid(&ds.info) {
            vip_data::droid::window_config().future_offset
        } else {
            TrainConfig::default().future_offset
        },
        ..TrainConfig::default()
    };
    let io = PolicyIo::new().with_cameras(cameras).with_image_width(w).with_image_height(h);
    drop(ds);
    let t = Instant::now();
    let data = TrainData::open(std::slice::from_ref(&a.dir), &train, &io, 0, a.cache.as_deref())?;
    let decode_seconds = t.elapsed().as_secs_f64();
    let frames_decoded = data.sets[0].frames.frames_decoded;
    let frames = data.sets[0].ds.num_frames();
    let mut loader =
        Loader::new(Arc::new(data), a.batch_size, train.seed, 0, workers, train.prefetch);
    loader.next_batch()?; // warm-up
    let t = Instant::now();
    for _ in 0..a.batches {
        loader.next_batch()?;
    }
    let secs = t.elapsed().as_secs_f64();
    let r = BenchReport {
        dataset: a.dir.display().to_string(),
        cameras,
        image_size: format!("{w}x{h}"),
        frames,
        decode_seconds,
        decoded_frames_per_s: frames_decoded as f64 / decode_seconds.max(1e-9),
        batch_size: a.batch_size,
        batches: a.batches,
        workers,
        samples_per_s: (a.batch_size * a.batches) as f64 / secs,
    };
    print_result(a.json, &r, || {
        println!("{}", serde_json::to_string_pretty(&r)?);
        Ok(())
    })
}
