//! The tabletop scene as MJCF, generated from the numbers in [`crate::scene`] (docs/architecture.md, *Simulator facts*):
//! table, container, objects, the Panda-like arm (from [`crate::robot`]) and the four cameras.
//!
//! The XML is generated rather than stored so that the arm's body tree follows the DH table
//! exactly and the number of cubes follows the task.

use std::fmt::Write as _;

use crate::mix::{Lighting, MixScene, MARK_RADIUS};
use crate::object::ObjectGeometry;
use crate::robot::{dh_body_pose, FLANGE_D, GRIPPER_MAX_WIDTH, JOINT_LIMITS, PANDA_DH, TCP_OFFSET};
use crate::scene::{
    look_at_xyaxes, BoxColor, CONTAINER_CENTER, CONTAINER_SIZE, CONTAINER_WALL_HEIGHT,
    CONTAINER_WALL_THICKNESS, PERIPHERAL_CAMERAS, TABLE_CENTER_X, TABLE_TOP_Z,
};
use crate::task::EpisodeLayout;

/// Physics time step (s), the model's `<option timestep>`; [`crate::env::SUBSTEPS`] of them
/// make one control step.
pub const PHYSICS_TIMESTEP: f64 = 1.0 / 600.0;

/// What the generated scene contains.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSpec {
    /// The object slots in the scene, one per colour listed (cubes of that colour unless
    /// `mix` says otherwise).
    pub cubes: Vec<BoxColor>,
    /// Size of MuJoCo's offscreen buffer (width, height): must be at least the render size.
    pub offscreen: (usize, usize),
    /// For `pretrain_mix`: the objects' shapes and colours, lights, cameras, table colour,
    /// container and goal mark. `None` is the evaluation tasks' fixed scene.
    pub mix: Option<MixScene>,
}

impl SceneSpec {
    /// The scene an episode layout needs: its object slots, and its looks for `pretrain_mix`.
    pub fn for_layout(layout: &EpisodeLayout, offscreen: (usize, usize)) -> Self {
        Self {
            cubes: layout.cubes.iter().map(|(c, _)| *c).collect(),
            offscreen,
            mix: layout.mix.clone(),
        }
    }
}

fn v3(v: [f64; 3]) -> String {
    format!("{:.6} {:.6} {:.6}", v[0], v[1], v[2])
}

/// The numbers of the scene's looks, as MJCF attribute strings.
struct Looks {
    ambient: String,
    headlight: String,
    wood: String,
    wood_mark: String,
    sun_dir: String,
    sun: String,
}

/// Space-separated colour channels (shortest exact form, as MJCF literals are written).
fn rgb_str(c: &[f32]) -> String {
    c.iter().map(|v| format!("{v}")).collect::<Vec<_>>().join(" ")
}

impl Looks {
    fn new(mix: Option<&MixScene>) -> Self {
        let l = mix.map_or(Lighting::DEFAULT, |m| m.lighting);
        let wood = mix.map_or([0.62, 0.48, 0.34], |m| m.table_rgb);
        // The grain marks are the wood colour, a little darker.
        let mark = match mix {
            None => [0.55, 0.42, 0.3],
            Some(_) => wood.map(|c| (c * 0.88 * 100.0).round() / 100.0),
        };
        let round3 = |c: [f32; 3]| c.map(|v| (v * 1000.0).round() / 1000.0);
        Looks {
            ambient: rgb_str(&round3(l.ambient)),
            headlight: rgb_str(&round3(l.headlight)),
            wood: rgb_str(&round3(wood)),
            wood_mark: rgb_str(&mark),
            sun_dir: l
                .sun_dir
                .iter()
                .map(|v| format!("{}", (v * 1000.0).round() / 1000.0))
                .collect::<Vec<_>>()
                .join(" "),
            sun: rgb_str(&round3(l.sun)),
        }
    }
}

