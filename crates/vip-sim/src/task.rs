//! The three tasks as data: what is spawned, what the instruction says, and the success and
//! staged-reward predicates of docs/architecture.md, *Simulator facts*, plus the `pretrain_mix` scenario (sampled in
//! [`crate::mix`]). Everything here is a plain function of object positions, so it is
//! tested without MuJoCo.

use std::fmt;
use std::str::FromStr;

use rand::seq::SliceRandom;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::mix::{sample_mix, MixSample, MixScene, MAX_OBJECTS};
use crate::object::ObjectGeometry;
use crate::scene::{BoxColor, CUBE_SIZE, TABLE_CENTER_X, TABLE_TOP_Z};
use crate::SimError;

/// Which task an episode runs: one of the three evaluation tasks, or the pre-training mix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum TaskKind {
    /// One red cube into the container.
    MoveBox,
    /// Five cubes; the instructed one into the container.
    TransportBox,
    /// Five cubes; box A into the container, then box B on top of A.
    StackBoxes,
    /// Pre-training only: 2–5 objects of random shapes, sizes and colours under random
    /// light and camera poses; the named one goes onto a marked spot of the table.
    PretrainMix,
}

impl TaskKind {
    /// The three evaluation tasks, in the paper's order.
    pub const ALL: [TaskKind; 3] =
        [TaskKind::MoveBox, TaskKind::TransportBox, TaskKind::StackBoxes];
    /// Every task, the evaluation tasks first: what the command line accepts.
    pub const WITH_PRETRAIN: [TaskKind; 4] =
        [TaskKind::MoveBox, TaskKind::TransportBox, TaskKind::StackBoxes, TaskKind::PretrainMix];

    /// The snake_case name used on the command line and in datasets.
    pub fn name(self) -> &'static str {
        match self {
            TaskKind::MoveBox => "move_box",
            TaskKind::TransportBox => "transport_box",
            TaskKind::StackBoxes => "stack_boxes",
            TaskKind::PretrainMix => "pretrain_mix",
        }
    }

    /// Number of objects spawned (for `pretrain_mix`, the most: each episode draws 2–5).
    pub fn num_cubes(self) -> usize {
        match self {
            TaskKind::MoveBox => 1,
            TaskKind::TransportBox | TaskKind::StackBoxes => 5,
            TaskKind::PretrainMix => MAX_OBJECTS,
        }
    }

    /// Episode time limit in control steps (30 Hz).
    pub fn max_steps(self) -> usize {
        match self {
            TaskKind::MoveBox | TaskKind::TransportBox | TaskKind::PretrainMix => 400,
            TaskKind::StackBoxes => 700,
        }
    }

    /// Highest staged reward; reaching it is success.
    pub fn max_reward(self) -> u32 {
        match self {
            TaskKind::MoveBox | TaskKind::TransportBox | TaskKind::PretrainMix => 1,
            TaskKind::StackBoxes => 3,
        }
    }
}

impl fmt::Display for TaskKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TaskKind {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        <Self as clap::ValueEnum>::from_str(s, false)
            .map_err(|_| SimError::UnknownTask(s.to_string()))
    }
}

/// What the robot is asked to do: the target cube(s) by colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Instruction {
    /// The cube to put into the container (box A when stacking).
    pub target: BoxColor,
    /// When stacking: the cube to put on top of `target`.
    pub on_top: Option<BoxColor>,
}

impl Instruction {
    /// The natural-language task string (the LeRobot `task`).
    pub fn text(&self) -> String {
        match self.on_top {
            None => format!("put the {} box in the container", self.target.name()),
            Some(b) => format!(
                "put the {} box in the container, then stack the {} box on it",
                self.target.name(),
                b.name()
            ),
        }
    }

    /// The cube to handle at a stage (0-based): stage 0 is `target`, stage 1 `on_top`.
    pub fn object_at_stage(&self, stage: usize) -> BoxColor {
        match (stage, self.on_top) {
            (0, _) | (_, None) => self.target,
            (_, Some(b)) => b,
        }
    }
}

/// Region, in x and y, that counts as "in the container" (open intervals).
pub const CONTAINER_REGION: ([f64; 2], [f64; 2]) = ([0.39, 0.61], [-0.26, -0.14]);
/// Horizontal distance below which B counts as stacked on A (m).
pub const STACK_XY_TOLERANCE: f64 = 0.032;
/// Height by which B must exceed A to count as stacked (m).
pub const STACK_MIN_DZ: f64 = 0.022;

/// Spawn region for cube centres: x in 0.5 + U(-0.15, 0.05), y in U(0.05, 0.3).
pub const SPAWN_X: [f64; 2] = [TABLE_CENTER_X - 0.15, TABLE_CENTER_X + 0.05];
/// See [`SPAWN_X`].
pub const SPAWN_Y: [f64; 2] = [0.05, 0.3];
/// Minimum distance between spawned cube centres (m).
pub const SPAWN_MIN_DIST: f64 = 0.082;

