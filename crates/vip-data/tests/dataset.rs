//! Round trips, validation errors, DROID-shaped data and windows (collection is tested in
//! vip-collect, the training loader in vip-train's `tests/loader.rs`).

use std::collections::BTreeMap;
use std::path::Path;

#[path = "support/droid.rs"]
mod droid;

use rand::{Rng, SeedableRng};
use vip_data::arrow_io::{read_columns, write_columns, Column};
use vip_data::check::check;
use vip_data::droid::{successful_episodes, DROID_CAMERAS};
use vip_data::frames::FrameStore;
use vip_data::info::{FeatureSpec, Features};
use vip_data::media::VideoCodec;
use vip_data::window::{NormMode, WindowConfig, WindowSampler};
use vip_data::{ColumnData, DatasetWriter, EpisodeRecord, LeRobotDataset, Storage, WriterOptions};

const W: usize = 48;
const H: usize = 32;

/// Smooth synthetic frames (codec-friendly) with a moving square, plus a state ramp.
fn synthetic_episode(len: usize, seed: u64, task: &str, cams: &[&str]) -> EpisodeRecord {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut cameras = BTreeMap::new();
    for (ci, cam) in cams.iter().enumerate() {
        let mut v = Vec::with_capacity(len * W * H * 3);
        for t in 0..len {
            for y in 0..H {
                for x in 0..W {
                    let inside = (x + t) % W < 12 && y > 8 && y < 20;
                    let base = [(x * 5) as u8, (y * 7) as u8, (40 * ci) as u8];
                    let px = if inside { [230, 40, 40] } else { base };
                    v.extend_from_slice(&px);
                }
            }
        }
        cameras.insert(cam.to_string(), v);
    }
    let state: Vec<f32> =
        (0..len * 3).map(|i| i as f32 * 0.01 + rng.gen_range(0.0..0.001)).collect();
    let action: Vec<f32> = (0..len * 2).map(|i| (i as f32).sin()).collect();
    let mut columns = BTreeMap::new();
    columns.insert("observation.state".to_string(), ColumnData::F32(state));
    columns.insert("action".to_string(), ColumnData::F32(action));
    EpisodeRecord { task: task.into(), length: len, columns, cameras }
}

fn features(cams: &[&str]) -> Features {
    let mut f = Features::default();
    for c in cams {
        f.insert(c, FeatureSpec::image(H, W));
    }
    f.insert("observation.state", FeatureSpec::vector(&["a", "b", "c"]));
    f.insert("action", FeatureSpec::vector(&["u", "v"]));
    f
}

fn write(root: &Path, storage: Storage, episodes: &[EpisodeRecord], cams: &[&str]) {
    let mut w =
        DatasetWriter::create(root, WriterOptions::new(30, "test", features(cams), storage))
            .unwrap();
    for e in episodes {
        w.add_episode(e).unwrap();
    }
    w.finish().unwrap();
}

const CAMS: [&str; 2] = ["observation.images.front", "observation.images.hand"];

fn episodes() -> Vec<EpisodeRecord> {
    vec![
        synthetic_episode(12, 1, "pick the red box", &CAMS),
        synthetic_episode(9, 2, "pick the blue box", &CAMS),
        synthetic_episode(15, 3, "pick the red box", &CAMS),
    ]
}

#[test]
fn png_storage_round_trips_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let eps = episodes();
    write(&root, Storage::Image, &eps, &CAMS);
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.num_frames(), 36);
    assert_eq!(ds.episodes.len(), 3);
    assert_eq!(ds.tasks, vec!["pick the red box".to_string(), "pick the blue box".to_string()]);
    assert_eq!(ds.task_of_row(12), Some("pick the blue box"));
    assert_eq!(ds.task_of_row(35), Some("pick the red box"));
    // Each episode's own task list (meta/episodes' `tasks`, a list column).
    let per_episode: Vec<Vec<String>> = ds.episodes.iter().map(|e| e.tasks.clone()).collect();
    assert_eq!(per_episode, [["pick the red box"], ["pick the blue box"], ["pick the red box"]]);
    let frames = FrameStore::build(&ds, &CAMS.map(String::from), W, H, None).unwrap();
    let mut row = 0;
    for e in &eps {
        let ColumnData::F32(state) = &e.columns["observation.state"] else { panic!() };
        let (got, dim) = ds.vector("observation.state").unwrap();
        assert_eq!(dim, 3);
        assert_eq!(&got[row * 3..(row + e.length) * 3], &state[..]);
        for (ci, cam) in CAMS.iter().enumerate() {
            for t in 0..e.length {
                assert_eq!(
                    frames.frame(ci, row + t),
                    &e.cameras[*cam][t * W * H * 3..(t + 1) * W * H * 3]
                );
            }
        }
        row += e.length;
    }
    assert!(check(&root).is_empty(), "{:?}", check(&root));
}

