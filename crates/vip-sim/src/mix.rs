//! `pretrain_mix`: a varied pick-and-place scenario for pre-training, unlike the three
//! evaluation tasks. Every episode draws, from its seed alone, 2–5 objects of several shapes,
//! sizes and colours, one of which is to be put on a marked spot of the table; the light,
//! the table's colour, the peripheral cameras' poses and whether the container stands on the
//! table change too. It stands in for the other robots' and scenes' data the paper
//! pre-trains on (DROID), which cannot be downloaded here.
//!
//! Objects keep the slots of the cube tasks: object k is the body named after
//! `BoxColor::ALL[k]` (`box_red`, `box_green`, …) whatever it looks like, so datasets keep
//! their five-object pose layout.

use std::f64::consts::PI;

use rand::seq::SliceRandom;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::object::{ObjectGeometry, ObjectShape};
use crate::scene::{
    BoxColor, CameraPlacement, CONTAINER_CENTER, CONTAINER_SIZE, PERIPHERAL_CAMERAS,
};

/// Most objects in one scene (the slots of the cube tasks).
pub const MAX_OBJECTS: usize = BoxColor::ALL.len();
/// Spawn and goal region for object centres: x (m).
pub const MIX_REGION_X: [f64; 2] = [0.36, 0.62];
/// Spawn and goal region for object centres: y (m).
pub const MIX_REGION_Y: [f64; 2] = [-0.3, 0.3];
/// Free space kept between two objects' footprints (m): room for a finger.
pub const MIX_CLEARANCE: f64 = 0.04;
/// Horizontal distance from the mark within which the target counts as placed (m).
pub const GOAL_TOLERANCE: f64 = 0.03;
/// How far above its resting height a placed object may be and still count as on the table (m).
pub const GOAL_MAX_LIFT: f64 = 0.015;
/// Radius of the goal mark on the table (m).
pub const MARK_RADIUS: f64 = 0.032;
/// Largest random shift of a peripheral camera's position along each axis (m).
pub const CAMERA_POS_JITTER: f64 = 0.03;
/// Largest random turn of a peripheral camera's viewing direction, in yaw and in pitch (deg).
pub const CAMERA_ANGLE_JITTER_DEG: f64 = 2.0;

/// One object of a mixed scene: what it is and what it looks like.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MixObject {
    /// Shape and size.
    pub geometry: ObjectGeometry,
    /// Surface colour, RGBA in 0..1.
    pub rgba: [f32; 4],
    /// The colour's English name, as the instruction says it.
    pub color_name: String,
    /// Mass (kg).
    pub mass: f64,
}

/// Lights of a mixed scene (MuJoCo's headlight and one directional "sun").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Lighting {
    /// Headlight ambient colour.
    pub ambient: [f32; 3],
    /// Headlight diffuse colour.
    pub headlight: [f32; 3],
    /// Sun direction (world, pointing down).
    pub sun_dir: [f64; 3],
    /// Sun diffuse colour.
    pub sun: [f32; 3],
}

impl Lighting {
    /// The evaluation tasks' lights.
    pub const DEFAULT: Lighting = Lighting {
        ambient: [0.35; 3],
        headlight: [0.45; 3],
        sun_dir: [0.05, -0.1, -1.0],
        sun: [0.55; 3],
    };
}

/// A peripheral camera's pose: position and the point it looks at (m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraPose {
    /// Position (m).
    pub pos: [f64; 3],
    /// Point the optical axis passes through (m).
    pub look_at: [f64; 3],
}

/// Everything a `pretrain_mix` episode varies beyond object positions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MixScene {
    /// The objects, slot k first (see the module docs).
    pub objects: Vec<MixObject>,
    /// The lights.
    pub lighting: Lighting,
    /// Poses of the front, left and right cameras, jittered.
    pub cameras: [CameraPose; 3],
    /// Table colour, RGB in 0..1.
    pub table_rgb: [f32; 3],
    /// Whether the container stands on the table (as an obstacle only).
    pub container: bool,
    /// Centre of the goal mark on the table (x, y).
    pub goal: [f64; 2],
    /// Colour of the goal mark, RGBA in 0..1.
    pub mark_rgba: [f32; 4],
    /// The instruction, in words.
    pub text: String,
}

impl MixScene {
    /// The peripheral cameras as placed in the scene.
    pub fn camera_placements(&self) -> [CameraPlacement; 3] {
        std::array::from_fn(|i| CameraPlacement {
            pos: self.cameras[i].pos,
            look_at: self.cameras[i].look_at,
            ..PERIPHERAL_CAMERAS[i]
        })
    }

