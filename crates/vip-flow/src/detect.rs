//! Target boxes from an object detector exported to ONNX (YOLOv8 or YOLOv10, as Ultralytics
//! exports them), written to a box file ([`crate::boxes`]) for fine-tuning.
//!
//! The steps are those of Ultralytics' own predictor: letterbox the frame to the model input
//! (aspect kept, grey 114 padding, centred), run the model, decode its output, drop boxes under
//! the confidence threshold, class-wise non-maximum suppression (YOLOv8; YOLOv10's output is
//! already NMS-free) and map the boxes back to the frame. Everything but running the model is
//! plain Rust here; running it needs the `onnx` feature ([`OnnxDetector`]).
//!
//! Output layouts:
//! - YOLOv8: `[1, 4 + classes, anchors]`, rows `cx, cy, w, h` then one score per class;
//! - YOLOv10: `[1, detections, 6]`, rows `x1, y1, x2, y2, score, class`.

use vip_data::frames::FrameStore;
use vip_data::LeRobotDataset;
use vip_nn::policy::resize_bilinear_rgb;
use vip_nn::preprocess::ImageRef;

use crate::boxes::{camera_size, BoxRecord};
use crate::{FlowError, Result};

/// A detected object, in pixels of the image it was found in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// `x1, y1, x2, y2`.
    pub bbox: [f32; 4],
    /// Confidence.
    pub score: f32,
    /// Class index.
    pub class: usize,
}

/// How the model's output is laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum YoloLayout {
    /// Decide from the output shape: `[1, N, 6]` with more rows than columns is YOLOv10,
    /// anything else of rank 3 YOLOv8.
    Auto,
    /// `[1, 4 + classes, anchors]`, needs NMS.
    #[value(name = "yolov8", alias = "v8")]
    V8,
    /// `[1, detections, 6]`, NMS-free.
    #[value(name = "yolov10", alias = "v10")]
    V10,
}

impl YoloLayout {
    /// The layout of an output of `shape`: [`YoloLayout::Auto`] decided, the others as given.
    pub fn resolve(self, shape: &[usize]) -> Self {
        match (self, shape) {
            (Self::Auto, [1, a, 6] | [a, 6]) if *a > 6 => Self::V10,
            (Self::Auto, _) => Self::V8,
            (other, _) => other,
        }
    }
}

/// Thresholds of the post-processing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectorConfig {
    /// Output layout.
    pub layout: YoloLayout,
    /// Boxes under this confidence are dropped (Ultralytics' default 0.25).
    pub confidence: f32,
    /// NMS drops a box overlapping a better one of its class by more than this IoU (0.7, as
    /// Ultralytics' predictor).
    pub iou: f32,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self { layout: YoloLayout::Auto, confidence: 0.25, iou: 0.7 }
    }
}

/// The letterbox transform from a frame to the model input, and back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Letterbox {
    /// Model pixels per frame pixel.
    pub scale: f32,
    /// Left padding, model pixels.
    pub pad_x: f32,
    /// Top padding, model pixels.
    pub pad_y: f32,
    /// Frame size.
    pub source: (usize, usize),
    /// Model input size.
    pub target: (usize, usize),
    /// Size of the resized frame inside the input.
    pub resized: (usize, usize),
}

impl Letterbox {
    /// The transform of a `source` (w, h) frame into a `target` (w, h) input, as Ultralytics'
    /// `LetterBox(auto=False, center=True)`.
    pub fn new(source: (usize, usize), target: (usize, usize)) -> Self {
        let (w, h) = (source.0 as f32, source.1 as f32);
        let scale = (target.0 as f32 / w).min(target.1 as f32 / h);
        let resized = (
            ((w * scale).round() as usize).clamp(1, target.0),
            ((h * scale).round() as usize).clamp(1, target.1),
        );
        let dw = (target.0 - resized.0) as f32 / 2.0;
        let dh = (target.1 - resized.1) as f32 / 2.0;
        Self {
            scale,
            pad_x: (dw - 0.1).round().max(0.0),
            pad_y: (dh - 0.1).round().max(0.0),
            source,
            target,
            resized,
        }
    }

    /// The model input for `image`: `[3, H, W]` RGB in 0..1, padded with grey 114.
    pub fn apply(&self, image: ImageRef) -> Vec<f32> {
        let (tw, th) = self.target;
        let (rw, rh) = self.resized;
        let resized = resize_bilinear_rgb(image.rgb, image.width, image.height, rw, rh);
        let mut out = vec![114.0 / 255.0; 3 * tw * th];
        let (px, py) = (self.pad_x as usize, self.pad_y as usize);
        for y in 0..rh {
            for x in 0..rw {
                let s = (y * rw + x) * 3;
                for c in 0..3 {
                    out[(c * th + y + py) * tw + x + px] = resized[s + c] as f32 / 255.0;
                }
            }
        }
        out
    }