#[test]
fn video_storage_round_trips_within_codec_error_with_a_frame_cache() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let eps = episodes();
    write(&root, Storage::Video(VideoCodec::H264), &eps, &CAMS);
    assert!(check(&root).is_empty(), "{:?}", check(&root));
    let ds = LeRobotDataset::open(&root).unwrap();
    let e1 = &ds.episodes[1];
    let v = &e1.videos["observation.images.front"];
    assert!(
        (v.from_timestamp - 12.0 / 30.0).abs() < 1e-9
            && (v.to_timestamp - 21.0 / 30.0).abs() < 1e-9,
        "{v:?}"
    );
    let cache = dir.path().join("cache");
    let frames = FrameStore::build(&ds, &CAMS.map(String::from), W, H, Some(&cache)).unwrap();
    assert_eq!(frames.frames_decoded, 72);
    let mut row = 0;
    let mut total_err = 0.0;
    let mut n = 0.0;
    for e in &eps {
        for (ci, cam) in CAMS.iter().enumerate() {
            for t in 0..e.length {
                let want = &e.cameras[*cam][t * W * H * 3..(t + 1) * W * H * 3];
                let got = frames.frame(ci, row + t);
                total_err +=
                    want.iter().zip(got).map(|(a, b)| (*a as f64 - *b as f64).abs()).sum::<f64>()
                        / want.len() as f64;
                n += 1.0;
            }
        }
        row += e.length;
    }
    let mean = total_err / n;
    assert!(mean < 4.0, "mean abs error {mean}");
    // Second build maps the cache instead of decoding.
    let again = FrameStore::build(&ds, &CAMS.map(String::from), W, H, Some(&cache)).unwrap();
    assert_eq!(again.frames_decoded, 0);
    assert_eq!(again.frame(1, 20), frames.frame(1, 20));
}

#[test]
fn many_files_and_chunks_read_back_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    // Size limits of 0 MB close every file after one episode; 2 files per chunk.
    let mut options =
        WriterOptions::new(30, "test", features(&CAMS), Storage::Video(VideoCodec::H264));
    options.data_file_mb = 0;
    options.video_file_mb = 0;
    options.chunks_size = 2;
    let mut w = DatasetWriter::create(&root, options).unwrap();
    let eps = episodes();
    for e in &eps {
        w.add_episode(e).unwrap();
    }
    w.finish().unwrap();
    assert!(root.join("data/chunk-001/file-000.parquet").exists());
    assert!(root.join("videos/observation.images.hand/chunk-001/file-000.mp4").exists());
    assert!(check(&root).is_empty(), "{}", problems(&root));
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!((ds.episodes[2].data_chunk, ds.episodes[2].data_file), (1, 0));
    assert_eq!(ds.episodes[2].videos["observation.images.front"].from_timestamp, 0.0);
    let ColumnData::F32(state) = &eps[2].columns["observation.state"] else { panic!() };
    assert_eq!(&ds.vector("observation.state").unwrap().0[21 * 3..], &state[..]);
    let frames = FrameStore::build(&ds, &CAMS.map(String::from), W, H, None).unwrap();
    let want = &eps[2].cameras[CAMS[0]][..W * H * 3];
    let err: f64 = want
        .iter()
        .zip(frames.frame(0, 21))
        .map(|(a, b)| (*a as f64 - *b as f64).abs())
        .sum::<f64>()
        / want.len() as f64;
    assert!(err < 4.0, "first frame of the third file: error {err}");
}

