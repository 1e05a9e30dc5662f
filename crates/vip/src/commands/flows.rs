//! `vip flows …`: extract sparse point flows into a dataset's `flows/` sidecar, draw them,
//! and benchmark the trackers.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use serde::Serialize;
use vip_data::frames::FrameStore;
use vip_data::media::{Mp4Writer, RgbImage};
use vip_data::LeRobotDataset;
use vip_flow::extract::FlowConfig;
use vip_flow::klt::KltTracker;
use vip_flow::sim::SimTracker;
use vip_flow::store::{extract_dataset, extract_episode, ExtractPlan, FlowSidecar};
use vip_flow::tracker::Tracker;
use vip_flow::viz::draw_flows;

use super::{default_workers, print_result, progress_bar};

/// Arguments of `vip flows`.
#[derive(Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
pub struct FlowsArgs {
    #[command(subcommand)]
    command: Option<FlowsCommand>,
    #[command(flatten)]
    extract: ExtractArgs,
}

#[derive(Subcommand, Debug)]
enum FlowsCommand {
    /// Draw an episode's stored flows over its frames (PNG: first usable clip; MP4: every clip).
    Viz(VizArgs),
    /// Clips per second per core for each tracker, and KLT's agreement with the simulator's
    /// exact flows (median error, precision/recall of "moving") on simulator datasets.
    Bench(FlowBenchArgs),
}

/// Extraction (the default action of `vip flows`).
#[derive(Args, Debug)]
struct ExtractArgs {
    /// Dataset folder; flows go to DIR/flows/.
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Tracker: klt (any dataset), sim (exact; datasets from `vip collect`), or onnx:MODEL.onnx
    /// (build with `--features onnx`; ONNX Runtime from `make setup-onnx` or ORT_DYLIB_PATH).
    /// ONNX contract: inputs video [1,T,3,H,W] float 0..255 and queries [1,N,3] (t, x, y in
    /// pixels); outputs tracks [1,T,N,2] (x, y) and visibility [1,T,N].
    #[arg(long, default_value = "klt")]
    tracker: String,
    /// Part of the episodes to process, I/N (episodes at positions I mod N); parts can run on
    /// different machines and are resumable.
    #[arg(long, default_value = "0/1")]
    shard: String,
    /// Parallel workers (default: all cores).
    #[arg(long)]
    workers: Option<usize>,
    /// Cameras, comma-separated feature names (default: all cameras).
    #[arg(long, value_delimiter = ',')]
    cameras: Vec<String>,
    /// K: frames between current and future frame.
    #[arg(long, default_value_t = FlowConfig::default().future_offset)]
    future: usize,
    /// Points kept per clip and camera.
    #[arg(long, default_value_t = FlowConfig::default().budget)]
    budget: usize,
    /// Grid points per side.
    #[arg(long, default_value_t = FlowConfig::default().grid)]
    grid: usize,
    /// A clip starts every STRIDE frames.
    #[arg(long, default_value_t = FlowConfig::default().clip_stride)]
    stride: usize,
    /// Print one JSON object last.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct VizArgs {
    /// Dataset folder (with flows/).
    #[arg(long)]
    dataset: PathBuf,
    /// Episode index.
    #[arg(long, default_value_t = 0)]
    episode: i64,
    /// Output .png or .mp4.
    #[arg(long)]
    out: PathBuf,
    /// Enlargement of the frames.
    #[arg(long, default_value_t = 3)]
    scale: usize,
}

#[derive(Args, Debug)]
struct FlowBenchArgs {
    /// Dataset to use (default: collect a one-episode move_box dataset in a temp folder).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Episodes to time per tracker.
    #[arg(long, default_value_t = 1)]
    episodes: usize,
    /// Print one JSON object last.
    #[arg(long)]
    json: bool,
}

/// Runs `vip flows …`.
pub fn run(args: FlowsArgs) -> Result<()> {
    match args.command {
        Some(FlowsCommand::Viz(a)) => viz(a),
        Some(FlowsCommand::Bench(a)) => bench(a),
        None => extract(args.extract),
    }
}

fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let (i, n) =
        s.split_once('/').with_context(|| format!("--shard '{s}': expected I/N, e.g. 0/4"))?;
    let (i, n): (usize, usize) = (
        i.trim().parse().with_context(|| format!("--shard '{s}'"))?,
        n.trim().parse().with_context(|| format!("--shard '{s}'"))?,
    );
    if n == 0 || i >= n {
        bail!("--shard {s}: expected I/N with 0 <= I < N");
    }
    Ok((i, n))
}

/// Makes a new tracker each call (one per worker thread).
type TrackerFactory = Box<dyn Fn() -> vip_flow::Result<Box<dyn Tracker>> + Sync>;

