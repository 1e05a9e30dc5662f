//! Bad dataset files give one-line errors naming the file, the field and what is allowed,
//! and never a panic, a hang or a silently wrong result: each case of the issue "Faults and
//! hostile input" (tests/fuzz.rs throws random ones at the same entry points).

#[path = "support/meta.rs"]
mod meta;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Duration;

use meta::{edit_meta, HUGE_WIDTH_DATA_PATH};
use vip_data::check::check;
use vip_data::info::{DatasetInfo, FeatureSpec, Features};
use vip_data::media::VideoCodec;
use vip_data::window::{NormMode, WindowConfig, WindowSampler};
use vip_data::{ColumnData, DatasetWriter, EpisodeRecord, LeRobotDataset, Storage, WriterOptions};

const CAM: &str = "observation.images.front";
const W: usize = 16;
const H: usize = 12;

/// Two short episodes with one camera, a 3-D state and a 2-D action, written by the crate.
fn dataset(dir: &Path, name: &str, storage: Storage) -> PathBuf {
    let mut features = Features::default();
    features.insert(CAM, FeatureSpec::image(H, W));
    features.insert("observation.state", FeatureSpec::vector(&["a", "b", "c"]));
    features.insert("action", FeatureSpec::vector(&["u", "v"]));
    let root = dir.join(name);
    let mut w =
        DatasetWriter::create(&root, WriterOptions::new(30, "test", features, storage)).unwrap();
    for (k, len) in [6usize, 5].into_iter().enumerate() {
        let columns = BTreeMap::from([
            (
                "observation.state".to_string(),
                ColumnData::F32((0..len * 3).map(|i| i as f32 * 0.1).collect()),
            ),
            (
                "action".to_string(),
                ColumnData::F32((0..len * 2).map(|i| (i as f32 + k as f32).sin()).collect()),
            ),
        ]);
        let cameras = BTreeMap::from([(
            CAM.to_string(),
            (0..len * W * H * 3).map(|i| (i % 200) as u8).collect(),
        )]);
        w.add_episode(&EpisodeRecord { task: format!("task {k}"), length: len, columns, cameras })
            .unwrap();
    }
    w.finish().unwrap();
    root
}

fn one_line(e: impl ToString) -> String {
    let e = e.to_string();
    assert_eq!(e.lines().count(), 1, "one line: {e}");
    e
}

/// The error opening `root` (its dataset's Debug text is too long for a failure message).
fn open_err(root: &Path) -> String {
    match LeRobotDataset::open(root) {
        Ok(_) => panic!("{} opened", root.display()),
        Err(e) => e.to_string(),
    }
}

fn problems(root: &Path) -> String {
    check(root).iter().map(|p| format!("{}: {}", p.file, p.message)).collect::<Vec<_>>().join("\n")
}

/// Runs `f` on another thread and fails the test, instead of hanging it, past `secs`.
fn within<T: Send + 'static>(secs: u64, f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(f());
    });
    rx.recv_timeout(Duration::from_secs(secs))
        .unwrap_or_else(|_| panic!("did not finish within {secs} s"))
}

#[test]
fn case1_a_huge_width_or_unknown_placeholder_in_a_path_template_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), "width", Storage::Image);
    edit_meta(&root, "info.json", |v| v["data_path"] = HUGE_WIDTH_DATA_PATH.into());
    let e = one_line(DatasetInfo::load(&root).unwrap_err());
    assert!(
        e.contains("meta/info.json") && e.contains("data_path") && e.contains("above 32"),
        "{e}"
    );
    assert!(e.contains("{chunk_index}, {file_index}"), "says what is allowed: {e}");
    let p = problems(&root);
    assert!(p.contains("info.json") && p.contains("data_path"), "{p}");

    let root = dataset(dir.path(), "unknown", Storage::Video(VideoCodec::H264));
    edit_meta(&root, "info.json", |v| {
        v["video_path"] = "videos/{video_key}/{episode_index:03d}.mp4".into();
    });
    let e = one_line(open_err(&root));
    assert!(
        e.contains("video_path") && e.contains("unknown placeholder {episode_index:03d}"),
        "{e}"
    );
    assert!(e.contains("{video_key}, {chunk_index}, {file_index}"), "{e}");
}