/// Is a cube centre inside the container region?
pub fn in_container(p: [f64; 3]) -> bool {
    let ([x0, x1], [y0, y1]) = CONTAINER_REGION;
    p[0] > x0 && p[0] < x1 && p[1] > y0 && p[1] < y1
}

/// Is cube `b` stacked on cube `a` (both in the container)?
pub fn stacked(a: [f64; 3], b: [f64; 3]) -> bool {
    let dxy = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
    in_container(a) && in_container(b) && dxy < STACK_XY_TOLERANCE && b[2] - a[2] > STACK_MIN_DZ
}

/// Staged reward of an evaluation task's state: `pos(color)` gives a cube's centre.
/// move/transport: 1 when the target is in the container. Stacking: +1 A in, +1 B in, +1 B on A.
/// `pretrain_mix` needs its goal mark: use [`EpisodeLayout::reward`].
pub fn staged_reward(
    task: TaskKind,
    instruction: &Instruction,
    pos: impl Fn(BoxColor) -> [f64; 3],
) -> u32 {
    let a = pos(instruction.target);
    match (task, instruction.on_top) {
        (TaskKind::StackBoxes, Some(b_color)) => {
            let b = pos(b_color);
            u32::from(in_container(a)) + u32::from(in_container(b)) + u32::from(stacked(a, b))
        }
        _ => u32::from(in_container(a)),
    }
}

/// A freshly sampled episode: cube colours, their (x, y, yaw) and the instruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLayout {
    /// The task.
    pub task: TaskKind,
    /// Objects as (slot colour, [x, y, yaw]); for `pretrain_mix` the colour only names the
    /// slot (see [`crate::mix`]).
    pub cubes: Vec<(BoxColor, [f64; 3])>,
    /// The instruction: the target object.
    pub instruction: Instruction,
    /// For `pretrain_mix`: objects' looks, lights, cameras and the goal mark.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mix: Option<MixScene>,
}

impl EpisodeLayout {
    /// The natural-language task string (the LeRobot `task`).
    pub fn text(&self) -> String {
        match &self.mix {
            Some(mix) => mix.text.clone(),
            None => self.instruction.text(),
        }
    }

    /// Slot index of object `color` in this layout.
    pub fn slot(&self, color: BoxColor) -> Option<usize> {
        self.cubes.iter().position(|(c, _)| *c == color)
    }

    /// Shape and size of object `color` (the cube for the evaluation tasks).
    pub fn geometry(&self, color: BoxColor) -> ObjectGeometry {
        match (&self.mix, self.slot(color)) {
            (Some(mix), Some(k)) => mix.objects[k].geometry,
            _ => ObjectGeometry::CUBE,
        }
    }

    /// Is object `color`, centred at `p`, where stage 0 puts it: in the container for the
    /// evaluation tasks, on the mark for `pretrain_mix`?
    pub fn at_place_goal(&self, color: BoxColor, p: [f64; 3]) -> bool {
        match (&self.mix, self.slot(color)) {
            (Some(mix), Some(k)) => mix.at_goal(k, p),
            _ => in_container(p),
        }
    }

    /// Staged reward of a state, `pos(color)` giving object centres: [`staged_reward`] for
    /// the evaluation tasks, 1 for `pretrain_mix` when the target is on the mark.
    pub fn reward(&self, pos: impl Fn(BoxColor) -> [f64; 3]) -> u32 {
        match self.mix {
            Some(_) => {
                u32::from(self.at_place_goal(self.instruction.target, pos(self.instruction.target)))
            }
            None => staged_reward(self.task, &self.instruction, pos),
        }
    }
}

/// Samples cube positions by rejection (centres at least [`SPAWN_MIN_DIST`] apart), random
/// yaw, and the instruction; `pretrain_mix` is sampled by [`crate::mix::sample_mix`].
pub fn sample_layout(task: TaskKind, rng: &mut impl Rng) -> EpisodeLayout {
    if task == TaskKind::PretrainMix {
        let MixSample { cubes, target, scene } = sample_mix(rng);
        let instruction = Instruction { target, on_top: None };
        return EpisodeLayout { task, cubes, instruction, mix: Some(scene) };
    }
    let colors: Vec<BoxColor> = BoxColor::ALL[..task.num_cubes()].to_vec();
    let mut cubes: Vec<(BoxColor, [f64; 3])> = Vec::with_capacity(colors.len());
    'outer: loop {
        cubes.clear();
        for &c in &colors {
            let mut placed = false;
            for _ in 0..200 {
                let x = rng.gen_range(SPAWN_X[0]..SPAWN_X[1]);
                let y = rng.gen_range(SPAWN_Y[0]..SPAWN_Y[1]);
                let ok = cubes.iter().all(|(_, p)| {
                    ((p[0] - x).powi(2) + (p[1] - y).powi(2)).sqrt() >= SPAWN_MIN_DIST
                });
                if ok {
                    let yaw =
                        rng.gen_range(-std::f64::consts::FRAC_PI_4..std::f64::consts::FRAC_PI_4);
                    cubes.push((c, [x, y, yaw]));
                    placed = true;
                    break;
                }
            }
            if !placed {
                continue 'outer;
            }
        }
        break;
    }
    let instruction = match task {
        TaskKind::MoveBox => Instruction { target: BoxColor::Red, on_top: None },
        TaskKind::TransportBox => {
            Instruction { target: *colors.choose(rng).expect("five colours"), on_top: None }
        }
        TaskKind::StackBoxes => {
            let mut pick = colors.clone();
            pick.shuffle(rng);
            Instruction { target: pick[0], on_top: Some(pick[1]) }
        }
        TaskKind::PretrainMix => unreachable!("sampled by sample_mix above"),
    };
    EpisodeLayout { task, cubes, instruction, mix: None }
}