#[test]
fn an_unfinished_dataset_never_looks_complete_and_nothing_is_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    {
        let mut w = DatasetWriter::create(
            &root,
            WriterOptions::new(30, "t", features(&CAMS), Storage::Image),
        )
        .unwrap();
        w.add_episode(&episodes()[0]).unwrap();
        // dropped without finish(): an interrupted run
    }
    assert!(!root.exists());
    assert!(LeRobotDataset::open(&root).is_err());
    write(&root, Storage::Image, &episodes(), &CAMS); // a rerun cleans the stale partial folder
    assert!(!dir.path().join(".ds.partial").exists());
    let err =
        DatasetWriter::create(&root, WriterOptions::new(30, "t", features(&CAMS), Storage::Image))
            .err()
            .unwrap()
            .to_string();
    assert!(err.contains("already exists"), "{err}");
    assert_eq!(LeRobotDataset::open(&root).unwrap().num_frames(), 36);
}

fn problems(root: &Path) -> String {
    check(root).iter().map(|p| format!("{}: {}", p.file, p.message)).collect::<Vec<_>>().join("\n")
}

#[test]
fn broken_datasets_are_reported_with_their_file() {
    let dir = tempfile::tempdir().unwrap();
    let make = |name: &str| {
        let root = dir.path().join(name);
        write(&root, Storage::Video(VideoCodec::H264), &episodes(), &CAMS);
        root
    };
    // Truncated parquet.
    let root = make("truncated");
    let data = root.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
    let p = problems(&root);
    assert!(p.contains("file-000.parquet") && p.contains("parquet"), "{p}");
    let e = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(e.contains("file-000.parquet"), "{e}");

    // Missing video.
    let root = make("missing_video");
    std::fs::remove_file(root.join("videos/observation.images.hand/chunk-000/file-000.mp4"))
        .unwrap();
    let p = problems(&root);
    assert!(
        p.contains("observation.images.hand/chunk-000/file-000.mp4") && p.contains("missing"),
        "{p}"
    );
    let ds = LeRobotDataset::open(&root).unwrap();
    let e = FrameStore::build(&ds, &CAMS.map(String::from), W, H, None).err().unwrap().to_string();
    assert!(e.contains("missing"), "{e}");

    // info.json disagrees with the files.
    let root = make("bad_info");
    let info_path = root.join("meta/info.json");
    let text = std::fs::read_to_string(&info_path)
        .unwrap()
        .replace("\"total_frames\": 36", "\"total_frames\": 40");
    std::fs::write(&info_path, text).unwrap();
    let p = problems(&root);
    assert!(p.contains("info.json") && p.contains("total_frames is 40"), "{p}");
    assert!(LeRobotDataset::open(&root).unwrap_err().to_string().contains("total_frames"));

    // Non-monotonic timestamps.
    let root = make("timestamps");
    let data = root.join("data/chunk-000/file-000.parquet");
    let (cols, _) = read_columns(&data).unwrap();
    let arrays = cols
        .into_iter()
        .map(|(n, c)| {
            let a: arrow_array::ArrayRef = match c {
                Column::F32 { dim: 1, mut values } => {
                    if n == "timestamp" {
                        values.swap(3, 4);
                    }
                    vip_data::arrow_io::f32_scalar_array(&values)
                }
                Column::F32 { dim, values } => vip_data::arrow_io::f32_vector_array(&values, dim),
                Column::I64(v) => vip_data::arrow_io::i64_array(&v),
                other => panic!("unexpected column {other:?}"),
            };
            (n, a)
        })
        .collect();
    write_columns(&data, arrays, Default::default()).unwrap();
    let p = problems(&root);
    assert!(p.contains("file-000.parquet") && p.contains("not increasing at frame 4"), "{p}");
    let e = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(e.contains("not increasing at frame 4"), "{e}");

    // A v2.1 dataset gets the converter hint.
    let root = make("v21");
    let text = std::fs::read_to_string(root.join("meta/info.json"))
        .unwrap()
        .replace("\"v3.0\"", "\"v2.1\"");
    std::fs::write(root.join("meta/info.json"), text).unwrap();
    let e = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(e.contains("v2.1") && e.contains("convert"), "{e}");
}

