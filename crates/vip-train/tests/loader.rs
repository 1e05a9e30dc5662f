//! The training loader: the batch of step `n` depends only on the seed and `n`, whatever the
//! number of worker threads; a loader started at step `s` gives the batches an uninterrupted
//! one gives from `s` (what `--resume` relies on); an epoch visits every training row once.
//! Opening the data refuses statistics that are missing or do not fit their feature.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use vip_data::info::{FeatureSpec, Features};
use vip_data::{ColumnData, DatasetWriter, EpisodeRecord, Storage, WriterOptions};
use vip_nn::checkpoint::InstructionMode;
use vip_nn::policy::PolicyIo;
use vip_train::data::{HostBatch, Loader, TrainData};
use vip_train::TrainConfig;

const CAMS: [&str; 2] = ["observation.images.front", "observation.images.hand"];
const LENGTHS: [usize; 3] = [12, 9, 15];
const BATCH: usize = 8;

/// Three episodes (36 rows) of two 48x32 PNG cameras; the first action dimension of a row is
/// its dataset row, so a batch tells which rows it holds.
fn dataset(dir: &Path) -> PathBuf {
    let (w, h) = (48, 32);
    let mut features = Features::default();
    for c in CAMS {
        features.insert(c, FeatureSpec::image(h, w));
    }
    features.insert("observation.state", FeatureSpec::vector(&["a", "b", "c"]));
    features.insert("action", FeatureSpec::vector(&["row", "v"]));
    let root = dir.join("ds");
    let options = WriterOptions::new(30, "test", features, Storage::Image);
    let mut writer = DatasetWriter::create(&root, options).unwrap();
    let mut row = 0;
    for len in LENGTHS {
        let rows: Vec<f32> = (row..row + len).map(|r| r as f32).collect();
        let action = rows.iter().flat_map(|&r| [r, (r * 0.3).sin()]).collect();
        let state = rows.iter().flat_map(|&r| [r * 0.01, 0.5, -r * 0.02]).collect();
        let cameras = CAMS
            .iter()
            .enumerate()
            .map(|(c, name)| {
                let px = (0..len * w * h * 3).map(|i| ((i * (c + 3) + row) % 251) as u8);
                (name.to_string(), px.collect())
            })
            .collect();
        let columns = BTreeMap::from([
            ("action".to_string(), ColumnData::F32(action)),
            ("observation.state".to_string(), ColumnData::F32(state)),
        ]);
        writer
            .add_episode(&EpisodeRecord { task: "t".into(), length: len, columns, cameras })
            .unwrap();
        row += len;
    }
    writer.finish().unwrap();
    root
}

fn try_open(root: &Path) -> vip_train::Result<TrainData> {
    let config = TrainConfig {
        instruction: InstructionMode::Future,
        future_offset: 5,
        batch_size: BATCH,
        ..TrainConfig::default()
    };
    TrainData::open(&[root.to_path_buf()], &config, &PolicyIo::tiny(), 0, None)
}

fn open(root: &Path) -> Arc<TrainData> {
    Arc::new(try_open(root).unwrap())
}

/// `n` batches of a loader over `data` from step `start`.
fn batches(
    data: &Arc<TrainData>,
    seed: u64,
    start: usize,
    workers: usize,
    n: usize,
) -> Vec<HostBatch> {
    let mut loader = Loader::new(data.clone(), BATCH, seed, start, workers, 2);
    (0..n).map(|_| loader.next_batch().unwrap()).collect()
}

/// What identifies a batch: its (normalised) actions.
fn actions(batches: &[HostBatch]) -> Vec<Vec<f32>> {
    batches.iter().map(|b| b.actions.clone()).collect()
}

/// The dataset row of each sample (the first action of its chunk, denormalised).
fn rows(data: &TrainData, batches: &[HostBatch]) -> Vec<usize> {
    let (mean, std) = (data.stats.action_mean[0], data.stats.action_std[0]);
    let per = data.io.chunk * data.io.action_dim;
    batches
        .iter()
        .flat_map(|b| b.actions.chunks(per).map(|a| (a[0] * std + mean).round() as usize))
        .collect()
}

