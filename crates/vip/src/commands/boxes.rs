//! `vip boxes`: target boxes of a dataset from an ONNX object detector, written as a box file
//! for `vip finetune --boxes`.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use vip_data::LeRobotDataset;
use vip_flow::boxes::write_box_file;
use vip_flow::detect::{DetectorConfig, YoloLayout};

use super::progress_bar;

/// Arguments of `vip boxes`.
#[derive(Args, Debug)]
pub struct BoxesArgs {
    /// Dataset (LeRobot v3.0 folder).
    #[arg(long)]
    dataset: PathBuf,
    /// Detector: onnx:MODEL.onnx, a YOLOv8 or YOLOv10 export (Ultralytics' `format=onnx`:
    /// input [1, 3, H, W] RGB in 0..1). Needs a build with `--features onnx` and ONNX Runtime
    /// (`make setup-onnx`, or ORT_DYLIB_PATH).
    #[arg(long)]
    detector: String,
    /// Class index of the target object; comma-separated for multi-stage tasks (the i-th at
    /// stage i of --stage-key, the last one after).
    #[arg(long, value_delimiter = ',', required = true)]
    classes: Vec<usize>,
    /// Cameras to detect in, comma-separated (short or full names); default: all.
    #[arg(long, value_delimiter = ',')]
    cameras: Vec<String>,
    /// Output layout: auto, yolov8 ([1, 4 + classes, anchors], NMS applied) or yolov10
    /// ([1, detections, 6], NMS-free).
    #[arg(long, value_enum, default_value_t = YoloLayout::Auto)]
    layout: YoloLayout,
    /// Boxes under this confidence are dropped.
    #[arg(long, default_value_t = 0.25)]
    confidence: f32,
    /// IoU above which NMS drops the weaker of two boxes of one class.
    #[arg(long, default_value_t = 0.7)]
    iou: f32,
    /// Model input size WIDTHxHEIGHT when the model's is dynamic (default 640x640).
    #[arg(long, value_parser = super::args::parse_image_size)]
    input_size: Option<(usize, usize)>,
    /// Feature with the sub-task stage of each frame (picks the class when several are given).
    #[arg(long, default_value = "sim.stage")]
    stage_key: String,
    /// Box file to write (CSV: episode_index,frame_index,camera,x1,y1,x2,y2,score; pixels).
    #[arg(long)]
    out: PathBuf,
}

/// Runs `vip boxes`.
pub fn run(a: BoxesArgs) -> Result<()> {
    let Some(model) = a.detector.strip_prefix("onnx:") else {
        bail!("--detector {}: expected onnx:MODEL.onnx", a.detector);
    };
    if !(0.0..=1.0).contains(&a.confidence) || !(0.0..=1.0).contains(&a.iou) {
        bail!("--confidence and --iou must be in [0, 1]");
    }
    let ds = LeRobotDataset::open(&a.dataset)
        .with_context(|| format!("opening {}", a.dataset.display()))?;
    let all: Vec<String> = ds.info.features.cameras().map(|(n, _)| n.to_string()).collect();
    let cameras: Vec<String> = if a.cameras.is_empty() {
        all.clone()
    } else {
        a.cameras
            .iter()
            .map(|c| {
                ds.resolve_camera(c)
                    .with_context(|| format!("camera `{c}` is not in the dataset (it has {all:?})"))
            })
            .collect::<Result<_>>()?
    };
    let config = DetectorConfig { layout: a.layout, confidence: a.confidence, iou: a.iou };
    let mut detector = load(PathBuf::from(model), config, a.input_size)?;
    let t0 = std::time::Instant::now();
    let bar = progress_bar((ds.num_frames() * cameras.len()) as u64, "boxes");
    let records = vip_flow::detect::detect_dataset(
        &ds,
        &cameras,
        &a.classes,
        &a.stage_key,
        detector.as_mut(),
        &mut |done, _| bar.set_position(done as u64),
    )?;
    bar.finish_and_clear();
    write_box_file(&a.out, &records)?;
    let frames = ds.num_frames() * cameras.len();
    println!(
        "{}",
        serde_json::json!({
            "out": a.out.display().to_string(),
            "camera_frames": frames,
            "boxes": records.len(),
            "coverage": records.len() as f64 / frames.max(1) as f64,
            "frames_per_s": frames as f64 / t0.elapsed().as_secs_f64(),
        })
    );
    Ok(())
}

#[cfg(feature = "onnx")]
fn load(
    model: PathBuf,
    config: DetectorConfig,
    input_size: Option<(usize, usize)>,
) -> Result<Box<dyn vip_flow::detect::Detector>> {
    let lib = vip_flow::onnx::default_library();
    Ok(Box::new(vip_flow::detect::OnnxDetector::load(&lib, &model, config, input_size)?))
}

#[cfg(not(feature = "onnx"))]
fn load(
    _model: PathBuf,
    _config: DetectorConfig,
    _input_size: Option<(usize, usize)>,
) -> Result<Box<dyn vip_flow::detect::Detector>> {
    bail!("--detector onnx:PATH needs a build with the `onnx` feature: `make setup-onnx && cargo build --release -p vip --features onnx`")
}