#[test]
fn droid_shaped_av1_dataset_filters_failures_and_rejects_duplicate_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("droid");
    let (h, w) = (36, 64); // DROID is 180x320; same aspect, tiny
    droid::write_droid_shaped(&root, h, w);
    let probe = vip_data::video::probe(
        &root.join("videos/observation.images.wrist_left/chunk-000/file-000.mp4"),
    )
    .unwrap();
    assert_eq!(probe.codec, "av1");
    assert!(check(&root).is_empty(), "{}", problems(&root));
    let ds = LeRobotDataset::open(&root).unwrap();
    assert!(vip_data::droid::is_droid(&ds.info));
    assert_eq!(successful_episodes(&ds).unwrap(), vec![0, 2]);
    let frames = FrameStore::build(&ds, &DROID_CAMERAS.map(String::from), w, h, None).unwrap();
    let last = ds.num_frames() - 1;
    assert!((frames.frame(2, last)[0] as i32 - (80 + 4 * 9)).abs() <= 3, "AV1 frame decoded");

    // Duplicate episode_index values are refused on load.
    let meta = root.join("meta/episodes/chunk-000/file-000.parquet");
    let (cols, _) = read_columns(&meta).unwrap();
    let arrays = cols
        .into_iter()
        .filter(|(n, _)| n != "tasks")
        .map(|(n, c)| {
            let a: arrow_array::ArrayRef = match c {
                Column::I64(mut v) => {
                    if n == "episode_index" {
                        v[2] = 1;
                    }
                    vip_data::arrow_io::i64_array(&v)
                }
                Column::F64(v) => vip_data::arrow_io::f64_array(&v),
                other => panic!("unexpected {other:?}"),
            };
            (n, a)
        })
        .collect();
    write_columns(&meta, arrays, Default::default()).unwrap();
    let e = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(e.contains("not unique") && e.contains('1'), "{e}");
}

#[test]
fn windows_pad_chunks_clip_the_future_and_normalise() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, Storage::Image, &episodes(), &CAMS);
    let ds = LeRobotDataset::open(&root).unwrap();
    let cfg = WindowConfig {
        future_offset: 5,
        chunk: 4,
        history: 3,
        norm: NormMode::Identity,
        ..WindowConfig::default()
    };
    let s = WindowSampler::new(&ds, cfg.clone()).unwrap();
    let (actions, ad) = ds.vector("action").unwrap();
    // Row 10 of episode 0 (12 frames): chunk rows 10, 11 then padding repeating row 11.
    let w = s.window(10);
    assert_eq!(w.future_row, 11, "future clipped to the episode's last frame");
    assert_eq!(w.action_pad, vec![false, false, true, true]);
    assert_eq!(&w.actions[..ad], &actions[10 * ad..11 * ad]);
    assert_eq!(&w.actions[3 * ad..], &actions[11 * ad..12 * ad]);
    // First frame of episode 1 (row 12): history repeats it and is marked as padding.
    let w = s.window(12);
    assert_eq!(w.proprio_pad, vec![true, true, false]);
    let (state, _) = ds.vector("observation.state").unwrap();
    assert_eq!(&w.proprio[..3], &state[12 * 3..13 * 3]);
    assert_eq!(w.future_row, 17);
    // Mean/std normalisation uses stats.json.
    let s = WindowSampler::new(&ds, WindowConfig { norm: NormMode::MeanStd, ..cfg }).unwrap();
    let mean = &ds.stats["action"].mean;
    let n: usize = ds.num_frames();
    let col_mean: f64 = (0..n).map(|r| actions[r * ad] as f64).sum::<f64>() / n as f64;
    assert!((mean[0] - col_mean).abs() < 1e-5);
    let w = s.window(0);
    let want = (actions[0] as f64 - mean[0]) / ds.stats["action"].std[0];
    assert!((w.actions[0] as f64 - want).abs() < 1e-5);
    assert!(WindowSampler::new(
        &ds,
        WindowConfig { action_key: "nope".into(), ..WindowConfig::default() }
    )
    .is_err());
}