/// Resting height of a cube centre on the table.
pub fn resting_z() -> f64 {
    TABLE_TOP_Z + CUBE_SIZE / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    const Z: f64 = 0.45;

    #[test]
    fn container_bounds_are_exclusive() {
        assert!(in_container([0.5, -0.2, Z]));
        assert!(in_container([0.3901, -0.2, Z]));
        assert!(!in_container([0.3899, -0.2, Z]));
        assert!(in_container([0.6099, -0.2, Z]));
        assert!(!in_container([0.6101, -0.2, Z]));
        assert!(in_container([0.5, -0.1401, Z]));
        assert!(!in_container([0.5, -0.1399, Z]));
        assert!(in_container([0.5, -0.2599, Z]));
        assert!(!in_container([0.5, -0.2601, Z]));
        assert!(!in_container([0.5, 0.2, Z]), "spawn area is outside");
    }

    #[test]
    fn stacking_needs_alignment_height_and_container() {
        let a = [0.5, -0.2, 0.43];
        assert!(stacked(a, [0.5, -0.2, 0.475]));
        assert!(stacked(a, [0.5 + 0.031, -0.2, 0.475]), "just inside xy tolerance");
        assert!(!stacked(a, [0.5 + 0.033, -0.2, 0.475]), "just outside xy tolerance");
        assert!(stacked(a, [0.5, -0.2, 0.43 + 0.0221]), "just above dz");
        assert!(!stacked(a, [0.5, -0.2, 0.43 + 0.0219]), "just below dz");
        assert!(!stacked([0.5, 0.2, 0.43], [0.5, 0.2, 0.475]), "stacked outside the container");
    }

    #[test]
    fn staged_reward_counts_stages() {
        let ins = Instruction { target: BoxColor::Red, on_top: Some(BoxColor::Blue) };
        let on_table = [0.45, 0.2, 0.4225];
        let in_a = [0.5, -0.2, 0.4325];
        let on_a = [0.5, -0.2, 0.4775];
        let beside_a = [0.45, -0.2, 0.4325];
        let pos =
            |a: [f64; 3], b: [f64; 3]| move |c: BoxColor| if c == BoxColor::Red { a } else { b };
        let t = TaskKind::StackBoxes;
        assert_eq!(staged_reward(t, &ins, pos(on_table, on_table)), 0);
        assert_eq!(staged_reward(t, &ins, pos(in_a, on_table)), 1);
        assert_eq!(staged_reward(t, &ins, pos(in_a, beside_a)), 2);
        assert_eq!(staged_reward(t, &ins, pos(in_a, on_a)), 3);
        let move_ins = Instruction { target: BoxColor::Red, on_top: None };
        assert_eq!(staged_reward(TaskKind::MoveBox, &move_ins, pos(in_a, on_table)), 1);
        assert_eq!(staged_reward(TaskKind::MoveBox, &move_ins, pos(on_table, in_a)), 0);
    }

    #[test]
    fn layouts_respect_spawn_rules() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for task in TaskKind::ALL {
            for _ in 0..200 {
                let l = sample_layout(task, &mut rng);
                assert_eq!(l.cubes.len(), task.num_cubes());
                for (i, (_, p)) in l.cubes.iter().enumerate() {
                    assert!(p[0] >= SPAWN_X[0] && p[0] < SPAWN_X[1]);
                    assert!(p[1] >= SPAWN_Y[0] && p[1] < SPAWN_Y[1]);
                    for (_, q) in &l.cubes[..i] {
                        assert!(
                            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()
                                >= SPAWN_MIN_DIST
                        );
                    }
                }
                if let Some(b) = l.instruction.on_top {
                    assert_ne!(b, l.instruction.target);
                }
            }
        }
    }

    #[test]
    fn task_names_round_trip_and_unknown_is_an_error() {
        for t in TaskKind::WITH_PRETRAIN {
            assert_eq!(t.name().parse::<TaskKind>().unwrap(), t);
        }
        let err = "stack".parse::<TaskKind>().unwrap_err().to_string();
        assert!(
            err.contains("move_box") && err.contains("pretrain_mix") && err.contains("stack"),
            "{err}"
        );
        assert_eq!(TaskKind::ALL.len(), 3, "ALL means the evaluation tasks");
    }
}