/// Generates the complete MJCF for `spec`.
pub fn scene_xml(spec: &SceneSpec) -> String {
    let (offw, offh) = spec.offscreen;
    let looks = Looks::new(spec.mix.as_ref());
    let mut xml = String::with_capacity(16 * 1024);
    let _ = write!(
        xml,
        r#"<mujoco model="vip_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{offw}" offheight="{offh}"/>
    <quality shadowsize="512" offsamples="0"/>
    <headlight ambient="{ambient}" diffuse="{headlight}" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.32 0.34 0.38" rgb2="0.26 0.28 0.31" width="256" height="256"/>
    <material name="floor" texture="floor_tex" texrepeat="6 6"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.78 0.8 0.84" rgb2="0.45 0.47 0.52" width="64" height="64"/>
    <texture name="wood_tex" type="2d" builtin="flat" rgb1="{wood}" width="64" height="64" random="0.08" mark="random" markrgb="{wood_mark}"/>
    <material name="table" texture="wood_tex" texrepeat="4 4" specular="0.1"/>
    <material name="arm" rgba="0.93 0.93 0.95 1" specular="0.3" shininess="0.4"/>
    <material name="joint" rgba="0.25 0.25 0.28 1"/>
    <material name="container" rgba="0.55 0.58 0.62 1"/>
    <material name="pad" rgba="0.15 0.15 0.15 1"/>
  </asset>
  <default>
    <default class="link">
      <geom type="capsule" material="arm" contype="2" conaffinity="0" group="1"/>
      <joint type="hinge" axis="0 0 1" damping="5" armature="0.1"/>
    </default>
    <default class="finger">
      <joint type="slide" range="0 {half_open}" damping="2" armature="0.01"/>
    </default>
  </default>
  <worldbody>
    <light name="sun" pos="0.4 0.3 2.2" dir="{sun_dir}" directional="true" diffuse="{sun}" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor" contype="1" conaffinity="3"/>
    <geom name="table" type="box" pos="{tx} 0 {tz}" size="0.6 0.6 0.02" material="table" contype="1" conaffinity="3"/>
"#,
        timestep = PHYSICS_TIMESTEP,
        half_open = GRIPPER_MAX_WIDTH / 2.0,
        tx = TABLE_CENTER_X - 0.1,
        tz = TABLE_TOP_Z - 0.02,
        ambient = looks.ambient,
        headlight = looks.headlight,
        wood = looks.wood,
        wood_mark = looks.wood_mark,
        sun_dir = looks.sun_dir,
        sun = looks.sun,
    );
    if spec.mix.as_ref().is_none_or(|m| m.container) {
        write_container(&mut xml);
    }
    if let Some(mix) = &spec.mix {
        let _ = writeln!(
            xml,
            r#"    <geom name="goal_mark" type="cylinder" pos="{:.5} {:.5} {:.5}" size="{MARK_RADIUS} 0.0008" rgba="{}" contype="0" conaffinity="0"/>"#,
            mix.goal[0],
            mix.goal[1],
            TABLE_TOP_Z + 0.0008,
            rgb_str(&mix.mark_rgba[..3]) + " 1",
        );
    }
    let cameras = spec.mix.as_ref().map_or(PERIPHERAL_CAMERAS, MixScene::camera_placements);
    for cam in cameras {
        let ax = look_at_xyaxes(cam.pos, cam.look_at);
        let _ = writeln!(
            xml,
            r#"    <camera name="{}" pos="{}" xyaxes="{:.6} {:.6} {:.6} {:.6} {:.6} {:.6}" fovy="{}"/>"#,
            cam.name,
            v3(cam.pos),
            ax[0],
            ax[1],
            ax[2],
            ax[3],
            ax[4],
            ax[5],
            cam.fovy
        );
    }
    for (k, color) in spec.cubes.iter().enumerate() {
        match spec.mix.as_ref().and_then(|m| m.objects.get(k)) {
            Some(o) => write_object(&mut xml, &color.body_name(), &o.geometry, &o.rgba, o.mass),
            None => write_object(
                &mut xml,
                &color.body_name(),
                &ObjectGeometry::CUBE,
                &color.rgba(),
                0.05,
            ),
        }
    }
    write_arm(&mut xml);
    xml.push_str("  </worldbody>\n");
    write_actuators(&mut xml);
    xml.push_str("</mujoco>\n");
    xml
}

