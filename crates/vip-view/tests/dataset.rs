//! The viewer on a dataset that is not ours: DROID-shaped (three AV1 cameras, no `sim.*`
//! features, `language_instruction` tasks). Its episodes, curves and frames are shown as they
//! were written; frames are decoded from the episode's part of each video only.

use std::collections::BTreeMap;

use vip_data::droid::{droid_features, DROID_CAMERAS, DROID_FPS, SUCCESS_FLAG};
use vip_data::info::FeatureSpec;
use vip_data::media::VideoCodec;
use vip_data::{ColumnData, DatasetWriter, EpisodeRecord, Storage, WriterOptions};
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
    let mut features = droid_features(h, w);
    for c in DROID_CAMERAS {
        features.insert(c, FeatureSpec::image(h, w));
    }
    let mut writer = DatasetWriter::create(
        &root,
        WriterOptions::new(DROID_FPS, "Franka", features, Storage::Video(VideoCodec::Av1)),
    )
    .unwrap();
    let lengths = [8, 9, 10];
    for (k, len) in lengths.into_iter().enumerate() {
        let mut columns = BTreeMap::new();
        let ramp: Vec<f32> = (0..len * 8).map(|i| (i / 8) as f32 + k as f32).collect();
        columns.insert("observation.state".into(), ColumnData::F32(ramp.clone()));
        columns.insert(
            "observation.state.cartesian_position".into(),
            ColumnData::F32(vec![0.5; len * 6]),
        );
        columns.insert("action".into(), ColumnData::F32(ramp));
        columns.insert(SUCCESS_FLAG.into(), ColumnData::Bool(vec![k != 1; len]));
        columns
            .insert("language_instruction".into(), ColumnData::Str(vec![format!("task {k}"); len]));
        // Flat grey per episode: 40, 80, 120.
        let cameras = DROID_CAMERAS
            .iter()
            .map(|c| (c.to_string(), vec![(40 * (k + 1)) as u8; len * h * w * 3]))
            .collect();
        writer
            .add_episode(&EpisodeRecord {
                task: format!("task {k}"),
                length: len,
                columns,
                cameras,
            })
            .unwrap();
    }
    writer.finish().unwrap();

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
    for (k, want) in [(0usize, 40.0), (2, 120.0), (1, 80.0)] {
        let (bytes, mime) = view.frame(k, "wrist_left", 3).unwrap();
        assert_eq!(mime, "image/png");
        let (fw, fh, rgb) = decode_png(&bytes);
        assert_eq!((fw, fh), (w, h));
        let mean = rgb.iter().map(|&v| v as f64).sum::<f64>() / rgb.len() as f64;
        assert!((mean - want).abs() < 4.0, "episode {k}: mean {mean}, wrote {want}");
    }
    let e = view.frame(0, "wrist_left", 8).unwrap_err().to_string();
    assert!(e.contains("past the episode's end"), "{e}");
    let e = view.frame(0, "nope", 0).unwrap_err().to_string();
    assert!(e.contains("nope"), "{e}");
}
