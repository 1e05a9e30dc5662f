//! DROID as LeRobot publishes it (`droid_1.0.1`): 15 fps Franka episodes with two exterior
//! cameras and a wrist camera (180x320, AV1), `observation.state` = 7 joints + gripper,
//! `action` = absolute joint targets + gripper, and failed episodes included.
//!
//! For pre-training: keep the episodes whose `is_episode_successful` flag is set, and map
//! the cameras onto vip's roles (exterior 1 → front, exterior 2 → left, wrist → hand).
//! Episode-index uniqueness is validated by [`crate::reader::load_episodes`] for every dataset.

use crate::error::{DataError, Result};
use crate::info::{DatasetInfo, FeatureSpec, Features};
use crate::reader::LeRobotDataset;
use crate::window::WindowConfig;

/// DROID's camera features, in vip's camera order (front, left, hand).
pub const DROID_CAMERAS: [&str; 3] = [
    "observation.images.exterior_1_left",
    "observation.images.exterior_2_left",
    "observation.images.wrist_left",
];
/// vip camera roles of [`DROID_CAMERAS`].
pub const DROID_CAMERA_ROLES: [&str; 3] = ["front", "left", "hand"];
/// DROID's per-frame success flag.
pub const SUCCESS_FLAG: &str = "is_episode_successful";
/// DROID's frame rate.
pub const DROID_FPS: u32 = 15;

/// Does this dataset look like DROID (its three cameras are present)?
pub fn is_droid(info: &DatasetInfo) -> bool {
    DROID_CAMERAS.iter().all(|c| info.features.get(c).is_some_and(FeatureSpec::is_camera))
}

/// Positions (in `ds.episodes`) of the successful episodes.
pub fn successful_episodes(ds: &LeRobotDataset) -> Result<Vec<usize>> {
    let flags = ds.flags(SUCCESS_FLAG).ok_or_else(|| {
        DataError::invalid(
            &ds.root.join("meta/info.json"),
            format!("no bool feature '{SUCCESS_FLAG}': is this DROID in LeRobot format?"),
        )
    })?;
    Ok(ds
        .episodes
        .iter()
        .enumerate()
        .filter(|(_, e)| e.length > 0 && flags[e.from_index])
        .map(|(i, _)| i)
        .collect())
}

/// All rows of the given episode positions.
pub fn rows_of(ds: &LeRobotDataset, episodes: &[usize]) -> Vec<usize> {
    episodes.iter().flat_map(|&e| ds.episodes[e].from_index..ds.episodes[e].to_index).collect()
}

/// Window settings for DROID: joint state in, joint targets out, future frame 1 s ahead.
pub fn window_config() -> WindowConfig {
    WindowConfig {
        future_offset: DROID_FPS as usize,
        state_keys: vec!["observation.state".into()],
        action_key: "action".into(),
        ..WindowConfig::default()
    }
}

/// The features of the DROID schema that vip reads (cameras at `height` x `width`),
/// e.g. to make DROID-shaped test data.
pub fn droid_features(height: usize, width: usize) -> Features {
    let mut f = Features::default();
    for c in DROID_CAMERAS {
        f.insert(c, FeatureSpec::video(height, width, DROID_FPS, "av1"));
    }
    let joints =
        ["joint_0", "joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6", "gripper"];
    f.insert("observation.state", FeatureSpec::vector(&joints));
    f.insert(
        "observation.state.cartesian_position",
        FeatureSpec::vector(&["x", "y", "z", "roll", "pitch", "yaw"]),
    );
    f.insert("action", FeatureSpec::vector(&joints));
    f.insert(SUCCESS_FLAG, FeatureSpec::scalar("bool"));
    f.insert("language_instruction", FeatureSpec::scalar("string"));
    f
}