    /// Is object `slot`, with centre `p`, placed on the mark: within [`GOAL_TOLERANCE`] of it
    /// horizontally and resting on the table?
    pub fn at_goal(&self, slot: usize, p: [f64; 3]) -> bool {
        let rest = self.objects[slot].geometry.resting_z();
        let dxy = (p[0] - self.goal[0]).hypot(p[1] - self.goal[1]);
        dxy < GOAL_TOLERANCE && p[2] < rest + GOAL_MAX_LIFT
    }
}

/// Hue, saturation, value (each 0..1) to RGB.
fn hsv_to_rgb(h: f64, s: f64, v: f64) -> [f32; 3] {
    let h6 = (h.rem_euclid(1.0)) * 6.0;
    let c = v * s;
    let x = c * (1.0 - (h6 % 2.0 - 1.0).abs());
    let (r, g, b) = match h6 as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [(r + m) as f32, (g + m) as f32, (b + m) as f32]
}

/// The English name a person would give a colour of hue `h`, saturation `s`, value `v`.
pub fn color_name(h: f64, s: f64, v: f64) -> &'static str {
    if s < 0.18 {
        return match v {
            v if v > 0.78 => "white",
            v if v < 0.3 => "black",
            _ => "grey",
        };
    }
    let deg = h.rem_euclid(1.0) * 360.0;
    match deg {
        d if !(15.0..345.0).contains(&d) => "red",
        d if d < 42.0 => {
            if v < 0.6 {
                "brown"
            } else {
                "orange"
            }
        }
        d if d < 68.0 => "yellow",
        d if d < 160.0 => "green",
        d if d < 195.0 => "cyan",
        d if d < 255.0 => "blue",
        d if d < 290.0 => "purple",
        _ => "pink",
    }
}

/// A random surface colour with its name: mostly saturated hues, sometimes white, grey or
/// black, never close to the table's own colour.
fn sample_color(rng: &mut impl Rng, table: [f32; 3]) -> ([f32; 4], &'static str) {
    loop {
        let (h, s, v) = if rng.gen_bool(0.15) {
            (0.0, rng.gen_range(0.0..0.1), rng.gen_range(0.12..0.95))
        } else {
            (rng.gen_range(0.0..1.0), rng.gen_range(0.45..1.0), rng.gen_range(0.4..1.0))
        };
        let rgb = hsv_to_rgb(h, s, v);
        let d: f32 = rgb.iter().zip(table).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
        if d > 0.2 {
            return ([rgb[0], rgb[1], rgb[2], 1.0], color_name(h, s, v));
        }
    }
}

/// A random object geometry: grasp widths 3.5–5.5 cm, heights 3.5–6 cm.
fn sample_geometry(rng: &mut impl Rng) -> ObjectGeometry {
    let shape = *ObjectShape::ALL.choose(rng).expect("four shapes");
    let half_extents: [f64; 3] = match shape {
        ObjectShape::Box => [
            rng.gen_range(0.0175..0.0275),
            rng.gen_range(0.0175..0.0275),
            rng.gen_range(0.0175..0.03),
        ],
        ObjectShape::Cylinder => {
            let r = rng.gen_range(0.0175..0.0275);
            [r, r, rng.gen_range(0.0175..0.03)]
        }
        ObjectShape::Capsule => {
            let r = rng.gen_range(0.0175..0.025);
            [r + rng.gen_range(0.01..0.022), r, r]
        }
        ObjectShape::Ellipsoid => {
            let b: f64 = rng.gen_range(0.0175..0.025);
            [b + rng.gen_range(0.006..0.012), b, rng.gen_range(0.0175..=b.min(0.022))]
        }
    };
    // Tenths of a millimetre are plenty, and keep the MJCF short.
    ObjectGeometry { shape, half_extents: half_extents.map(|v| (v * 1e4).round() / 1e4) }
}

/// Does a footprint of radius `r` at (x, y) stay clear of the container (when present)?
fn clear_of_container(x: f64, y: f64, r: f64) -> bool {
    let [cx, cy] = CONTAINER_CENTER;
    let [sx, sy] = CONTAINER_SIZE;
    let gap = r + MIX_CLEARANCE * 0.5;
    (x - cx).abs() > sx / 2.0 + gap || (y - cy).abs() > sy / 2.0 + gap
}

/// A uniformly random point of the mix region.
fn sample_point(rng: &mut impl Rng) -> (f64, f64) {
    (
        rng.gen_range(MIX_REGION_X[0]..MIX_REGION_X[1]),
        rng.gen_range(MIX_REGION_Y[0]..MIX_REGION_Y[1]),
    )
}

