//! Collection end to end: deterministic whatever the number of workers, the simulator's
//! ground truth in every frame, `pretrain_mix` with the evaluation tasks' features, and bad
//! settings refused before anything is written.

use std::path::Path;

use vip_collect::collect::{collect, CollectConfig, DEFAULT_TAIL_SECONDS};
use vip_data::check::check;
use vip_data::{LeRobotDataset, Storage};
use vip_sim::task::TaskKind;

/// Collects `episodes` expert episodes of `task` from `seed` at 64x48 PNG into `dir/name`.
fn collect_small(
    dir: &Path,
    name: &str,
    task: TaskKind,
    episodes: usize,
    seed: u64,
    workers: usize,
) -> LeRobotDataset {
    let cfg = CollectConfig {
        seed,
        image_size: (64, 48),
        storage: Storage::Image,
        workers,
        ..CollectConfig::new(task, episodes, dir.join(name))
    };
    collect(&cfg, |_, _| {}).unwrap();
    LeRobotDataset::open(&dir.join(name)).unwrap()
}

#[test]
fn collection_is_deterministic_and_carries_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    let run = |workers: usize, name: &str| {
        collect_small(dir.path(), name, TaskKind::MoveBox, 2, 40, workers)
    };
    let a = run(1, "one");
    let b = run(2, "two");
    assert_eq!(a.num_frames(), b.num_frames());
    for key in ["observation.state", "action", "sim.target_bbox", "sim.object_poses"] {
        assert_eq!(a.vector(key), b.vector(key), "{key} differs between 1 and 2 workers");
    }
    assert_eq!(a.images("observation.images.front"), b.images("observation.images.front"));
    assert!(check(&dir.path().join("one")).is_empty());
    assert_eq!(a.tasks, vec!["put the red box in the container".to_string()]);
    // The red cube is visible in the front camera at the first frame, with a sane box.
    let (bbox, _) = a.vector("sim.target_bbox").unwrap();
    let front = &bbox[0..4];
    assert!(
        front[0] >= 0.0 && front[0] < front[2] && front[1] < front[3] && front[2] <= 1.0,
        "{front:?}"
    );
    // The last frame of each episode is done, and the episode succeeded.
    let done = a.flags("next.done").unwrap();
    let success = a.flags("next.success").unwrap();
    for e in &a.episodes {
        assert!(done[e.to_index - 1] && success[e.to_index - 1]);
        assert!(!done[e.from_index]);
    }
    // The expert keeps going for the tail after the first success, so the release is
    // recorded whole: the fingers finish opening and the hand starts to rise.
    let tail = (DEFAULT_TAIL_SECONDS * vip_sim::env::CONTROL_HZ).round() as usize;
    let (state, sd) = a.vector("observation.state").unwrap();
    let (ee, ed) = a.vector("observation.ee_pose").unwrap();
    for e in &a.episodes {
        let first = (e.from_index..e.to_index).find(|&r| success[r]).unwrap();
        assert_eq!(e.to_index - 1 - first, tail, "rows after the first success");
        assert!(done[e.from_index..e.to_index - 1].iter().all(|d| !d), "only the last row is done");
        let opening = |r: usize| state[r * sd + 7];
        let z = |r: usize| ee[r * ed + 2];
        let last = e.to_index - 1;
        assert!(opening(last) >= opening(first), "opening {} -> {}", opening(first), opening(last));
        assert!(z(last) > z(first) + 0.005, "hand height {} -> {}", z(first), z(last));
    }
}

#[test]
fn pretrain_mix_collects_with_the_evaluation_tasks_features() {
    let dir = tempfile::tempdir().unwrap();
    let run = |task: TaskKind, workers: usize, name: &str| {
        collect_small(dir.path(), name, task, 3, 10, workers)
    };
    let mix = run(TaskKind::PretrainMix, 1, "mix");
    let mix2 = run(TaskKind::PretrainMix, 2, "mix2");
    let cubes = run(TaskKind::TransportBox, 1, "cubes");
    assert!(check(&dir.path().join("mix")).is_empty());
    assert_eq!(mix.column_names().collect::<Vec<_>>(), cubes.column_names().collect::<Vec<_>>());
    for key in [
        "observation.state",
        "observation.ee_pose",
        "action",
        "action.joint",
        "sim.target_bbox",
        "sim.object_poses",
        "sim.camera_poses",
    ] {
        assert_eq!(
            mix.vector(key).unwrap().1,
            cubes.vector(key).unwrap().1,
            "{key} has another width"
        );
        assert_eq!(mix.vector(key), mix2.vector(key), "{key} differs between 1 and 2 workers");
    }
    assert_eq!(mix.images("observation.images.front"), mix2.images("observation.images.front"));
    assert_eq!(mix.episodes.len(), 3, "the expert solved every episode");
    assert!(mix.tasks.iter().all(|t| t.contains("mark")), "{:?}", mix.tasks);
    // Stage 0 throughout; the target slot is one of the five; the camera poses change
    // between episodes (jitter) but not within one.
    assert!(mix.ints("sim.stage").unwrap().iter().all(|&s| s == 0));
    assert!(mix.ints("sim.target_object").unwrap().iter().all(|&t| (0..5).contains(&t)));
    let (cams, cd) = mix.vector("sim.camera_poses").unwrap();
    let e = &mix.episodes;
    let row = |r: usize| &cams[r * cd..r * cd + 7];
    assert_eq!(row(e[0].from_index), row(e[0].to_index - 1));
    assert_ne!(row(e[0].from_index), row(e[1].from_index));
    let (bbox, _) = mix.vector("sim.target_bbox").unwrap();
    assert!(
        bbox[0] >= 0.0 && bbox[0] < bbox[2],
        "target visible in the front camera: {:?}",
        &bbox[..4]
    );
}

#[test]
fn a_negative_or_nan_tail_is_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    for tail in [-1.0, f64::NAN] {
        let cfg = CollectConfig {
            image_size: (64, 48),
            storage: Storage::Image,
            tail_seconds: tail,
            ..CollectConfig::new(TaskKind::MoveBox, 1, &out)
        };
        let err = collect(&cfg, |_, _| {}).unwrap_err().to_string();
        assert!(err.contains("--tail-seconds"), "{err}");
        assert!(
            !out.exists() && std::fs::read_dir(dir.path()).unwrap().count() == 0,
            "nothing written"
        );
    }
}