    /// A box in model pixels, in frame pixels (clamped to the frame).
    pub fn unmap(&self, bbox: [f32; 4]) -> [f32; 4] {
        let (w, h) = (self.source.0 as f32, self.source.1 as f32);
        [
            ((bbox[0] - self.pad_x) / self.scale).clamp(0.0, w),
            ((bbox[1] - self.pad_y) / self.scale).clamp(0.0, h),
            ((bbox[2] - self.pad_x) / self.scale).clamp(0.0, w),
            ((bbox[3] - self.pad_y) / self.scale).clamp(0.0, h),
        ]
    }
}

/// Intersection over union of two `x1, y1, x2, y2` boxes.
pub fn iou(a: [f32; 4], b: [f32; 4]) -> f32 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let area = |r: [f32; 4]| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let union = area(a) + area(b) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// Decodes a raw output of `shape` into detections above `confidence` (model pixels).
pub fn decode(
    shape: &[usize],
    data: &[f32],
    layout: YoloLayout,
    confidence: f32,
) -> Result<Vec<Detection>> {
    let bad = |why: &str| FlowError::Usage(format!("detector output {shape:?}: {why}"));
    let dims: Vec<usize> = match shape {
        [1, a, b] => vec![*a, *b],
        [a, b] => vec![*a, *b],
        _ => {
            return Err(bad(
                "expected [1, 4 + classes, anchors] (YOLOv8) or [1, detections, 6] (YOLOv10)",
            ))
        }
    };
    let (a, b) = (dims[0], dims[1]);
    if data.len() != a * b {
        return Err(bad(&format!("{} values for {a}x{b}", data.len())));
    }
    let mut out = Vec::new();
    match layout.resolve(shape) {
        YoloLayout::V10 => {
            if b != 6 {
                return Err(bad("YOLOv10 rows are x1, y1, x2, y2, score, class (6 values)"));
            }
            for r in data.chunks_exact(6) {
                if r[4] >= confidence && r[5] >= 0.0 {
                    out.push(Detection {
                        bbox: [r[0], r[1], r[2], r[3]],
                        score: r[4],
                        class: r[5].round() as usize,
                    });
                }
            }
        }
        YoloLayout::V8 | YoloLayout::Auto => {
            if a < 5 {
                return Err(bad("YOLOv8 needs 4 box rows and at least one class row"));
            }
            let anchors = b;
            let at = |row: usize, k: usize| data[row * anchors + k];
            for k in 0..anchors {
                let (class, score) = (4..a)
                    .map(|r| (r - 4, at(r, k)))
                    .fold((0, f32::MIN), |m, c| if c.1 > m.1 { c } else { m });
                if score >= confidence {
                    let (cx, cy, w, h) = (at(0, k), at(1, k), at(2, k), at(3, k));
                    out.push(Detection {
                        bbox: [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0],
                        score,
                        class,
                    });
                }
            }
        }
    }
    Ok(out)
}

/// Class-wise non-maximum suppression: the best boxes first, each dropping the worse boxes of
/// its class that overlap it by more than `iou_threshold`.
pub fn nms(mut dets: Vec<Detection>, iou_threshold: f32) -> Vec<Detection> {
    dets.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut keep: Vec<Detection> = Vec::new();
    for d in dets {
        if keep.iter().all(|k| k.class != d.class || iou(k.bbox, d.bbox) <= iou_threshold) {
            keep.push(d);
        }
    }
    keep
}

/// Post-processing of one output: decode, NMS (YOLOv8), back to frame pixels.
pub fn postprocess(
    shape: &[usize],
    data: &[f32],
    letterbox: &Letterbox,
    config: &DetectorConfig,
) -> Result<Vec<Detection>> {
    let mut dets = decode(shape, data, config.layout, config.confidence)?;
    if config.layout.resolve(shape) == YoloLayout::V8 {
        dets = nms(dets, config.iou);
    }
    for d in dets.iter_mut() {
        d.bbox = letterbox.unmap(d.bbox);
    }
    dets.retain(|d| d.bbox[2] > d.bbox[0] && d.bbox[3] > d.bbox[1]);
    Ok(dets)
}

/// The most confident detection of `class`.
pub fn best_of_class(dets: &[Detection], class: usize) -> Option<Detection> {
    dets.iter().filter(|d| d.class == class).max_by(|a, b| a.score.total_cmp(&b.score)).copied()
}

/// A detector over camera frames.
pub trait Detector {
    /// Objects in `image`, in its pixels.
    fn detect(&mut self, image: ImageRef) -> Result<Vec<Detection>>;
}

