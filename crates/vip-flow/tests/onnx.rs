//! The ONNX tracker against a hand-made model with CoTracker3's signature
//! (tests/fixtures/gen_tiny_tracker_onnx.py). Needs ONNX Runtime: `make setup-onnx`, or
//! ORT_DYLIB_PATH pointing at libonnxruntime.so. Built only with `--features onnx`.
#![cfg(feature = "onnx")]

mod common;

use common::{fixture, ort_library};
use vip_flow::onnx::OnnxTracker;
use vip_flow::tracker::{Clip, Query, Tracker};

#[test]
fn onnx_tracker_follows_the_export_contract() {
    let lib = ort_library();
    let mut tracker = OnnxTracker::load(&lib, &fixture("tiny_tracker.onnx")).unwrap();
    let (w, h) = (48, 32);
    let frames: Vec<Vec<u8>> = (0..5).map(|t| vec![(t * 10) as u8; w * h * 3]).collect();
    let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
    let rows: Vec<usize> = (0..5).collect();
    let clip = Clip { frames: &refs, width: w, height: h, rows: &rows, camera: 0 };
    let queries = [Query { t: 0, x: 10.0, y: 4.0 }, Query { t: 0, x: 38.0, y: 20.0 }];
    let tracks = tracker.track(&clip, &queries).unwrap();
    assert_eq!((tracks.frames, tracks.points), (5, 2));
    for t in 0..5 {
        assert_eq!(tracks.pos(t, 0), (10.0 + t as f32, 4.0));
        assert_eq!(tracks.pos(t, 1), (38.0 + t as f32, 20.0));
        assert!(tracks.vis(t, 0));
        assert_eq!(tracks.vis(t, 1), 38.0 + (t as f32) < 40.0, "frame {t}");
    }
}

#[test]
fn bad_models_are_refused_with_a_reason() {
    let lib = vip_flow::onnx::default_library();
    let e = OnnxTracker::load(&lib, &fixture("bad_signature.onnx")).err().unwrap().to_string();
    assert!(e.contains("input 'video' missing") && e.contains("frames"), "{e}");
    let e = OnnxTracker::load(&lib, &fixture("nope.onnx")).err().unwrap().to_string();
    assert!(e.contains("not found"), "{e}");
    let not_onnx = fixture("gen_tiny_tracker_onnx.py");
    let e = OnnxTracker::load(&lib, &not_onnx).err().unwrap().to_string();
    assert!(e.contains("not a loadable ONNX model"), "{e}");
}
