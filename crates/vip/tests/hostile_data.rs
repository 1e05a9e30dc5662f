//! Broken datasets through the binary: `vip dataset info`, `vip dataset check`, `vip flows`
//! and `vip finetune` exit 1 with one line on stderr naming the file and the field, never a
//! panic (exit 101) or a hang.

mod common;
#[path = "../../vip-data/tests/support/meta.rs"]
mod meta;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use common::{finetune_tiny, vip};
use meta::{edit_meta, HUGE_WIDTH_DATA_PATH};
use vip_data::info::{FeatureSpec, Features};
use vip_data::media::VideoCodec;
use vip_data::{ColumnData, DatasetWriter, EpisodeRecord, Storage, WriterOptions};

const CAM: &str = "observation.images.front";

/// Two episodes of one 16x12 camera, an 8-D state and action, as `vip collect` lays them out.
fn dataset(dir: &Path, name: &str, storage: Storage) -> PathBuf {
    let (w, h) = (16, 12);
    let mut features = Features::default();
    features.insert(CAM, FeatureSpec::image(h, w));
    let names = ["j1", "j2", "j3", "j4", "j5", "j6", "j7", "g"];
    features.insert("observation.state", FeatureSpec::vector(&names));
    features.insert("action", FeatureSpec::vector(&names));
    let root = dir.join(name);
    let mut writer =
        DatasetWriter::create(&root, WriterOptions::new(30, "test", features, storage)).unwrap();
    for (k, len) in [8usize, 6].into_iter().enumerate() {
        let values = |s: f32| ColumnData::F32((0..len * 8).map(|i| (i as f32 * s).sin()).collect());
        let columns = BTreeMap::from([
            ("observation.state".to_string(), values(0.1)),
            ("action".to_string(), values(0.2)),
        ]);
        let cameras = BTreeMap::from([(
            CAM.to_string(),
            (0..len * w * h * 3).map(|i| ((i + k) % 256) as u8).collect(),
        )]);
        writer
            .add_episode(&EpisodeRecord { task: "move".into(), length: len, columns, cameras })
            .unwrap();
    }
    writer.finish().unwrap();
    root
}

/// Runs `cmd`, failing the test past `secs` instead of hanging.
fn run_within(cmd: &mut Command, secs: u64) -> (Output, Duration) {
    let start = Instant::now();
    let mut child = cmd
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("vip runs");
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(secs) {
            let _ = child.kill();
            panic!("{cmd:?} still running after {secs} s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    (child.wait_with_output().unwrap(), start.elapsed())
}

/// Runs `vip ARGS DIR`, asserts it exits 1 with one line on stderr; returns (stdout, stderr).
fn fails_in_one_line(args: &[&str], dir: &Path) -> (String, String) {
    let (out, _) = run_within(vip().args(args).arg(dir), 120);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(1), "{args:?}: exit 1, not a panic\n{stdout}\n{stderr}");
    assert_eq!(stderr.lines().count(), 1, "{args:?}: one line on stderr:\n{stderr}");
    (stdout, stderr)
}

#[test]
fn case1_a_huge_template_width_is_one_line_from_info_and_check() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), "width", Storage::Image);
    edit_meta(&root, "info.json", |v| v["data_path"] = HUGE_WIDTH_DATA_PATH.into());
    let (_, e) = fails_in_one_line(&["dataset", "info"], &root);
    assert!(
        e.contains("meta/info.json") && e.contains("data_path") && e.contains("above 32"),
        "{e}"
    );
    let (out, _) = fails_in_one_line(&["dataset", "check"], &root);
    assert!(out.contains("data_path"), "check reports it: {out}");
}

#[test]
fn case2_a_camera_shape_of_one_entry_is_one_line_from_info_check_and_flows() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), "shape", Storage::Image);
    edit_meta(&root, "info.json", |v| v["features"][CAM]["shape"] = serde_json::json!([12]));
    let (_, e) = fails_in_one_line(&["dataset", "info"], &root);
    assert!(e.contains(CAM) && e.contains("[height, width, 3]"), "{e}");
    let (out, _) = fails_in_one_line(&["dataset", "check"], &root);
    assert!(out.contains(CAM) && out.contains("[height, width, 3]"), "not 'valid': {out}");
    let (_, e) = fails_in_one_line(&["flows", "--tracker", "klt", "--dataset"], &root);
    assert!(e.contains("[height, width, 3]"), "{e}");
}

#[test]
fn case3_a_zero_size_video_camera_is_one_line_not_a_hang() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), "zero", Storage::Video(VideoCodec::H264));
    edit_meta(&root, "info.json", |v| v["features"][CAM]["shape"] = serde_json::json!([0, 0, 3]));
    for args in
        [&["dataset", "info"][..], &["dataset", "check"], &["dataset", "bench", "--batches", "1"]]
    {
        let (out, e) = fails_in_one_line(args, &root);
        assert!(format!("{out}{e}").contains("[0, 0, 3]"), "{args:?}: {out}{e}");
    }
}

#[test]
fn case5_without_stats_json_reading_works_and_training_refuses_with_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), "nostats", Storage::Image);
    std::fs::remove_file(root.join("meta/stats.json")).unwrap();
    let (out, _) = run_within(vip().args(["dataset", "info"]).arg(&root), 60);
    assert!(
        out.status.success(),
        "info needs no statistics: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (out, _) = fails_in_one_line(&["dataset", "check"], &root);
    assert!(out.contains("meta/stats.json") && out.contains("LeRobot writes one"), "{out}");
    let run = dir.path().join("run");
    let (out, _) = run_within(&mut finetune_tiny(&root, 1, &run, &[]), 120);
    let e = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(1), "{e}");
    assert_eq!(e.lines().count(), 1, "{e}");
    assert!(
        e.contains("meta/stats.json")
            && e.contains(
                "this dataset has no meta/stats.json; LeRobot writes one with every dataset"
            ),
        "{e}"
    );
}

#[test]
fn case6_a_hanging_ffprobe_is_stopped_at_the_limit_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), "video", Storage::Video(VideoCodec::H264));
    // A stand-in ffprobe that never answers, first on PATH (`exec`: the kill reaches it).
    let bin = dir.path().join("bin");
    std::fs::create_dir(&bin).unwrap();
    let fake = bin.join("ffprobe");
    std::fs::write(&fake, "#!/bin/sh\nexec sleep 30\n").unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap_or_default());
    let mut cmd = vip();
    cmd.args(["dataset", "check"]).arg(&root).env("PATH", path).env("VIP_MEDIA_TIMEOUT_S", "1");
    let (out, took) = run_within(&mut cmd, 25);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(1), "{stdout}{stderr}");
    assert!(took < Duration::from_secs(10), "stopped at the limit, took {took:?}");
    assert!(
        stdout.contains("file-000.mp4") && stdout.contains("ffprobe was still running after 1 s"),
        "{stdout}"
    );
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
}