/// Runs `detector` on every frame of `cameras` (full feature names) of `ds` and keeps, per
/// frame and camera, the best box of the target's class: `classes[s]` at stage `s` of
/// `stage_key` (the last entry for later stages; stage 0 when the dataset has no stages).
/// `progress(done, total)` is called after each frame.
pub fn detect_dataset(
    ds: &LeRobotDataset,
    cameras: &[String],
    classes: &[usize],
    stage_key: &str,
    detector: &mut dyn Detector,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Vec<BoxRecord>> {
    if classes.is_empty() {
        return Err(FlowError::Usage("no target class given (--classes)".into()));
    }
    let frame_index = ds.ints("frame_index").ok_or_else(|| {
        FlowError::Usage(format!("{}: no `frame_index` column", ds.root.display()))
    })?;
    let stages = ds.ints(stage_key);
    let mut out = Vec::new();
    let total = ds.num_frames() * cameras.len();
    let mut done = 0;
    for camera in cameras {
        let (w, h) = camera_size(ds, camera)?;
        // One camera at a time keeps memory at one camera's decoded video.
        let frames = FrameStore::build(ds, std::slice::from_ref(camera), w, h, None)?;
        let short = camera.rsplit('.').next().unwrap_or(camera).to_string();
        for row in 0..ds.num_frames() {
            let stage = stages.map_or(0, |s| s[row].max(0) as usize);
            let class = classes[stage.min(classes.len() - 1)];
            let dets =
                detector.detect(ImageRef { rgb: frames.frame(0, row), width: w, height: h })?;
            if let Some(d) = best_of_class(&dets, class) {
                out.push(BoxRecord {
                    episode_index: ds.episodes[ds.episode_of(row)].episode_index,
                    frame_index: frame_index[row],
                    camera: short.clone(),
                    x1: d.bbox[0],
                    y1: d.bbox[1],
                    x2: d.bbox[2],
                    y2: d.bbox[3],
                    score: Some(d.score),
                });
            }
            done += 1;
            progress(done, total);
        }
    }
    Ok(out)
}

#[cfg(feature = "onnx")]
pub use onnx::OnnxDetector;

#[cfg(feature = "onnx")]
mod onnx {
    use std::path::Path;

    use ort::session::Session;
    use ort::value::{Tensor, ValueType};
    use vip_nn::preprocess::ImageRef;

    use super::{postprocess, Detection, Detector, DetectorConfig, Letterbox};
    use crate::{FlowError, Result};

    /// A YOLOv8/YOLOv10 ONNX export run with ONNX Runtime (loaded at run time).
    pub struct OnnxDetector {
        session: Session,
        input: String,
        size: (usize, usize),
        config: DetectorConfig,
    }

    fn err(e: impl std::fmt::Display) -> FlowError {
        FlowError::Usage(format!("onnx detector: {e}"))
    }

    impl OnnxDetector {
        /// Loads `model` with the ONNX Runtime library at `library`. The model takes one
        /// `[1, 3, H, W]` float input (RGB in 0..1); `H`/`W` come from the model, or
        /// `input_size` (w, h) when they are dynamic (Ultralytics' default is 640).
        pub fn load(
            library: &Path,
            model: &Path,
            config: DetectorConfig,
            input_size: Option<(usize, usize)>,
        ) -> Result<Self> {
            if !model.is_file() {
                return Err(FlowError::Usage(format!("ONNX model {} not found", model.display())));
            }
            let env = crate::onnx::runtime(library)?;
            let session =
                Session::builder(&env).map_err(err)?.commit_from_file(model).map_err(|e| {
                    FlowError::Usage(format!(
                        "{}: not a loadable ONNX model ({e})",
                        model.display()
                    ))
                })?;
            let [input] = session.inputs() else {
                return Err(FlowError::Usage(format!(
                    "{}: a detector takes one image input, this model has {}",
                    model.display(),
                    session.inputs().len()
                )));
            };
            let shape: Vec<i64> = match input.dtype() {
                ValueType::Tensor { shape, .. } if shape.len() == 4 => {
                    shape.iter().copied().collect()
                }
                other => {
                    return Err(FlowError::Usage(format!(
                        "{}: input `{}` should be [1, 3, H, W], is {other:?}",
                        model.display(),
                        input.name()
                    )))
                }
            };
            if shape[1] != 3 && shape[1] > 0 {
                return Err(FlowError::Usage(format!(
                    "{}: input `{}` has {} channels, expected 3 (RGB)",
                    model.display(),
                    input.name(),
                    shape[1]
                )));
            }
            let size = match (shape[3], shape[2], input_size) {
                (w, h, _) if w > 0 && h > 0 => (w as usize, h as usize),
                (_, _, Some(s)) => s,
                _ => (640, 640),
            };
            if session.outputs().is_empty() {
                return Err(FlowError::Usage(format!(
                    "{}: the model has no output",
                    model.display()
                )));
            }
            Ok(Self { input: input.name().to_string(), session, size, config })
        }

        /// The model input size (w, h).
        pub fn input_size(&self) -> (usize, usize) {
            self.size
        }
    }

    impl Detector for OnnxDetector {
        fn detect(&mut self, image: ImageRef) -> Result<Vec<Detection>> {
            let lb = Letterbox::new((image.width, image.height), self.size);
            let x = lb.apply(image);
            let (w, h) = self.size;
            let x = Tensor::from_array(([1usize, 3, h, w], x)).map_err(err)?;
            let outputs = self.session.run(ort::inputs![self.input.as_str() => x]).map_err(err)?;
            let (shape, data) = outputs[0].try_extract_tensor::<f32>().map_err(err)?;
            let shape: Vec<usize> = shape.iter().map(|&d| d.max(0) as usize).collect();
            postprocess(&shape, data, &lb, &self.config)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn letterbox_matches_ultralytics_and_round_trips() {
        // 64x48 into 96x96: scale 1.5, 96x72, 12 px of grey above and below.
        let lb = Letterbox::new((64, 48), (96, 96));
        assert_eq!((lb.scale, lb.pad_x, lb.pad_y, lb.resized), (1.5, 0.0, 12.0, (96, 72)));
        // 640x480 into 640x640, Ultralytics: top = round(80 - 0.1) = 80.
        let lb2 = Letterbox::new((640, 480), (640, 640));
        assert_eq!((lb2.pad_x, lb2.pad_y), (0.0, 80.0));
        let b = [10.0, 5.0, 20.0, 30.0];
        let model = [b[0] * 1.5, b[1] * 1.5 + 12.0, b[2] * 1.5, b[3] * 1.5 + 12.0];
        assert_eq!(lb.unmap(model), b);
        // Grey padding, the frame in the middle.
        let rgb = vec![255u8; 64 * 48 * 3];
        let x = lb.apply(ImageRef { rgb: &rgb, width: 64, height: 48 });
        assert!((x[0] - 114.0 / 255.0).abs() < 1e-6);
        assert_eq!(x[(12 * 96) + 5], 1.0);
        assert_eq!(x[(84 * 96) + 5], 114.0 / 255.0);
    }

    #[test]
    fn yolov8_decode_and_nms_keep_the_best_box_of_each_class() {
        // 4 anchors, 2 classes: two overlapping class-0 boxes, one class-1 box, one weak box.
        #[rustfmt::skip]
        let data = [
            50.0, 51.0, 10.0, 80.0, // cx
            50.0, 50.0, 10.0, 80.0, // cy
            20.0, 20.0, 8.0, 10.0,  // w
            20.0, 20.0, 8.0, 10.0,  // h
            0.9, 0.8, 0.0, 0.1,     // class 0
            0.0, 0.0, 0.95, 0.0,    // class 1
        ];
        let dets = decode(&[1, 6, 4], &data, YoloLayout::Auto, 0.25).unwrap();
        assert_eq!(dets.len(), 3);
        let kept = nms(dets, 0.7);
        assert_eq!(kept.len(), 2, "{kept:?}");
        assert_eq!(kept[0].class, 1);
        assert_eq!(best_of_class(&kept, 0).unwrap().bbox, [40.0, 40.0, 60.0, 60.0]);
        assert!(best_of_class(&kept, 2).is_none());
    }

    #[test]
    fn yolov10_rows_are_read_as_final_detections() {
        let mut data = vec![0.0f32; 8 * 6];
        data[..6].copy_from_slice(&[1.0, 2.0, 11.0, 12.0, 0.9, 0.0]);
        data[6..12].copy_from_slice(&[3.0, 3.0, 13.0, 13.0, 0.8, 0.0]);
        let lb = Letterbox::new((96, 96), (96, 96));
        let cfg = DetectorConfig::default();
        let dets = postprocess(&[1, 8, 6], &data, &lb, &cfg).unwrap();
        // NMS-free: both overlapping boxes stay, as the model gave them.
        assert_eq!(dets.len(), 2);
        assert_eq!(dets[0].bbox, [1.0, 2.0, 11.0, 12.0]);
        assert!(decode(&[1, 8, 5], &[0.0; 40], YoloLayout::V10, 0.25).is_err());
        assert!(decode(&[8, 6, 1, 1], &data, YoloLayout::Auto, 0.25).is_err());
    }

    #[test]
    fn iou_of_known_boxes() {
        assert_eq!(iou([0.0, 0.0, 2.0, 2.0], [1.0, 0.0, 3.0, 2.0]), 2.0 / 6.0);
        assert_eq!(iou([0.0, 0.0, 1.0, 1.0], [2.0, 2.0, 3.0, 3.0]), 0.0);
    }
}
