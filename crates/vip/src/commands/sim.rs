//! `vip sim …`: the scripted expert's success rates, rendered contact sheets and episode
//! videos, and the simulator benchmark.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use rayon::prelude::*;
use serde::Serialize;
use vip_data::media::{Mp4Writer, RgbImage};
use vip_sim::camera::{CameraRig, Frames, RenderOptions};

use super::args::parse_image_size;
use vip_sim::env::{TabletopEnv, CONTROL_HZ};
use vip_sim::expert::{run_expert_episode, EpisodeOutcome};
use vip_sim::task::TaskKind;

use super::{print_result, progress_bar};

/// Arguments of `vip sim`.
#[derive(Args, Debug)]
pub struct SimArgs {
    #[command(subcommand)]
    command: SimCommand,
}

#[derive(Subcommand, Debug)]
enum SimCommand {
    /// Run the scripted expert over seeded episodes and report its success rate.
    Expert(ExpertArgs),
    /// Render the four cameras to a PNG contact sheet, and/or a whole expert episode to MP4.
    Render(RenderArgs),
    /// Measure physics steps/s, control steps/s with cameras, and ms per observation.
    Bench(BenchArgs),
}

/// Arguments of `vip sim expert`.
#[derive(Args, Debug)]
struct ExpertArgs {
    /// Task: move_box, transport_box, stack_boxes, or pretrain_mix (varied pre-training scenes).
    #[arg(long)]
    task: TaskKind,
    /// Number of episodes; episode k uses seed S + k.
    #[arg(long, default_value_t = 100)]
    episodes: u64,
    /// First seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Parallel workers (default: all cores).
    #[arg(long)]
    workers: Option<usize>,
    /// Print one JSON object last instead of the human summary.
    #[arg(long)]
    json: bool,
}

/// Arguments of `vip sim render`.
#[derive(Args, Debug)]
struct RenderArgs {
    /// Task: move_box, transport_box, stack_boxes, or pretrain_mix (varied pre-training scenes).
    #[arg(long)]
    task: TaskKind,
    /// Episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Contact sheet of the four cameras at the episode's start (PNG).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Video of a whole expert episode, the four cameras tiled 2x2 (MP4, H.264, 30 fps).
    #[arg(long)]
    video: Option<PathBuf>,
    /// Image size per camera, WIDTHxHEIGHT.
    #[arg(long, default_value = "154x112", value_parser = parse_image_size)]
    image_size: (usize, usize),
    /// Print one JSON object last.
    #[arg(long)]
    json: bool,
}

/// Arguments of `vip sim bench`.
#[derive(Args, Debug)]
struct BenchArgs {
    /// Task to simulate.
    #[arg(long, default_value = "stack_boxes")]
    task: TaskKind,
    /// Control steps per measurement.
    #[arg(long, default_value_t = 300)]
    steps: usize,
    /// Image size per camera, WIDTHxHEIGHT.
    #[arg(long, default_value = "154x112", value_parser = parse_image_size)]
    image_size: (usize, usize),
    /// Print one JSON object last.
    #[arg(long)]
    json: bool,
}

/// Runs `vip sim …`.
pub fn run(args: SimArgs) -> Result<()> {
    match args.command {
        SimCommand::Expert(a) => expert(a),
        SimCommand::Render(a) => render(a),
        SimCommand::Bench(a) => bench(a),
    }
}

#[derive(Serialize)]
struct ExpertReport {
    task: String,
    episodes: u64,
    first_seed: u64,
    success_rate: f64,
    successes: usize,
    mean_steps: f64,
    mean_steps_success: f64,
    failed_seeds: Vec<u64>,
    seconds: f64,
}

fn expert(a: ExpertArgs) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let workers = a.workers.unwrap_or_else(super::default_workers).max(1);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(workers).build()?;
    let bar = progress_bar(a.episodes, &format!("expert {}", a.task));
    let successes = AtomicUsize::new(0);
    let t = Instant::now();
    let outcomes: Vec<EpisodeOutcome> = pool.install(|| {
        (0..a.episodes)
            .into_par_iter()
            .map_init(
                || TabletopEnv::new(a.task),
                |env, k| -> Result<EpisodeOutcome> {
                    let env = env.as_mut().map_err(|e| anyhow::anyhow!("{e}"))?;
                    let o = run_expert_episode(env, a.seed + k, |_, _, _| Ok(()))?;
                    let s = successes.fetch_add(usize::from(o.success), Ordering::Relaxed)
                        + usize::from(o.success);
                    bar.inc(1);
                    bar.set_message(format!("{s} ok"));
                    Ok(o)
                },
            )
            .collect::<Result<Vec<_>>>()
    })?;
    bar.finish_and_clear();
    let n = outcomes.len() as f64;
    let ok: Vec<&EpisodeOutcome> = outcomes.iter().filter(|o| o.success).collect();
    let report = ExpertReport {
        task: a.task.to_string(),
        episodes: a.episodes,
        first_seed: a.seed,
        success_rate: ok.len() as f64 / n,
        successes: ok.len(),
        mean_steps: outcomes.iter().map(|o| o.steps as f64).sum::<f64>() / n,
        mean_steps_success: if ok.is_empty() {
            0.0
        } else {
            ok.iter().map(|o| o.steps as f64).sum::<f64>() / ok.len() as f64
        },
        failed_seeds: outcomes.iter().filter(|o| !o.success).map(|o| o.seed).collect(),
        seconds: t.elapsed().as_secs_f64(),
    };
    print_result(a.json, &report, || {
        println!(
            "{}: expert success {}/{} = {:.3}, mean {:.1} steps ({:.1} s at {} Hz); {:.1} s wall",
            report.task,
            report.successes,
            report.episodes,
            report.success_rate,
            report.mean_steps,
            report.mean_steps / CONTROL_HZ,
            CONTROL_HZ,
            report.seconds
        );
        if !report.failed_seeds.is_empty() {
            println!("failed seeds: {:?}", report.failed_seeds);
        }
        Ok(())
    })
}

