//! `vip collect`: scripted-expert demonstrations written as a LeRobot v3.0 dataset.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, ValueEnum};
use vip_collect::collect::{collect, CollectConfig, DEFAULT_TAIL_SECONDS};
use vip_data::media::VideoCodec;
use vip_data::Storage;
use vip_sim::camera::parse_image_size;
use vip_sim::task::TaskKind;

use super::{default_workers, print_result, progress_bar};

/// How cameras are stored (`vip collect`, `vip teleop`).
#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum StorageArg {
    /// H.264 MP4 per camera, many episodes per file (LeRobot's default layout).
    Video,
    /// PNG bytes inside the data parquet.
    Image,
}

impl From<StorageArg> for Storage {
    fn from(a: StorageArg) -> Self {
        match a {
            StorageArg::Video => Storage::Video(VideoCodec::H264),
            StorageArg::Image => Storage::Image,
        }
    }
}

/// Which layouts and how the cameras are recorded: shared by `vip collect` and `vip teleop`,
/// whose datasets are alike.
#[derive(Args, Debug)]
pub(crate) struct RecordingArgs {
    /// Seed of the first episode's layout; each next episode (for teleop: each saved or
    /// discarded one) takes the next seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Camera image size, WIDTHxHEIGHT.
    #[arg(long, default_value = "154x112", value_parser = |s: &str| parse_image_size(s).map_err(|e| e.to_string()))]
    pub image_size: (usize, usize),
    /// Camera storage.
    #[arg(long, value_enum, default_value_t = StorageArg::Video)]
    pub storage: StorageArg,
}

/// Arguments of `vip collect`.
#[derive(Args, Debug)]
pub struct CollectArgs {
    /// Task: move_box, transport_box, stack_boxes, or pretrain_mix (varied pre-training scenes).
    #[arg(long)]
    task: TaskKind,
    /// Episodes to run; episode k uses seed S + k (failed expert episodes are skipped).
    #[arg(long)]
    episodes: usize,
    /// Output dataset folder; must not exist. Written as .NAME.partial and renamed at the end; the
    /// same command again on the finished folder has nothing to do (other settings are refused).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    recording: RecordingArgs,
    /// Parallel simulators (default: all cores).
    #[arg(long)]
    workers: Option<usize>,
    /// Seconds the expert keeps acting after success (the release and retreat), within the
    /// task's time limit; 0 ends each episode at the first successful step.
    #[arg(long, default_value_t = DEFAULT_TAIL_SECONDS, allow_negative_numbers = true)]
    tail_seconds: f64,
    /// Print one JSON object last.
    #[arg(long)]
    json: bool,
}

/// Runs `vip collect`.
pub fn run(a: CollectArgs) -> Result<()> {
    let cfg = CollectConfig {
        task: a.task,
        episodes: a.episodes,
        seed: a.recording.seed,
        image_size: a.recording.image_size,
        storage: a.recording.storage.into(),
        workers: a.workers.unwrap_or_else(default_workers).max(1),
        out: a.out,
        tail_seconds: a.tail_seconds,
    };
    let bar = progress_bar(cfg.episodes as u64, &format!("collect {}", cfg.task));
    let summary = collect(&cfg, |done, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    print_result(a.json, &summary, || {
        println!(
            "{}: {} episodes, {} frames in {:.1} s{}",
            summary.dataset,
            summary.episodes,
            summary.frames,
            summary.seconds,
            if summary.failed_seeds.is_empty() {
                String::new()
            } else {
                format!("; expert failed on seeds {:?} (skipped)", summary.failed_seeds)
            }
        );
        Ok(())
    })
}