#[test]
fn case2_a_camera_shape_without_height_width_3_is_refused_by_every_reader() {
    let dir = tempfile::tempdir().unwrap();
    for (name, shape) in [
        ("short", serde_json::json!([12])),
        ("two", serde_json::json!([12, 16])),
        ("empty", serde_json::json!([])),
    ] {
        let root = dataset(dir.path(), name, Storage::Image);
        edit_meta(&root, "info.json", |v| v["features"][CAM]["shape"] = shape.clone());
        let e = one_line(DatasetInfo::load(&root).unwrap_err());
        assert!(
            e.contains("meta/info.json")
                && e.contains(CAM)
                && e.contains("[height, width, 3]")
                && e.contains("8192"),
            "{e}"
        );
        let e = one_line(open_err(&root));
        assert!(e.contains("[height, width, 3]"), "{e}");
        let p = problems(&root);
        assert!(p.contains("info.json") && p.contains(CAM), "check reports it: {p}");
    }
}

#[test]
fn case3_a_zero_size_video_camera_is_refused_and_the_decoder_never_loops() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), "zero", Storage::Video(VideoCodec::H264));
    edit_meta(&root, "info.json", |v| v["features"][CAM]["shape"] = serde_json::json!([0, 0, 3]));
    let e = one_line(open_err(&root));
    assert!(e.contains(CAM) && e.contains("[0, 0, 3]") && e.contains("1..=8192"), "{e}");
    assert!(problems(&root).contains("[0, 0, 3]"));
    // The decoder itself refuses zero-size frames (it used to read 0 bytes forever).
    let video = root.join(format!("videos/{CAM}/chunk-000/file-000.mp4"));
    for (w, h) in [(0, 0), (0, 12), (16, 0)] {
        let video = video.clone();
        let got = within(20, move || {
            let mut frames = 0usize;
            vip_data::video::decode_frames(&video, w, h, |_| {
                frames += 1;
                if frames > 1000 {
                    Err(vip_data::DataError::Usage("looping".into()))
                } else {
                    Ok(())
                }
            })
            .map_err(|e| e.to_string())
        });
        let e = got.unwrap_err();
        assert!(e.contains(&format!("{w}x{h}")) && e.contains("1..=8192"), "{e}");
    }
}

#[test]
fn case4_statistics_of_the_wrong_length_or_not_finite_are_refused_on_open() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&str, &str, serde_json::Value, &str); 5] = [
        ("short", "std", serde_json::json!([1.0]), "'std' has 1 values, the feature has 2"),
        ("long", "mean", serde_json::json!([0.0, 0.0, 0.0]), "'mean' has 3 values"),
        ("null", "std", serde_json::json!([1.0, null]), "'std' holds something other than numbers"),
        ("huge", "mean", serde_json::json!([0.0, 1e300]), "'mean'[1] is 1e300"),
        ("q", "q50", serde_json::json!([0.0]), "'q50' has 1 values"),
    ];
    for (name, key, value, want) in cases {
        let root = dataset(dir.path(), name, Storage::Image);
        edit_meta(&root, "stats.json", |v| v["action"][key] = value.clone());
        let e = one_line(open_err(&root));
        assert!(
            e.contains("meta/stats.json") && e.contains("feature 'action'") && e.contains(want),
            "{name}: {e}"
        );
        assert!(problems(&root).contains(want), "check reports it ({name})");
    }
    // A camera's statistics are per colour channel.
    let root = dataset(dir.path(), "camera", Storage::Image);
    edit_meta(&root, "stats.json", |v| v[CAM]["std"] = serde_json::json!([[[0.1]], [[0.1]]]));
    let e = one_line(open_err(&root));
    assert!(e.contains(CAM) && e.contains("'std' has 2 values, the feature has 3"), "{e}");
}

#[test]
fn case5_without_stats_json_reading_works_but_normalising_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), "nostats", Storage::Image);
    std::fs::remove_file(root.join("meta/stats.json")).unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let raw = WindowConfig { norm: NormMode::Identity, chunk: 2, history: 1, ..Default::default() };
    assert!(WindowSampler::new(&ds, raw.clone()).is_ok(), "raw windows need no statistics");
    let e = WindowSampler::new(&ds, WindowConfig { norm: NormMode::MeanStd, ..raw })
        .err()
        .expect("mean/std windows without stats.json are refused");
    let e = one_line(e);
    assert!(
        e.contains("meta/stats.json")
            && e.contains(
                "this dataset has no meta/stats.json; LeRobot writes one with every dataset"
            ),
        "{e}"
    );
    let p = problems(&root);
    assert!(p.contains("stats.json") && p.contains("LeRobot writes one"), "{p}");
}
