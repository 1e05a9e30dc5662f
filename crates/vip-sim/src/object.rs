//! The geometry of a graspable object: its primitive shape, its extents, how the parallel
//! gripper can hold it and how it rests on the table. The evaluation tasks only use the
//! 4.5 cm cube ([`ObjectGeometry::CUBE`]); `pretrain_mix` draws boxes, cylinders, capsules
//! and ellipsoids of several sizes.

use std::f64::consts::{FRAC_PI_2, SQRT_2};
use std::fmt;

use serde::{Deserialize, Serialize};

use crate::scene::{CUBE_SIZE, TABLE_TOP_Z};

/// A MuJoCo primitive an object is made of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObjectShape {
    /// A rectangular box.
    Box,
    /// An upright cylinder.
    Cylinder,
    /// A capsule lying on its side, its axis along the object's x.
    Capsule,
    /// A flattened ellipsoid (a pebble), longest along x, flattest along z.
    Ellipsoid,
}

impl ObjectShape {
    /// Every shape, in a fixed order.
    pub const ALL: [ObjectShape; 4] =
        [ObjectShape::Box, ObjectShape::Cylinder, ObjectShape::Capsule, ObjectShape::Ellipsoid];

    /// English name, as used in instructions.
    pub fn name(self) -> &'static str {
        match self {
            ObjectShape::Box => "box",
            ObjectShape::Cylinder => "cylinder",
            ObjectShape::Capsule => "capsule",
            ObjectShape::Ellipsoid => "ellipsoid",
        }
    }

    /// MuJoCo's geom type.
    pub fn mjcf_type(self) -> &'static str {
        self.name()
    }
}

impl fmt::Display for ObjectShape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One way to hold an object: the hand's yaw relative to the object's yaw, and the width
/// between the fingers' contact faces at that yaw (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspOption {
    /// Hand yaw minus object yaw (rad); at 0 the fingers close along the object's y.
    pub yaw_offset: f64,
    /// The object's width along the finger axis (m).
    pub width: f64,
}

/// Shape and size of an object, in its own frame (x forward, z up when resting).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ObjectGeometry {
    /// The primitive.
    pub shape: ObjectShape,
    /// Half extents of the object's bounding box along its x, y and z (m).
    pub half_extents: [f64; 3],
}

impl ObjectGeometry {
    /// The evaluation tasks' cube.
    pub const CUBE: ObjectGeometry =
        ObjectGeometry { shape: ObjectShape::Box, half_extents: [CUBE_SIZE / 2.0; 3] };

    /// Height of the centre above the surface it rests on (m).
    pub fn half_height(&self) -> f64 {
        self.half_extents[2]
    }

    /// Height of the centre when the object rests on the table (m).
    pub fn resting_z(&self) -> f64 {
        TABLE_TOP_Z + self.half_height()
    }

    /// Radius of the smallest vertical cylinder around the object (m): how far its
    /// footprint reaches from the centre.
    pub fn footprint_radius(&self) -> f64 {
        let [hx, hy, _] = self.half_extents;
        match self.shape {
            ObjectShape::Box if hx == hy => hx * SQRT_2,
            ObjectShape::Box => hx.hypot(hy),
            ObjectShape::Cylinder => hx,
            ObjectShape::Capsule | ObjectShape::Ellipsoid => hx.max(hy),
        }
    }

    /// The yaws the gripper can hold the object at. A box offers both pairs of faces, a
    /// cylinder any yaw (two are offered), capsules and ellipsoids only across their
    /// short horizontal axis.
    pub fn grasp_options(&self) -> Vec<GraspOption> {
        let [hx, hy, _] = self.half_extents;
        match self.shape {
            ObjectShape::Box | ObjectShape::Cylinder => vec![
                GraspOption { yaw_offset: 0.0, width: 2.0 * hy },
                GraspOption { yaw_offset: FRAC_PI_2, width: 2.0 * hx },
            ],
            ObjectShape::Capsule | ObjectShape::Ellipsoid => {
                vec![GraspOption { yaw_offset: 0.0, width: 2.0 * hy }]
            }
        }
    }

    /// MuJoCo `size` attribute of the geom (numbers in their shortest exact form).
    pub fn mjcf_size(&self) -> String {
        let [hx, hy, hz] = self.half_extents;
        match self.shape {
            ObjectShape::Box | ObjectShape::Ellipsoid => format!("{hx} {hy} {hz}"),
            ObjectShape::Cylinder => format!("{hx} {hz}"),
            // Radius, then half length of the straight part; the capsule lies along x.
            ObjectShape::Capsule => format!("{hz} {}", hx - hz),
        }
    }

    /// MuJoCo `quat` attribute of the geom in its body, when not the identity: capsules
    /// turn their axis from z to x.
    pub fn mjcf_quat(&self) -> Option<&'static str> {
        (self.shape == ObjectShape::Capsule).then_some("0.70710678 0 0.70710678 0")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cube_geometry_matches_the_tasks_constants() {
        let c = ObjectGeometry::CUBE;
        assert_eq!(c.half_height(), CUBE_SIZE / 2.0);
        assert_eq!(c.footprint_radius(), CUBE_SIZE * 0.5 * SQRT_2);
        let g = c.grasp_options();
        assert_eq!(g.len(), 2);
        assert!(g.iter().all(|o| o.width == CUBE_SIZE));
    }

    #[test]
    fn capsules_lie_along_x_and_are_held_across() {
        let c = ObjectGeometry { shape: ObjectShape::Capsule, half_extents: [0.04, 0.02, 0.02] };
        assert_eq!(c.mjcf_size(), "0.02 0.02");
        assert!(c.mjcf_quat().is_some());
        assert_eq!(c.grasp_options(), vec![GraspOption { yaw_offset: 0.0, width: 0.04 }]);
        assert_eq!(c.footprint_radius(), 0.04);
    }
}