/// Makes a tracker by name on the calling thread.
fn tracker_factory(
    name: &str,
    ds: &Arc<LeRobotDataset>,
    cameras: &[String],
    w: usize,
    h: usize,
) -> Result<TrackerFactory> {
    match name {
        "klt" => Ok(Box::new(|| Ok(Box::new(KltTracker::default()) as Box<dyn Tracker>))),
        "sim" => {
            let (ds, cameras) = (ds.clone(), cameras.to_vec());
            // Fail early, on this thread, with the reason.
            SimTracker::new(ds.clone(), &cameras, w, h)?;
            Ok(Box::new(move || {
                Ok(Box::new(SimTracker::new(ds.clone(), &cameras, w, h)?) as Box<dyn Tracker>)
            }))
        }
        other if other.starts_with("onnx:") => {
            let path = PathBuf::from(&other[5..]);
            if !path.is_file() {
                bail!("--tracker {other}: no such file {}", path.display());
            }
            onnx_factory(path)
        }
        other => bail!("unknown tracker '{other}': expected klt, sim or onnx:PATH"),
    }
}

#[cfg(feature = "onnx")]
fn onnx_factory(model: PathBuf) -> Result<TrackerFactory> {
    let lib = vip_flow::onnx::default_library();
    vip_flow::onnx::OnnxTracker::load(&lib, &model)?; // check the model once, with a clear error
    Ok(Box::new(move || {
        Ok(Box::new(vip_flow::onnx::OnnxTracker::load(&lib, &model)?) as Box<dyn Tracker>)
    }))
}

#[cfg(not(feature = "onnx"))]
fn onnx_factory(_model: PathBuf) -> Result<TrackerFactory> {
    bail!("--tracker onnx:PATH needs a build with the `onnx` feature: `make setup-onnx && cargo build --release -p vip --features onnx`")
}

fn dataset_cameras(ds: &LeRobotDataset, wanted: &[String]) -> Result<(Vec<String>, usize, usize)> {
    let all: Vec<String> = ds.info.features.cameras().map(|(n, _)| n.to_string()).collect();
    if all.is_empty() {
        bail!("{} has no camera features", ds.root.display());
    }
    let cams = if wanted.is_empty() {
        all.clone()
    } else {
        wanted
            .iter()
            .map(|c| {
                ds.resolve_camera(c).with_context(|| {
                    format!(
                        "camera '{c}' is not in {}: it has {}",
                        ds.root.display(),
                        all.join(", ")
                    )
                })
            })
            .collect::<Result<Vec<_>>>()?
    };
    let spec = ds.info.features.get(&cams[0]).expect("camera");
    Ok((cams, spec.shape[1], spec.shape[0]))
}