/// Centres (x, y) for objects of footprint `radii`, each pair at least the sum of their
/// radii plus [`MIX_CLEARANCE`] apart, by rejection; `None` when it does not fit.
fn place_objects(rng: &mut impl Rng, radii: &[f64], container: bool) -> Option<Vec<(f64, f64)>> {
    let mut placed: Vec<(f64, f64)> = Vec::with_capacity(radii.len());
    for &r in radii {
        let spot = (0..300).map(|_| sample_point(rng)).find(|&(x, y)| {
            (!container || clear_of_container(x, y, r))
                && placed
                    .iter()
                    .zip(radii)
                    .all(|(&(px, py), &pr)| (x - px).hypot(y - py) >= r + pr + MIX_CLEARANCE)
        })?;
        placed.push(spot);
    }
    Some(placed)
}

/// A peripheral camera moved by up to [`CAMERA_POS_JITTER`] and turned by up to
/// [`CAMERA_ANGLE_JITTER_DEG`] in yaw and pitch.
fn jitter_camera(rng: &mut impl Rng, cam: &CameraPlacement) -> CameraPose {
    let j = CAMERA_POS_JITTER;
    let pos = [0, 1, 2].map(|i| cam.pos[i] + rng.gen_range(-j..j));
    let d = [0, 1, 2].map(|i| cam.look_at[i] - pos[i]);
    let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let a = CAMERA_ANGLE_JITTER_DEG.to_radians();
    let yaw = d[1].atan2(d[0]) + rng.gen_range(-a..a);
    let pitch = (d[2] / dist).asin() + rng.gen_range(-a..a);
    let look_at = [
        pos[0] + dist * pitch.cos() * yaw.cos(),
        pos[1] + dist * pitch.cos() * yaw.sin(),
        pos[2] + dist * pitch.sin(),
    ];
    CameraPose { pos, look_at }
}

fn sample_lighting(rng: &mut impl Rng) -> Lighting {
    let base: f32 = rng.gen_range(0.3..0.85);
    // A slightly warm or cool sun.
    let tint: [f32; 3] = std::array::from_fn(|_| rng.gen_range(0.9..1.1));
    Lighting {
        ambient: [rng.gen_range(0.18..0.5); 3],
        headlight: [rng.gen_range(0.25..0.6); 3],
        sun_dir: [rng.gen_range(-0.6..0.6), rng.gen_range(-0.6..0.6), -1.0],
        sun: tint.map(|t| (base * t).min(1.0)),
    }
}

/// Words of the instruction: one of several phrasings.
fn instruction_text(rng: &mut impl Rng, color: &str, shape: ObjectShape) -> String {
    let what = format!("{color} {}", shape.name());
    match rng.gen_range(0..4) {
        0 => format!("put the {what} on the marked spot"),
        1 => format!("move the {what} to the mark on the table"),
        2 => format!("place the {what} on the marker"),
        _ => format!("pick up the {what} and set it down on the mark"),
    }
}

/// A free spot for the target's mark: clear of the other objects (with room for the target),
/// of the container, and away from where the target starts so that it has to be carried.
fn sample_goal(
    rng: &mut impl Rng,
    centres: &[(f64, f64)],
    radii: &[f64],
    target: usize,
    container: bool,
) -> Option<[f64; 2]> {
    let rt = radii[target];
    (0..300).map(|_| sample_point(rng)).find_map(|(x, y)| {
        let free = centres.iter().zip(radii).enumerate().all(|(k, (&(cx, cy), &r))| {
            let d = (x - cx).hypot(y - cy);
            if k == target {
                d > 0.12
            } else {
                d >= rt + r + MIX_CLEARANCE
            }
        });
        (free && (!container || clear_of_container(x, y, rt.max(MARK_RADIUS)))).then_some([x, y])
    })
}

/// A sampled `pretrain_mix` episode; [`crate::task::sample_layout`] makes it an episode layout.
#[derive(Debug, Clone, PartialEq)]
pub struct MixSample {
    /// Objects as (slot colour, [x, y, yaw]), slot k first.
    pub cubes: Vec<(BoxColor, [f64; 3])>,
    /// The slot of the object to put on the mark.
    pub target: BoxColor,
    /// The objects' looks, lights, cameras and the goal mark.
    pub scene: MixScene,
}

