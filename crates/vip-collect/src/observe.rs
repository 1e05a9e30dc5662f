//! The one mapping from simulator state to what a policy sees: the feature names and schema of
//! a simulator dataset, the robot-state vectors, the target's boxes in each camera, and which
//! simulator camera a dataset camera is. Collection records these ([`crate::collect`]);
//! evaluation rebuilds the same observations live (`vip_eval::eval`), so the two cannot
//! drift apart.

use vip_data::info::{FeatureSpec, Features};
use vip_sim::camera::{body_bbox, CameraImage};
use vip_sim::env::{Action, RobotState, TabletopEnv};
use vip_sim::scene::{BoxColor, CAMERA_NAMES};

/// Names of the joint-state dimensions.
pub const STATE_NAMES: [&str; 8] =
    ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "joint7", "gripper"];
/// Names of an end-effector pose.
pub const EE_POSE_NAMES: [&str; 7] = ["x", "y", "z", "qw", "qx", "qy", "qz"];
/// Names of an end-effector action.
pub const EE_ACTION_NAMES: [&str; 8] = ["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"];
/// Feature name of camera `name`.
pub fn camera_key(name: &str) -> String {
    format!("observation.images.{name}")
}

/// The simulator camera (index into [`CAMERA_NAMES`]) of a dataset camera feature
/// (`observation.images.front`, or the bare name `front`); `None` for another camera.
pub fn camera_index(feature: &str) -> Option<usize> {
    let short = feature.rsplit('.').next().unwrap_or(feature);
    CAMERA_NAMES.iter().position(|n| *n == short)
}

/// The features of a simulator dataset at `width` x `height`.
pub fn sim_features(width: usize, height: usize) -> Features {
    let mut f = Features::default();
    for cam in CAMERA_NAMES {
        f.insert(&camera_key(cam), FeatureSpec::image(height, width));
    }
    f.insert("observation.state", FeatureSpec::vector(&STATE_NAMES));
    f.insert("observation.ee_pose", FeatureSpec::vector(&EE_POSE_NAMES));
    f.insert("action", FeatureSpec::vector(&EE_ACTION_NAMES));
    f.insert("action.joint", FeatureSpec::vector(&STATE_NAMES));
    let bbox_names: Vec<String> = CAMERA_NAMES
        .iter()
        .flat_map(|c| ["x1", "y1", "x2", "y2"].map(|k| format!("{c}.{k}")))
        .collect();
    f.insert(
        "sim.target_bbox",
        FeatureSpec::vector(&bbox_names.iter().map(String::as_str).collect::<Vec<_>>()),
    );
    f.insert("sim.stage", FeatureSpec::scalar("int64"));
    f.insert("sim.target_object", FeatureSpec::scalar("int64"));
    let pose_names: Vec<String> = BoxColor::ALL
        .iter()
        .flat_map(|c| EE_POSE_NAMES.map(|k| format!("{}.{k}", c.name())))
        .collect();
    f.insert(
        "sim.object_poses",
        FeatureSpec::vector(&pose_names.iter().map(String::as_str).collect::<Vec<_>>()),
    );
    let cam_names: Vec<String> =
        CAMERA_NAMES.iter().flat_map(|c| EE_POSE_NAMES.map(|k| format!("{c}.{k}"))).collect();
    f.insert(
        "sim.camera_poses",
        FeatureSpec::vector(&cam_names.iter().map(String::as_str).collect::<Vec<_>>()),
    );
    f.insert("next.reward", FeatureSpec::scalar("float32"));
    f.insert("next.success", FeatureSpec::scalar("bool"));
    f.insert("next.done", FeatureSpec::scalar("bool"));
    f
}

pub(crate) fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// Robot-state features the simulator records (and evaluation can rebuild).
pub const STATE_FEATURES: [&str; 2] = ["observation.state", "observation.ee_pose"];

/// The value of a robot-state feature as `vip collect` records it: `observation.state` (7
/// joints + gripper opening) or `observation.ee_pose` (position + wxyz quaternion); `None` for
/// other names. Evaluation builds the policy's proprioception with the same function.
pub fn state_feature(s: &RobotState, key: &str) -> Option<Vec<f32>> {
    match key {
        "observation.state" => {
            let mut v = f32s(&s.joint_pos);
            v.push(s.gripper as f32);
            Some(v)
        }
        "observation.ee_pose" => {
            let mut v = f32s(&s.ee_pos);
            v.extend(f32s(&s.ee_quat));
            Some(v)
        }
        _ => None,
    }
}

/// Normalised box `x1, y1, x2, y2` of cube `target` in each camera image (from its
/// segmentation; `-1`s where it is not visible or the image has no segmentation), as
/// `sim.target_bbox` stores them.
pub fn target_boxes(
    env: &TabletopEnv,
    cameras: &[CameraImage],
    w: usize,
    h: usize,
    target: BoxColor,
) -> Vec<[f32; 4]> {
    let body = env.cube_body_id(target).map(|b| b as i32);
    cameras
        .iter()
        .map(|cam| {
            match cam.segmentation.as_ref().zip(body).and_then(|(seg, b)| body_bbox(seg, w, b)) {
                Some([x1, y1, x2, y2]) => [
                    x1 as f32 / w as f32,
                    y1 as f32 / h as f32,
                    x2 as f32 / w as f32,
                    y2 as f32 / h as f32,
                ],
                None => [-1.0; 4],
            }
        })
        .collect()
}

/// An action as its dataset feature stores it: `action` (xyz, wxyz, gripper) for an
/// end-effector action, `action.joint` (7 joints, gripper) for joint targets.
pub fn action_vector(action: &Action) -> Vec<f64> {
    match *action {
        Action::EndEffector { pos, quat, gripper } => {
            pos.iter().chain(&quat).copied().chain([gripper]).collect()
        }
        Action::Joint { q, gripper } => q.iter().copied().chain([gripper]).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dataset_cameras_map_back_to_simulator_cameras() {
        for (i, name) in CAMERA_NAMES.iter().enumerate() {
            assert_eq!(camera_index(&camera_key(name)), Some(i));
            assert_eq!(camera_index(name), Some(i));
        }
        assert_eq!(camera_index("observation.images.wrist"), None);
    }

    #[test]
    fn actions_are_stored_in_their_feature_order() {
        let ee =
            Action::EndEffector { pos: [1.0, 2.0, 3.0], quat: [4.0, 5.0, 6.0, 7.0], gripper: 8.0 };
        assert_eq!(action_vector(&ee), [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
        let joint = Action::Joint { q: [0.5; 7], gripper: 0.02 };
        assert_eq!(action_vector(&joint).len(), STATE_NAMES.len());
        let f = sim_features(64, 48);
        assert_eq!(f.get("action").map(|s| s.shape.clone()), Some(vec![EE_ACTION_NAMES.len()]));
    }
}
