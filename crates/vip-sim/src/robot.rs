//! The Panda-like arm: the public Franka modified-DH table, joint limits and home pose
//! (docs/architecture.md, *Simulator facts*). The MJCF body tree in [`crate::scene`] is built from these numbers.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

/// Number of arm joints.
pub const ARM_DOF: usize = 7;

/// One row of a modified (Craig) Denavit–Hartenberg table: frame i-1 to frame i is
/// `Rot_x(alpha) · Trans_x(a) · Rot_z(theta_i) · Trans_z(d)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhRow {
    /// Link length along the previous x axis (m).
    pub a: f64,
    /// Link offset along the joint's z axis (m).
    pub d: f64,
    /// Link twist about the previous x axis (rad).
    pub alpha: f64,
}

/// The Franka Panda modified-DH table, joints 1..7.
pub const PANDA_DH: [DhRow; ARM_DOF] = [
    DhRow { a: 0.0, d: 0.333, alpha: 0.0 },
    DhRow { a: 0.0, d: 0.0, alpha: -FRAC_PI_2 },
    DhRow { a: 0.0, d: 0.316, alpha: FRAC_PI_2 },
    DhRow { a: 0.0825, d: 0.0, alpha: FRAC_PI_2 },
    DhRow { a: -0.0825, d: 0.384, alpha: -FRAC_PI_2 },
    DhRow { a: 0.0, d: 0.0, alpha: FRAC_PI_2 },
    DhRow { a: 0.088, d: 0.0, alpha: FRAC_PI_2 },
];

/// Distance from joint 7's frame to the flange along its z axis (m).
pub const FLANGE_D: f64 = 0.107;

/// Joint position limits (rad), joints 1..7.
pub const JOINT_LIMITS: [(f64, f64); ARM_DOF] = [
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
];

/// Ready pose with the hand pointing straight down over the table.
pub const HOME_QPOS: [f64; ARM_DOF] =
    [0.0, -FRAC_PI_4, 0.0, -3.0 * FRAC_PI_4, 0.0, FRAC_PI_2, FRAC_PI_4];

/// Maximum opening between the two fingers (m).
pub const GRIPPER_MAX_WIDTH: f64 = 0.08;

/// Distance from the hand's origin to the tool centre point between the finger pads (m).
pub const TCP_OFFSET: f64 = 0.1034;

/// Position and rotation (w, x, y, z) of frame i relative to frame i-1 at theta = 0,
/// i.e. `Rot_x(alpha) · Trans_x(a) · Trans_z(d)`.
pub fn dh_body_pose(row: &DhRow) -> ([f64; 3], [f64; 4]) {
    let (s, c) = row.alpha.sin_cos();
    let pos = [row.a, -s * row.d, c * row.d];
    let half = row.alpha / 2.0;
    let quat = [half.cos(), half.sin(), 0.0, 0.0];
    (pos, quat)
}