/// Samples a `pretrain_mix` episode: objects, their poses (x, y, yaw), the target, the goal
/// mark and the looks of the scene, all from `rng`.
pub fn sample_mix(rng: &mut impl Rng) -> MixSample {
    let brightness: f32 = rng.gen_range(0.75..1.2);
    let table_rgb =
        [0.62f32, 0.48, 0.34].map(|c| (c * brightness * rng.gen_range(0.9..1.1)).min(1.0));
    let lighting = sample_lighting(rng);
    let cameras = std::array::from_fn(|i| jitter_camera(rng, &PERIPHERAL_CAMERAS[i]));
    let container = rng.gen_bool(0.5);
    let (objects, centres, target, goal) = loop {
        let n = rng.gen_range(2..=MAX_OBJECTS);
        let mut objects: Vec<MixObject> = Vec::with_capacity(n);
        while objects.len() < n {
            let geometry = sample_geometry(rng);
            let (rgba, name) = sample_color(rng, table_rgb);
            // Every object must be nameable: no two share both colour name and shape.
            if objects.iter().any(|o| o.color_name == name && o.geometry.shape == geometry.shape) {
                continue;
            }
            objects.push(MixObject {
                geometry,
                rgba,
                color_name: name.to_string(),
                mass: rng.gen_range(0.03..0.08),
            });
        }
        let radii: Vec<f64> = objects.iter().map(|o| o.geometry.footprint_radius()).collect();
        let Some(centres) = place_objects(rng, &radii, container) else { continue };
        let target = rng.gen_range(0..n);
        if let Some(goal) = sample_goal(rng, &centres, &radii, target, container) {
            break (objects, centres, target, goal);
        }
    };
    let cubes = centres
        .iter()
        .enumerate()
        .map(|(k, &(x, y))| (BoxColor::ALL[k], [x, y, rng.gen_range(-PI..PI)]))
        .collect();
    let mark = sample_color(rng, table_rgb).0;
    let t = &objects[target];
    let text = instruction_text(rng, &t.color_name, t.geometry.shape);
    let scene = MixScene {
        objects,
        lighting,
        cameras,
        table_rgb,
        container,
        goal,
        mark_rgba: [mark[0], mark[1], mark[2], 1.0],
        text,
    };
    MixSample { cubes, target: BoxColor::ALL[target], scene }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn colour_names_follow_hue_and_lightness() {
        assert_eq!(color_name(0.0, 0.9, 0.9), "red");
        assert_eq!(color_name(0.97, 0.9, 0.9), "red");
        assert_eq!(color_name(0.33, 0.9, 0.9), "green");
        assert_eq!(color_name(0.62, 0.9, 0.9), "blue");
        assert_eq!(color_name(0.08, 0.9, 0.45), "brown");
        assert_eq!(color_name(0.5, 0.05, 0.9), "white");
        assert_eq!(color_name(0.5, 0.05, 0.1), "black");
        let [r, g, b] = hsv_to_rgb(0.0, 1.0, 1.0);
        assert_eq!((r, g, b), (1.0, 0.0, 0.0));
    }

    #[test]
    fn layouts_keep_objects_apart_and_the_goal_free() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..300 {
            let l = sample_mix(&mut rng);
            let mix = &l.scene;
            assert!((2..=MAX_OBJECTS).contains(&l.cubes.len()));
            assert_eq!(mix.objects.len(), l.cubes.len());
            let target = BoxColor::ALL.iter().position(|c| *c == l.target).unwrap();
            assert!(target < l.cubes.len());
            for (i, (_, p)) in l.cubes.iter().enumerate() {
                let ri = mix.objects[i].geometry.footprint_radius();
                assert!(
                    p[0] >= MIX_REGION_X[0]
                        && p[0] < MIX_REGION_X[1]
                        && p[1] >= MIX_REGION_Y[0]
                        && p[1] < MIX_REGION_Y[1]
                );
                if mix.container {
                    assert!(clear_of_container(p[0], p[1], ri));
                }
                for (j, (_, q)) in l.cubes[..i].iter().enumerate() {
                    let rj = mix.objects[j].geometry.footprint_radius();
                    assert!(
                        (p[0] - q[0]).hypot(p[1] - q[1]) >= ri + rj + MIX_CLEARANCE,
                        "objects {i} and {j} overlap"
                    );
                }
                if i != target {
                    let rt = mix.objects[target].geometry.footprint_radius();
                    assert!(
                        (p[0] - mix.goal[0]).hypot(p[1] - mix.goal[1]) >= ri + rt + MIX_CLEARANCE,
                        "goal on object {i}"
                    );
                }
            }
            for o in &mix.objects {
                let widths: Vec<f64> = o.geometry.grasp_options().iter().map(|g| g.width).collect();
                assert!(
                    widths.iter().all(|w| (0.035..=0.055).contains(w)),
                    "{:?} widths {widths:?}",
                    o.geometry
                );
            }
        }
    }
}
