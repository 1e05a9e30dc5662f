//! The ONNX detector path against hand-made YOLOv8/YOLOv10 models that box the red pixels
//! (tests/fixtures/gen_red_detector_onnx.py), on simulator frames whose ground-truth boxes
//! are known: letterbox, decoding, NMS, class choice and the mapping back to the frame all
//! have to be right for the boxes to match. Needs ONNX Runtime (`make setup-onnx`, or
//! ORT_DYLIB_PATH); built only with `--features onnx`.
#![cfg(feature = "onnx")]

mod common;

use std::path::Path;

use common::{fixture, ort_library};
use vip_collect::collect::{collect, CollectConfig, DEFAULT_TAIL_SECONDS};
use vip_data::LeRobotDataset;
use vip_flow::boxes::{read_box_file, write_box_file, BoxTable};
use vip_flow::detect::{detect_dataset, iou, DetectorConfig, OnnxDetector};

#[test]
fn detector_boxes_match_the_simulator_boxes() {
    let lib = ort_library();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ds");
    // move_box's target is the red cube, the only red thing on the table.
    let cfg = CollectConfig {
        task: vip_sim::task::TaskKind::MoveBox,
        episodes: 1,
        seed: 7,
        image_size: (64, 48),
        storage: vip_data::writer::Storage::Image,
        workers: 1,
        out: out.clone(),
        tail_seconds: DEFAULT_TAIL_SECONDS,
    };
    collect(&cfg, |_, _| {}).unwrap();
    let ds = LeRobotDataset::open(&out).unwrap();
    let cameras =
        vec!["observation.images.front".to_string(), "observation.images.left".to_string()];
    let (truth, dim) = ds.vector("sim.target_bbox").unwrap();
    for model in ["red_yolov8.onnx", "red_yolov10.onnx"] {
        let mut det =
            OnnxDetector::load(&lib, &fixture(model), DetectorConfig::default(), None).unwrap();
        assert_eq!(det.input_size(), (96, 96));
        // Class 1 is the decoy box in the image corner: asking for it finds only that.
        let decoys =
            detect_dataset(&ds, &cameras[..1], &[1], "sim.stage", &mut det, &mut |_, _| {})
                .unwrap();
        assert_eq!(decoys.len(), ds.num_frames(), "{model}: the decoy is in every frame");
        // Model pixels [4, 4, 20, 20] (or 12 ± 8 for YOLOv8) -> frame: x / 1.5, (y - 12) / 1.5 clamped at 0.
        assert!(
            (decoys[0].x1 - 4.0 / 1.5).abs() < 1e-4
                && decoys[0].y1 == 0.0
                && (decoys[0].x2 - 20.0 / 1.5).abs() < 1e-4,
            "{model}: {:?}",
            decoys[0]
        );

        let records =
            detect_dataset(&ds, &cameras, &[0], "sim.stage", &mut det, &mut |_, _| {}).unwrap();
        let file = tmp.path().join(format!("{model}.csv"));
        write_box_file(&file, &records).unwrap();
        let back = read_box_file(&file).unwrap();
        assert_eq!(back, records);
        let table = BoxTable::build(&ds, &cameras, &back, &file).unwrap();
        let (mut matched, mut visible) = (0, 0);
        for row in 0..ds.num_frames() {
            for (c, camera) in cameras.iter().enumerate() {
                let cam =
                    vip_sim::scene::CAMERA_NAMES.iter().position(|n| camera.ends_with(n)).unwrap();
                let t = &truth[row * dim + 4 * cam..row * dim + 4 * cam + 4];
                let big = t[0] >= 0.0 && (t[2] - t[0]) * 64.0 >= 3.0 && (t[3] - t[1]) * 48.0 >= 3.0;
                if big {
                    visible += 1;
                    let d = table.row(row)[c];
                    if d[0] >= 0.0 && iou([d[0], d[1], d[2], d[3]], [t[0], t[1], t[2], t[3]]) > 0.6
                    {
                        matched += 1;
                    }
                }
            }
        }
        assert!(visible > 100, "{model}: the cube is visible in {visible} camera frames");
        let rate = matched as f64 / visible as f64;
        assert!(
            rate > 0.9,
            "{model}: {matched}/{visible} detections match the ground truth (IoU > 0.6)"
        );
    }
}

#[test]
fn a_model_with_the_wrong_input_is_refused() {
    let lib = vip_flow::onnx::default_library();
    // The point tracker fixture has two inputs: not a detector.
    let tracker = fixture("tiny_tracker.onnx");
    let err = OnnxDetector::load(&lib, &tracker, DetectorConfig::default(), None)
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("one image input"), "{err}");
    let err =
        OnnxDetector::load(&lib, Path::new("/nonexistent.onnx"), DetectorConfig::default(), None)
            .err()
            .expect("refused")
            .to_string();
    assert!(err.contains("not found"), "{err}");
}