fn check_extension(path: &std::path::Path, ext: &str, flag: &str) -> Result<()> {
    let ok = path.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case(ext));
    if !ok {
        bail!("{flag} {} must end in .{ext}", path.display());
    }
    Ok(())
}

#[derive(Serialize)]
struct RenderReport {
    task: String,
    seed: u64,
    image_size: String,
    instruction: String,
    contact_sheet: Option<String>,
    video: Option<String>,
    video_frames: Option<usize>,
    success: Option<bool>,
}

fn render(a: RenderArgs) -> Result<()> {
    if a.out.is_none() && a.video.is_none() {
        bail!("nothing to render: give --out FILE.png (contact sheet) and/or --video FILE.mp4 (expert episode)");
    }
    if let Some(p) = &a.out {
        check_extension(p, "png", "--out")?;
    }
    if let Some(p) = &a.video {
        check_extension(p, "mp4", "--video")?;
    }
    let (w, h) = a.image_size;
    let mut env = TabletopEnv::for_images(a.task, w, h)?;
    let layout = env.reset(a.seed);
    let mut rig = CameraRig::new(&mut env, w, h, RenderOptions::default())?;
    let mut report = RenderReport {
        task: a.task.to_string(),
        seed: a.seed,
        image_size: format!("{w}x{h}"),
        instruction: layout.text(),
        contact_sheet: None,
        video: None,
        video_frames: None,
        success: None,
    };
    if let Some(path) = &a.out {
        let frames = rig.render(&mut env)?;
        contact_sheet(&frames, 4).save_png(path).with_context(|| "writing the contact sheet")?;
        report.contact_sheet = Some(path.display().to_string());
    }
    if let Some(path) = &a.video {
        let bar = progress_bar(a.task.max_steps() as u64, "rendering episode");
        let mut writer: Option<Mp4Writer> = None;
        // The expert's callback fails only with simulator errors: a video error waits here.
        let mut written: vip_data::Result<()> = Ok(());
        let outcome = run_expert_episode(&mut env, a.seed, |env, _, _| {
            let sheet = contact_sheet(&rig.render(env)?, 2);
            if written.is_ok() {
                written = append_frame(&mut writer, path, &sheet);
            }
            bar.inc(1);
            Ok(())
        })?;
        bar.finish_and_clear();
        written?;
        let frames = writer.context("the episode produced no frames")?.finish()?;
        report.video = Some(path.display().to_string());
        report.video_frames = Some(frames);
        report.success = Some(outcome.success);
    }
    print_result(a.json, &report, || {
        println!("{} seed {}: \"{}\"", report.task, report.seed, report.instruction);
        if let Some(p) = &report.contact_sheet {
            println!("contact sheet: {p}");
        }
        if let (Some(p), Some(n), Some(s)) = (&report.video, report.video_frames, report.success) {
            println!("video: {p} ({n} frames, expert {})", if s { "succeeded" } else { "failed" });
        }
        Ok(())
    })
}

fn bench(a: BenchArgs) -> Result<()> {
    if a.steps == 0 {
        bail!("--steps must be at least 1");
    }
    let (w, h) = a.image_size;
    let report = vip_sim::bench::run(a.task, w, h, a.steps)?;
    print_result(a.json, &report, || {
        println!("{}", serde_json::to_string_pretty(&report)?);
        Ok(())
    })
}

/// The cameras of one observation on a grid `columns` wide.
fn contact_sheet(frames: &Frames, columns: usize) -> RgbImage {
    let images: Vec<&[u8]> = frames.cameras.iter().map(|c| c.rgb.as_slice()).collect();
    RgbImage::tile(&images, frames.width, frames.height, columns)
}

/// Appends `sheet` to the video, starting it at the first frame.
fn append_frame(
    writer: &mut Option<Mp4Writer>,
    path: &std::path::Path,
    sheet: &RgbImage,
) -> vip_data::Result<()> {
    let wr = match writer {
        Some(wr) => wr,
        None => writer.insert(Mp4Writer::create(path, sheet.width, sheet.height, CONTROL_HZ)?),
    };
    wr.write_frame(&sheet.data)
}