/// A free-floating object: body `name` with one geom, resting on the table until placed.
fn write_object(
    xml: &mut String,
    name: &str,
    geometry: &ObjectGeometry,
    rgba: &[f32; 4],
    mass: f64,
) {
    let quat = geometry.mjcf_quat().map(|q| format!(r#" quat="{q}""#)).unwrap_or_default();
    let _ = writeln!(
        xml,
        r#"    <body name="{name}" pos="0 0 {z}">
      <freejoint name="{name}_joint"/>
      <geom name="{name}_geom" type="{kind}" size="{size}"{quat} rgba="{r} {g} {b} 1" mass="{mass}" friction="1.0 0.02 0.001" condim="4" contype="1" conaffinity="1"/>
    </body>"#,
        z = geometry.resting_z(),
        kind = geometry.shape.mjcf_type(),
        size = geometry.mjcf_size(),
        r = rgba[0],
        g = rgba[1],
        b = rgba[2],
    );
}

fn write_container(xml: &mut String) {
    let [cx, cy] = CONTAINER_CENTER;
    let [sx, sy] = CONTAINER_SIZE;
    let t = CONTAINER_WALL_THICKNESS;
    let wh = CONTAINER_WALL_HEIGHT;
    let z0 = TABLE_TOP_Z;
    let _ = writeln!(xml, r#"    <body name="container" pos="{cx} {cy} {z0}">"#);
    let walls = [
        ("base", [0.0, 0.0, t / 2.0], [sx / 2.0, sy / 2.0, t / 2.0]),
        ("wall_xn", [-sx / 2.0 + t / 2.0, 0.0, wh / 2.0], [t / 2.0, sy / 2.0, wh / 2.0]),
        ("wall_xp", [sx / 2.0 - t / 2.0, 0.0, wh / 2.0], [t / 2.0, sy / 2.0, wh / 2.0]),
        ("wall_yn", [0.0, -sy / 2.0 + t / 2.0, wh / 2.0], [sx / 2.0, t / 2.0, wh / 2.0]),
        ("wall_yp", [0.0, sy / 2.0 - t / 2.0, wh / 2.0], [sx / 2.0, t / 2.0, wh / 2.0]),
    ];
    for (name, pos, size) in walls {
        let _ = writeln!(
            xml,
            r#"      <geom name="container_{name}" type="box" pos="{}" size="{}" material="container" contype="1" conaffinity="3"/>"#,
            v3(pos),
            v3(size)
        );
    }
    xml.push_str("    </body>\n");
}

/// The arm: base, seven links from the DH table, the hand with two fingers, the TCP site
/// and the hand camera. Geoms are capsules along each link's offset.
fn write_arm(xml: &mut String) {
    let mut indent = String::from("    ");
    let _ = writeln!(xml, r#"{indent}<body name="link0" pos="0 0 {TABLE_TOP_Z}">"#);
    let _ = writeln!(
        xml,
        r#"{indent}  <geom class="link" type="cylinder" size="0.07 0.03" pos="0 0 0.03"/>"#
    );
    for (i, row) in PANDA_DH.iter().enumerate() {
        let (pos, quat) = dh_body_pose(row);
        // Capsule in the parent frame from its origin to this joint, drawn in the parent.
        if pos.iter().any(|v| v.abs() > 1e-9) {
            let _ = writeln!(
                xml,
                r#"{indent}  <geom class="link" fromto="0 0 0 {}" size="0.055"/>"#,
                v3(pos)
            );
        }
        indent.push_str("  ");
        let (lo, hi) = JOINT_LIMITS[i];
        let _ = writeln!(
            xml,
            r#"{indent}<body name="link{n}" pos="{}" quat="{:.9} {:.9} {:.9} {:.9}" gravcomp="1">
{indent}  <inertial pos="0 0 0" mass="{mass}" diaginertia="0.01 0.01 0.01"/>
{indent}  <joint name="joint{n}" class="link" range="{lo} {hi}"/>
{indent}  <geom class="link" type="cylinder" size="0.06 0.055" material="joint"/>"#,
            v3(pos),
            quat[0],
            quat[1],
            quat[2],
            quat[3],
            n = i + 1,
            mass = [3.0, 3.0, 2.5, 2.5, 2.0, 1.5, 0.7][i],
        );
    }
    // Flange and hand, rotated -45 degrees about z as on the Panda.
    let _ = writeln!(
        xml,
        r#"{indent}  <geom class="link" fromto="0 0 0 0 0 {FLANGE_D}" size="0.045"/>"#
    );
    let half = -std::f64::consts::FRAC_PI_8;
    let _ = writeln!(
        xml,
        r#"{indent}  <body name="hand" pos="0 0 {FLANGE_D}" quat="{:.9} 0 0 {:.9}" gravcomp="1">
{indent}    <inertial pos="0 0 0.04" mass="0.7" diaginertia="0.003 0.003 0.002"/>
{indent}    <geom class="link" type="box" size="0.025 0.1 0.03" pos="0 0 0.03"/>
{indent}    <site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.005" rgba="1 0 0 0" group="4"/>
{indent}    <camera name="hand" pos="0.065 0 0.035" xyaxes="0 1 0 0.94 0 0.342" fovy="75"/>"#,
        half.cos(),
        half.sin(),
    );
    // The two fingers, mirrored in y.
    for (side, y) in [("left", ""), ("right", "-")] {
        let _ = writeln!(
            xml,
            r#"{indent}    <body name="{side}_finger" pos="0 0 0.0584" gravcomp="1">
{indent}      <inertial pos="0 {y}0.01 0.03" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
{indent}      <joint name="finger_{side}" class="finger" axis="0 {y}1 0"/>
{indent}      <geom type="box" pos="0 {y}0.016 0.022" size="0.01 0.006 0.022" material="arm" contype="1" conaffinity="1" group="1"/>
{indent}      <geom name="pad_{side}" type="box" pos="0 {y}0.005 0.045" size="0.01 0.005 0.012" material="pad" friction="1.6 0.02 0.001" condim="4" contype="1" conaffinity="1" solref="0.01 1" solimp="0.95 0.99 0.001"/>
{indent}    </body>"#
        );
    }
    let _ = writeln!(xml, "{indent}  </body>");
    for _ in 0..=PANDA_DH.len() {
        let _ = writeln!(xml, "{indent}</body>");
        indent.truncate(indent.len().saturating_sub(2));
    }
}

/// Position actuators on the seven joints (gravity is compensated per body) and on each
/// finger; both fingers get the same target, half the commanded opening.
fn write_actuators(xml: &mut String) {
    xml.push_str("  <actuator>\n");
    let gains = [2500.0, 2500.0, 2000.0, 2000.0, 1200.0, 1000.0, 600.0];
    for (i, kp) in gains.iter().enumerate() {
        let (lo, hi) = JOINT_LIMITS[i];
        let _ = writeln!(
            xml,
            r#"    <position name="act_joint{n}" joint="joint{n}" kp="{kp}" dampratio="1" ctrlrange="{lo} {hi}" forcerange="-150 150"/>"#,
            n = i + 1
        );
    }
    let _ = writeln!(
        xml,
        r#"    <position name="act_finger_left" joint="finger_left" kp="800" kv="20" ctrlrange="0 {h}" forcerange="-30 30"/>
    <position name="act_finger_right" joint="finger_right" kp="800" kv="20" ctrlrange="0 {h}" forcerange="-30 30"/>"#,
        h = GRIPPER_MAX_WIDTH / 2.0
    );
    xml.push_str("  </actuator>\n");
}