fn extract(a: ExtractArgs) -> Result<()> {
    let Some(dir) = a.dataset else {
        bail!("--dataset DIR is required (or use `vip flows viz|bench`)")
    };
    let shard = parse_shard(&a.shard)?;
    let ds = Arc::new(LeRobotDataset::open(&dir)?);
    let (cameras, w, h) = dataset_cameras(&ds, &a.cameras)?;
    let cfg = FlowConfig {
        future_offset: a.future,
        budget: a.budget,
        grid: a.grid,
        clip_stride: a.stride,
        ..FlowConfig::default()
    };
    let make = tracker_factory(&a.tracker, &ds, &cameras, w, h)?;
    let frames = Arc::new(FrameStore::build(&ds, &cameras, w, h, None)?);
    let workers = a.workers.unwrap_or_else(default_workers);
    let bar = progress_bar(0, &format!("flows {}", a.tracker));
    let plan = ExtractPlan { config: &cfg, tracker: &a.tracker, shard, workers };
    let summary = extract_dataset(ds, frames, &plan, &*make, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    print_result(a.json, &summary, || {
        println!(
            "{}: {} episodes done ({} already there), {} clips x cameras, {} usable; {}/{} episodes of the dataset have flows; {:.1} s",
            dir.display(),
            summary.episodes_done,
            summary.episodes_skipped,
            summary.clips,
            summary.usable,
            summary.episodes_complete,
            summary.episodes_total,
            summary.seconds
        );
        Ok(())
    })
}

fn viz(a: VizArgs) -> Result<()> {
    let ext = a.out.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    if ext != "png" && ext != "mp4" {
        bail!("--out {} must end in .png or .mp4", a.out.display());
    }
    let ds = LeRobotDataset::open(&a.dataset)?;
    let side = FlowSidecar::open(&a.dataset)?;
    let e = ds
        .episodes
        .iter()
        .position(|e| e.episode_index == a.episode)
        .with_context(|| format!("episode {} is not in {}", a.episode, a.dataset.display()))?;
    let ep = &ds.episodes[e];
    let (w, h) = (side.meta.width, side.meta.height);
    let frames = FrameStore::build(&ds, &side.meta.cameras, w, h, None)?;
    let starts: Vec<usize> = side
        .clips
        .keys()
        .filter(|(r, c)| *c == 0 && *r >= ep.from_index && *r < ep.to_index)
        .map(|(r, _)| *r)
        .collect();
    if starts.is_empty() {
        bail!(
            "episode {} has no flows yet: run `vip flows --dataset {}`",
            a.episode,
            a.dataset.display()
        );
    }
    let s = a.scale.max(1);
    let render = |row: usize| -> RgbImage {
        let n = side.meta.cameras.len();
        let mut sheet = RgbImage::new(n * w * s + (n - 1) * 2, h * s);
        sheet.data.fill(255);
        for cam in 0..n {
            let mut img =
                RgbImage { width: w, height: h, data: frames.frame(cam, row).to_vec() }.upscale(s);
            if let Some(f) = side.clips.get(&(row, cam)) {
                draw_flows(&mut img, f, side.meta.config.time_samples, s as f32);
            }
            sheet.blit(&img.data, img.width, img.height, cam * (w * s + 2), 0);
        }
        sheet
    };
    if ext == "png" {
        let row = starts
            .iter()
            .copied()
            .find(|r| {
                (0..side.meta.cameras.len())
                    .any(|c| side.clips.get(&(*r, c)).is_some_and(|f| f.usable))
            })
            .unwrap_or(starts[0]);
        render(row).save_png(&a.out)?;
        println!(
            "{}: episode {} frame {} with its flows",
            a.out.display(),
            a.episode,
            row - ep.from_index
        );
    } else {
        let first = render(starts[0]);
        let mut wr = Mp4Writer::create(&a.out, first.width, first.height, 5.0)?;
        for &r in &starts {
            wr.write_frame(&render(r).data)?;
        }
        let n = wr.finish()?;
        println!("{}: {n} clips of episode {}", a.out.display(), a.episode);
    }
    Ok(())
}

#[derive(Serialize)]
struct TrackerBench {
    tracker: String,
    clips: usize,
    seconds: f64,
    clips_per_s_per_core: f64,
}

fn bench(a: FlowBenchArgs) -> Result<()> {
    let tmp;
    let dir = match a.dataset {
        Some(d) => d,
        None => {
            tmp = std::env::temp_dir().join(format!("vip-flows-bench-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&tmp);
            let task = vip_sim::task::TaskKind::MoveBox;
            let cfg = vip_collect::collect::CollectConfig {
                storage: vip_data::Storage::Image,
                workers: default_workers(),
                ..vip_collect::collect::CollectConfig::new(task, a.episodes.max(1), tmp.join("ds"))
            };
            vip_collect::collect::collect(&cfg, |_, _| {})?;
            tmp.join("ds")
        }
    };
    let ds = Arc::new(LeRobotDataset::open(&dir)?);
    let (cameras, w, h) = dataset_cameras(&ds, &[])?;
    let frames = FrameStore::build(&ds, &cameras, w, h, None)?;
    let cfg = FlowConfig::default();
    let mut results = Vec::new();
    let mut names = vec!["klt"];
    if ds.vector("sim.object_poses").is_some() {
        names.push("sim");
    }
    for name in names {
        let make = tracker_factory(name, &ds, &cameras, w, h)?;
        let mut tracker = make()?;
        let t = Instant::now();
        let mut clips = 0;
        for e in 0..a.episodes.min(ds.episodes.len()).max(1) {
            clips += extract_episode(&ds, &frames, tracker.as_mut(), &cfg, e)?.len();
        }
        let secs = t.elapsed().as_secs_f64();
        results.push(TrackerBench {
            tracker: name.into(),
            clips,
            seconds: secs,
            clips_per_s_per_core: clips as f64 / secs,
        });
    }
    let agreement = if ds.vector("sim.object_poses").is_some() {
        let mut klt = KltTracker::default();
        let mut sim = SimTracker::new(ds.clone(), &cameras, w, h)?;
        Some(vip_flow::compare::compare(&ds, &frames, &mut klt, &mut sim, &cfg, a.episodes.max(1))?)
    } else {
        None
    };
    let report = serde_json::json!({"dataset": dir.display().to_string(), "image_size": format!("{w}x{h}"), "cameras": cameras.len(),
        "future_offset": cfg.future_offset, "grid": cfg.grid, "trackers": results, "klt_vs_sim": agreement});
    if a.json {
        println!("{report}");
    } else {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}