#[test]
fn loader_batches_depend_only_on_the_seed() {
    let dir = tempfile::tempdir().unwrap();
    let data = open(&dataset(dir.path()));
    let a = batches(&data, 3, 0, 1, 10);
    assert_eq!(actions(&a), actions(&batches(&data, 3, 0, 3, 10)), "worker count matters");
    assert_ne!(actions(&a), actions(&batches(&data, 4, 0, 1, 10)), "seed ignored");
    assert_eq!(actions(&a[4..]), actions(&batches(&data, 3, 4, 2, 6)), "resume differs");
    // Each epoch visits every row once: 36 rows, batches of 8.
    let mut first_epoch = rows(&data, &a)[..36].to_vec();
    first_epoch.sort();
    assert_eq!(first_epoch, (0..36).collect::<Vec<_>>());
    let b = &a[0];
    assert_eq!(b.inputs.len(), BATCH);
    assert_eq!(b.actions.len(), BATCH * 4 * 2);
    assert_eq!(b.action_valid.len(), BATCH * 4);
    assert!(b.stage.is_none());
}

#[test]
fn statistics_shorter_or_longer_than_the_feature_are_refused_before_training() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path());
    assert!(try_open(&root).is_ok());
    let path = root.join("meta/stats.json");
    let original = std::fs::read_to_string(&path).unwrap();
    for (key, feature, value) in [
        ("std", "action", serde_json::json!([1.0])),
        ("std", "observation.state", serde_json::json!([1.0, 1.0, 1.0, 1.0])),
        ("mean", "action", serde_json::json!([0.0, 1e39])),
    ] {
        let mut v: serde_json::Value = serde_json::from_str(&original).unwrap();
        v[feature][key] = value;
        std::fs::write(&path, v.to_string()).unwrap();
        // It used to open, and the loader thread panicked indexing the short std.
        let e = try_open(&root).err().expect("refused").to_string();
        assert!(e.contains("meta/stats.json") && e.contains(feature) && e.contains(key), "{e}");
        assert_eq!(e.lines().count(), 1, "{e}");
    }
}

#[test]
fn a_dataset_without_stats_json_is_refused_with_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path());
    std::fs::remove_file(root.join("meta/stats.json")).unwrap();
    let e = try_open(&root).err().expect("no training on raw values").to_string();
    assert!(
        e.contains("meta/stats.json")
            && e.contains(
                "this dataset has no meta/stats.json; LeRobot writes one with every dataset"
            ),
        "{e}"
    );
    // Statistics present but without the action feature: also refused, naming it.
    let root2 = dir.path().join("partial");
    std::fs::rename(&root, &root2).unwrap();
    std::fs::write(root2.join("meta/stats.json"), "{}").unwrap();
    let e = try_open(&root2).err().expect("refused").to_string();
    assert!(e.contains("no statistics for feature 'action'"), "{e}");
}

#[test]
fn fine_tuning_on_the_future_frame_shows_the_crop_cameras() {
    use burn::prelude::Device;
    use vip_nn::preprocess::{ImageRef, InputBatch, InstructionInput};
    let dir = tempfile::tempdir().unwrap();
    let data = try_open(&dataset(dir.path())).unwrap();
    assert_eq!(data.spec.crop_camera, 0);
    let samples: Vec<usize> = (0..data.len()).collect();
    let got = data.assemble(0, &samples).unwrap().inputs.into_tensors(&Device::flex()).unwrap().1;
    // The same samples with the front camera's frame t+5 (clipped to the episode) as instruction.
    let src = &data.sets[0];
    let frame = |cam: usize, r: usize| ImageRef {
        rgb: src.frames.frame(cam, r),
        width: src.frames.width,
        height: src.frames.height,
    };
    let mut want = InputBatch::new(&data.io);
    for &(_, row) in &data.items {
        let e = &src.ds.episodes[src.ds.episode_of(row)];
        let future = (row + 5).min(e.to_index - 1);
        let proprio = vec![0.0; data.io.history * data.io.proprio_dim];
        let image = InstructionInput::Image { image: frame(0, future), bbox: [0.0, 0.0, 1.0, 1.0] };
        want.push(&[frame(0, row), frame(1, row)], &proprio, image).unwrap();
    }
    let want = want.into_tensors(&Device::flex()).unwrap().1;
    assert_eq!(got.image.into_data(), want.image.into_data(), "not the front camera's future");
}
