//! The viewer on a dataset that is not ours: DROID-shaped (three AV1 cameras, no `sim.*`
//! features, `language_instruction` tasks). Its episodes, curves and frames are shown as they
//! were written; frames are decoded from the episode's part of each video only.

#[path = "../../vip-data/tests/support/droid.rs"]
mod droid;

use vip_view::dataset::DatasetView;

fn decode_png(bytes: &[u8]) -> (usize, usize, Vec<u8>) {
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes)).read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    (info.width as usize, info.height as usize, buf)
}

#[test]
fn a_droid_shaped_dataset_shows_its_episodes_curves_and_frames() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("droid");
    let (h, w) = (36, 64);
    droid::write_droid_shaped(&root, h, w);
    let lengths = [8, 9, 10];

    let view = DatasetView::open(&root).unwrap();
    let episodes = view.episodes();
    assert_eq!(episodes.iter().map(|e| e.length).collect::<Vec<_>>(), lengths);
    assert_eq!(episodes[2].tasks, ["task 2"]);
    let detail = view.episode(1).unwrap();
    assert_eq!(detail.cameras.len(), 3);
    assert!(detail.boxes.is_empty() && detail.stage.is_none() && !detail.flows, "no sim features");
    let state =
        detail.panels.iter().find(|p| p.name == "observation.state").expect("the state curves");
    assert_eq!(state.lines.len(), 8);
    assert_eq!(state.lines[0].values, (0..9).map(|t| t as f32 + 1.0).collect::<Vec<_>>());
    // Frame t of episode k is 40 k + 4 t everywhere: a frame off by one is 4 away.
    for (k, t) in [(0usize, 3usize), (2, 9), (1, 0), (1, 8)] {
        let want = (40 * k + 4 * t) as f64;
        let (bytes, mime) = view.frame(k, "wrist_left", t).unwrap();
        assert_eq!(mime, "image/png");
        let (fw, fh, rgb) = decode_png(&bytes);
        assert_eq!((fw, fh), (w, h));
        let mean = rgb.iter().map(|&v| v as f64).sum::<f64>() / rgb.len() as f64;
        assert!((mean - want).abs() < 1.5, "episode {k} frame {t}: mean {mean}, wrote {want}");
    }
    let e = view.frame(0, "wrist_left", 8).unwrap_err().to_string();
    assert!(e.contains("past the episode's end"), "{e}");
    let e = view.frame(0, "nope", 0).unwrap_err().to_string();
    assert!(e.contains("nope"), "{e}");
}
