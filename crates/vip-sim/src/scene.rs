//! The numbers of the tabletop scene (docs/architecture.md, *Simulator facts*): table, container, cube size and colours,
//! and where the cameras stand. The MJCF built from them is [`crate::mjcf`].
//!
//! Nothing here depends on another module of the crate: every other module may use it.

use serde::{Deserialize, Serialize};

/// Height of the table top (m).
pub const TABLE_TOP_Z: f64 = 0.4;
/// Centre of the table along x (m).
pub const TABLE_CENTER_X: f64 = 0.5;
/// Edge length of every cube (m).
pub const CUBE_SIZE: f64 = 0.045;
/// Centre of the container's base (x, y).
pub const CONTAINER_CENTER: [f64; 2] = [0.5, -0.2];
/// Outer size of the container's base (x, y), m.
pub const CONTAINER_SIZE: [f64; 2] = [0.3, 0.2];
/// Height of the container's walls (m).
pub const CONTAINER_WALL_HEIGHT: f64 = 0.05;
/// Thickness of the container's base and walls (m).
pub const CONTAINER_WALL_THICKNESS: f64 = 0.01;

/// The names of the four cameras, in the order observations list them.
pub const CAMERA_NAMES: [&str; 4] = ["front", "left", "right", "hand"];

/// The five cube colours; the instruction names cubes by colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BoxColor {
    /// Red; the only cube of `move_box`.
    Red,
    /// Green.
    Green,
    /// Blue.
    Blue,
    /// Yellow.
    Yellow,
    /// Purple.
    Purple,
}

impl BoxColor {
    /// All colours in their fixed order.
    pub const ALL: [BoxColor; 5] =
        [BoxColor::Red, BoxColor::Green, BoxColor::Blue, BoxColor::Yellow, BoxColor::Purple];

    /// Lower-case English name, as used in instructions and body names.
    pub fn name(self) -> &'static str {
        match self {
            BoxColor::Red => "red",
            BoxColor::Green => "green",
            BoxColor::Blue => "blue",
            BoxColor::Yellow => "yellow",
            BoxColor::Purple => "purple",
        }
    }

    /// Surface colour as RGBA in 0..1.
    pub fn rgba(self) -> [f32; 4] {
        match self {
            BoxColor::Red => [0.85, 0.12, 0.1, 1.0],
            BoxColor::Green => [0.15, 0.7, 0.2, 1.0],
            BoxColor::Blue => [0.12, 0.3, 0.9, 1.0],
            BoxColor::Yellow => [0.95, 0.85, 0.1, 1.0],
            BoxColor::Purple => [0.6, 0.2, 0.75, 1.0],
        }
    }

    /// Name of the cube's body in the MJCF.
    pub fn body_name(self) -> String {
        format!("box_{}", self.name())
    }
}

/// A fixed camera: where it is and what it looks at, in world coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPlacement {
    /// Camera name (one of [`CAMERA_NAMES`]).
    pub name: &'static str,
    /// Position (m).
    pub pos: [f64; 3],
    /// Point the optical axis passes through (m).
    pub look_at: [f64; 3],
    /// Vertical field of view (degrees).
    pub fovy: f64,
}

/// The three peripheral cameras; the hand camera is attached to the gripper.
pub const PERIPHERAL_CAMERAS: [CameraPlacement; 3] = [
    CameraPlacement {
        name: "front",
        pos: [1.08, 0.0, 0.88],
        look_at: [0.42, -0.02, 0.45],
        fovy: 48.0,
    },
    CameraPlacement {
        name: "left",
        pos: [0.62, 0.62, 0.82],
        look_at: [0.45, -0.02, 0.42],
        fovy: 52.0,
    },
    CameraPlacement {
        name: "right",
        pos: [0.62, -0.72, 0.82],
        look_at: [0.45, 0.02, 0.42],
        fovy: 52.0,
    },
];

/// MuJoCo `xyaxes` for a camera at `pos` looking at `target` with world z up.
/// MuJoCo cameras look along their local -z with +y up in the image.
pub fn look_at_xyaxes(pos: [f64; 3], target: [f64; 3]) -> [f64; 6] {
    let f = normalize(sub(target, pos));
    let up = [0.0, 0.0, 1.0];
    let x = normalize(cross(f, up));
    let y = cross(x, f);
    [x[0], x[1], x[2], y[0], y[1], y[2]]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn normalize(a: [f64; 3]) -> [f64; 3] {
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_axes_are_orthonormal() {
        let ax = look_at_xyaxes([1.0, 0.5, 1.0], [0.5, 0.0, 0.4]);
        let x = [ax[0], ax[1], ax[2]];
        let y = [ax[3], ax[4], ax[5]];
        let dot: f64 = (0..3).map(|i| x[i] * y[i]).sum();
        assert!(dot.abs() < 1e-9);
        assert!(((0..3).map(|i| x[i] * x[i]).sum::<f64>() - 1.0).abs() < 1e-9);
        assert!(((0..3).map(|i| y[i] * y[i]).sum::<f64>() - 1.0).abs() < 1e-9);
        assert!(y[2] > 0.0, "image up must point upwards");
    }
}
