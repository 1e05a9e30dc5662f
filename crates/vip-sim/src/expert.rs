//! A scripted expert whose demonstrations look human: every episode draws its own speeds,
//! approach and carry heights, pauses, grasp yaw (among the cube's symmetric choices, away
//! from neighbours), place offsets and smooth hand tremor, so the data is multi-modal like
//! teleoperated demonstrations. It stays robust by watching the world: a grasp that did not
//! lift the cube, or a cube that fell, is re-planned from where the cube is.
//!
//! The expert is a small state machine over pick/place *modes*; each mode expands into
//! minimum-jerk end-effector motions queued and played one control step at a time.

use std::collections::VecDeque;
use std::f64::consts::{FRAC_PI_2, PI};

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::env::{Action, TabletopEnv, CONTROL_HZ};
use crate::robot::GRIPPER_MAX_WIDTH;
use crate::scene::{BoxColor, CONTAINER_CENTER, CONTAINER_WALL_THICKNESS, CUBE_SIZE, TABLE_TOP_Z};

/// Ranges the expert samples its style from, once per episode or per motion.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertConfig {
    /// Free-motion speed of the hand (m/s).
    pub speed: [f64; 2],
    /// Height of the pre-grasp point above the cube centre (m).
    pub approach_height: [f64; 2],
    /// Carry height of the cube centre above the table (m).
    pub carry_height: [f64; 2],
    /// Extra opening beyond the cube's width before grasping (m).
    pub open_margin: [f64; 2],
    /// Probability of a short hesitation between motions.
    pub pause_probability: f64,
    /// Length of a hesitation (s).
    pub pause_duration: [f64; 2],
    /// Standard deviation of the smooth hand tremor (m).
    pub tremor: [f64; 2],
    /// Largest offset of the place point from the container centre (x, y), m.
    pub place_offset: [f64; 2],
    /// Largest offset of the place point from a goal mark's centre (x and y), m.
    pub mark_offset: f64,
    /// Grasp attempts per cube before giving up.
    pub max_attempts: usize,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            speed: [0.3, 0.5],
            approach_height: [0.06, 0.14],
            carry_height: [0.13, 0.2],
            open_margin: [0.015, 0.028],
            pause_probability: 0.15,
            pause_duration: [0.15, 0.5],
            tremor: [0.0008, 0.0025],
            place_offset: [0.04, 0.02],
            mark_offset: 0.012,
            max_attempts: 4,
        }
    }
}

/// A commanded hand pose: TCP position, yaw about world z (hand pointing down), opening.
#[derive(Debug, Clone, Copy, PartialEq)]
struct HandPose {
    pos: [f64; 3],
    yaw: f64,
    gripper: f64,
}

/// One minimum-jerk motion between two hand poses.
#[derive(Debug, Clone, Copy)]
struct Motion {
    from: HandPose,
    to: HandPose,
    steps: usize,
    /// Scale of the tremor during this motion (small near contact).
    tremor_scale: f64,
}

/// What the expert is doing at the level of objects.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    /// Grasp `color` and lift it; `attempt` counts retries.
    Pick { color: BoxColor, attempt: usize },
    /// Check that the lifted cube is held, then carry and place it.
    Place { color: BoxColor, attempt: usize },
    /// Check the placement, then move on to the next object.
    Settle { color: BoxColor },
    /// All objects handled (or given up): hold still.
    Finished,
}

/// The scripted expert for one episode.
pub struct Expert {
    config: ExpertConfig,
    rng: ChaCha8Rng,
    queue: VecDeque<(Motion, usize)>,
    mode: Mode,
    commanded: HandPose,
    /// Objects in the order they are handled (A, then B when stacking).
    objects: Vec<BoxColor>,
    stage: usize,
    /// Width of the object across the fingers at the current grasp (m).
    grasp_width: f64,
    speed: f64,
    tremor_sigma: f64,
    tremor: [f64; 3],
}

/// Hand orientation (w, x, y, z) pointing straight down with the given yaw.
pub fn down_quat(yaw: f64) -> [f64; 4] {
    // Rz(yaw) · Rx(pi)
    let (s, c) = (yaw / 2.0).sin_cos();
    [0.0, c, s, 0.0]
}

/// Minimum-jerk profile: 10s³ − 15s⁴ + 6s⁵.
fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Wraps an angle into (-pi/2, pi/2]: a parallel gripper is symmetric under a half turn.
fn wrap_half_turn(mut a: f64) -> f64 {
    while a > FRAC_PI_2 {
        a -= PI;
    }
    while a <= -FRAC_PI_2 {
        a += PI;
    }
    a
}

impl Expert {
    /// An expert for the env's current episode; `seed` drives its style.
    pub fn new(env: &TabletopEnv, seed: u64) -> Self {
        Self::with_config(env, seed, ExpertConfig::default())
    }

    /// As [`Expert::new`] with explicit style ranges.
    pub fn with_config(env: &TabletopEnv, seed: u64, config: ExpertConfig) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_e8e7_0000_0000);
        let ins = env.instruction();
        let objects: Vec<BoxColor> = std::iter::once(ins.target).chain(ins.on_top).collect();
        let s = env.robot_state();
        let commanded = HandPose { pos: s.ee_pos, yaw: 0.0, gripper: GRIPPER_MAX_WIDTH };
        let speed = rng.gen_range(config.speed[0]..config.speed[1]);
        let tremor_sigma = rng.gen_range(config.tremor[0]..config.tremor[1]);
        Self {
            mode: Mode::Pick { color: objects[0], attempt: 0 },
            config,
            rng,
            queue: VecDeque::new(),
            commanded,
            objects,
            stage: 0,
            grasp_width: CUBE_SIZE,
            speed,
            tremor_sigma,
            tremor: [0.0; 3],
        }
    }

    /// Sub-task stage: index of the object being handled (0 = A, 1 = B when stacking).
    pub fn stage(&self) -> usize {
        self.stage
    }

    /// The object the expert is handling now.
    pub fn current_object(&self) -> BoxColor {
        self.objects[self.stage.min(self.objects.len() - 1)]
    }

    /// The next action for the env's current state.
    pub fn act(&mut self, env: &TabletopEnv) -> Action {
        let mut guard = 0;
        while self.queue.is_empty() && guard < 8 {
            self.plan(env);
            guard += 1;
        }
        let (pose, tremor_scale) = match self.queue.front_mut() {
            Some((m, k)) => {
                *k += 1;
                let s = min_jerk(*k as f64 / m.steps as f64);
                let lerp = |a: f64, b: f64| a + (b - a) * s;
                let pose = HandPose {
                    pos: [
                        lerp(m.from.pos[0], m.to.pos[0]),
                        lerp(m.from.pos[1], m.to.pos[1]),
                        lerp(m.from.pos[2], m.to.pos[2]),
                    ],
                    yaw: lerp(m.from.yaw, m.to.yaw),
                    gripper: lerp(m.from.gripper, m.to.gripper),
                };
                let scale = m.tremor_scale;
                if *k >= m.steps {
                    self.queue.pop_front();
                }
                (pose, scale)
            }
            None => (self.commanded, 0.0),
        };
        self.commanded = pose;
        // Smooth tremor: first-order low-pass of white noise (time constant ~0.3 s).
        let a = 0.9f64;
        for t in &mut self.tremor {
            let n: f64 = StandardNormal.sample(&mut self.rng);
            *t = a * *t + (1.0 - a * a).sqrt() * self.tremor_sigma * n;
        }
        let pos = [
            pose.pos[0] + tremor_scale * self.tremor[0],
            pose.pos[1] + tremor_scale * self.tremor[1],
            pose.pos[2] + tremor_scale * self.tremor[2],
        ];
        Action::EndEffector { pos, quat: down_quat(pose.yaw), gripper: pose.gripper }
    }

    /// Queues a motion from the last queued pose to `to`, lasting `seconds`.
    fn push(&mut self, to: HandPose, seconds: f64, tremor_scale: f64) {
        let from = self.queue.back().map(|(m, _)| m.to).unwrap_or(self.commanded);
        let steps = ((seconds * CONTROL_HZ).round() as usize).max(1);
        self.queue.push_back((Motion { from, to, steps, tremor_scale }, 0));
    }

    /// Queues a free-space move at the episode's speed (with per-move variation).
    fn push_move(&mut self, to: HandPose, tremor_scale: f64) {
        let from = self.queue.back().map(|(m, _)| m.to).unwrap_or(self.commanded);
        let speed = self.speed * self.rng.gen_range(0.85..1.15);
        let yaw_time = (to.yaw - from.yaw).abs() / 1.5;
        let seconds = (dist(from.pos, to.pos) / speed * 1.3).max(yaw_time).max(0.45);
        self.push(to, seconds, tremor_scale);
    }

    /// Sometimes hesitates, as people do.
    fn maybe_pause(&mut self) {
        if self.rng.gen_bool(self.config.pause_probability) {
            let to = self.queue.back().map(|(m, _)| m.to).unwrap_or(self.commanded);
            let t =
                self.rng.gen_range(self.config.pause_duration[0]..self.config.pause_duration[1]);
            self.push(to, t, 1.0);
        }
    }

    fn last_pose(&self) -> HandPose {
        self.queue.back().map(|(m, _)| m.to).unwrap_or(self.commanded)
    }

    /// Expands the current mode into motions, reading the world.
    fn plan(&mut self, env: &TabletopEnv) {
        match self.mode {
            Mode::Pick { color, attempt } => self.plan_pick(env, color, attempt),
            Mode::Place { color, attempt } => self.plan_place(env, color, attempt),
            Mode::Settle { color } => self.plan_settle(env, color),
            Mode::Finished => {
                let hold = self.last_pose();
                self.push(hold, 0.5, 0.3);
            }
        }
    }

    fn plan_pick(&mut self, env: &TabletopEnv, color: BoxColor, attempt: usize) {
        let cfg = self.config.clone();
        let cube = env.cube_pos(color);
        let (yaw, width) = self.choose_grasp(env, color);
        self.grasp_width = width;
        let open = (width + self.rng.gen_range(cfg.open_margin[0]..cfg.open_margin[1]))
            .min(GRIPPER_MAX_WIDTH);
        let start = self.last_pose();
        // Lift first if the hand is low (e.g. after a failed grasp).
        let safe_z = TABLE_TOP_Z + 0.12;
        if start.pos[2] < safe_z {
            self.push(
                HandPose { pos: [start.pos[0], start.pos[1], safe_z + 0.02], ..start },
                0.5,
                0.5,
            );
        }
        let h = self.rng.gen_range(cfg.approach_height[0]..cfg.approach_height[1]);
        let jitter = |rng: &mut ChaCha8Rng| rng.gen_range(-0.003..0.003);
        let above = HandPose { pos: [cube[0], cube[1], cube[2] + h], yaw, gripper: open };
        self.push_move(above, 1.0);
        self.maybe_pause();
        // Never so low that the finger pads (1.2 cm below the TCP) touch the table.
        let grasp_z = (cube[2] + self.rng.gen_range(-0.006..0.004)).max(TABLE_TOP_Z + 0.014);
        let at = HandPose {
            pos: [cube[0] + jitter(&mut self.rng), cube[1] + jitter(&mut self.rng), grasp_z],
            yaw,
            gripper: open,
        };
        let descend_t = self.rng.gen_range(0.35..0.6) + h * 1.5;
        self.push(at, descend_t, 0.25);
        let closed = HandPose { gripper: 0.0, ..at };
        let t = self.rng.gen_range(0.3..0.45);
        self.push(closed, t, 0.1);
        let hold = self.rng.gen_range(0.15..0.35);
        self.push(closed, hold, 0.1);
        let carry = TABLE_TOP_Z + self.rng.gen_range(cfg.carry_height[0]..cfg.carry_height[1]);
        let lifted = HandPose { pos: [at.pos[0], at.pos[1], carry], ..closed };
        let t = self.rng.gen_range(0.5..0.8);
        self.push(lifted, t, 0.6);
        self.mode = Mode::Place { color, attempt };
    }

    fn plan_place(&mut self, env: &TabletopEnv, color: BoxColor, attempt: usize) {
        let cfg = self.config.clone();
        let cube = env.cube_pos(color);
        let held = env.cube_touches_fingers(color) && cube[2] > env.resting_z(color) + 0.02;
        if !held {
            // The grasp failed: open, back off and try again from where the cube is.
            let here = self.last_pose();
            self.push(HandPose { gripper: GRIPPER_MAX_WIDTH, ..here }, 0.3, 0.3);
            let attempt = attempt + 1;
            self.mode = if attempt < cfg.max_attempts {
                Mode::Pick { color, attempt }
            } else {
                Mode::Finished
            };
            return;
        }
        let here = self.last_pose();
        // Where the object goes: the container (box A, or the only box) or the goal mark,
        // or on top of box A.
        let (target_xy, cube_z) = if self.stage == 0 {
            let (centre, floor, spread) = match env.layout().mix.as_ref() {
                Some(mix) => (mix.goal, TABLE_TOP_Z, [cfg.mark_offset; 2]),
                None => {
                    (CONTAINER_CENTER, TABLE_TOP_Z + CONTAINER_WALL_THICKNESS, cfg.place_offset)
                }
            };
            let ox = self.rng.gen_range(-spread[0]..spread[0]);
            let oy = self.rng.gen_range(-spread[1]..spread[1]);
            let half_height = env.object_geometry(color).half_height();
            (
                [centre[0] + ox, centre[1] + oy],
                floor + half_height + self.rng.gen_range(0.006..0.016),
            )
        } else {
            let a = env.cube_pos(self.objects[0]);
            ([a[0], a[1]], a[2] + CUBE_SIZE + self.rng.gen_range(0.004..0.009))
        };
        // The TCP holds the cube at an offset fixed at the grasp; keep it during the carry.
        let offset = [here.pos[0] - cube[0], here.pos[1] - cube[1], here.pos[2] - cube[2]];
        let place_yaw = if self.stage == 0 {
            here.yaw + self.rng.gen_range(-0.15..0.15)
        } else {
            // Align B's faces with A's so the stack is square.
            let a_yaw = env.cube_yaw(self.objects[0]);
            let b_yaw = env.cube_yaw(color);
            let turn = wrap_quarter_turn(a_yaw - b_yaw);
            here.yaw + turn
        };
        let over = HandPose {
            pos: [target_xy[0] + offset[0], target_xy[1] + offset[1], here.pos[2]],
            yaw: place_yaw,
            gripper: 0.0,
        };
        self.push_move(over, 0.8);
        self.maybe_pause();
        let down = HandPose { pos: [over.pos[0], over.pos[1], cube_z + offset[2]], ..over };
        let t = self.rng.gen_range(0.5..0.9);
        self.push(down, t, 0.2);
        let t = self.rng.gen_range(0.1..0.3);
        self.push(down, t, 0.1);
        let open = HandPose { gripper: (self.grasp_width + 0.025).min(GRIPPER_MAX_WIDTH), ..down };
        let t = self.rng.gen_range(0.25..0.4);
        self.push(open, t, 0.1);
        let up = HandPose {
            pos: [down.pos[0], down.pos[1], down.pos[2] + self.rng.gen_range(0.06..0.1)],
            ..open
        };
        let t = self.rng.gen_range(0.4..0.7);
        self.push(up, t, 0.5);
        self.mode = Mode::Settle { color };
    }

    fn plan_settle(&mut self, env: &TabletopEnv, color: BoxColor) {
        let placed = if self.stage == 0 {
            env.at_place_goal(color)
        } else {
            crate::task::stacked(env.cube_pos(self.objects[0]), env.cube_pos(color))
        };
        if !placed {
            // Missed (cube slid or fell): pick it up again from where it lies.
            self.mode = Mode::Pick { color, attempt: 0 };
            return;
        }
        self.stage += 1;
        self.mode = match self.objects.get(self.stage) {
            Some(&next) => Mode::Pick { color: next, attempt: 0 },
            None => Mode::Finished,
        };
    }

    /// Picks the hand yaw for grasping `color`, and the object's width across the fingers
    /// there: among the yaws the shape allows (a cube: its own yaw plus quarter turns),
    /// choose a finger axis with room from the neighbours, at random when several fit.
    fn choose_grasp(&mut self, env: &TabletopEnv, color: BoxColor) -> (f64, f64) {
        let cube = env.cube_pos(color);
        let cube_yaw = env.cube_yaw(color);
        let geometry = env.object_geometry(color);
        let others: Vec<[f64; 3]> = env
            .cube_colors()
            .into_iter()
            .filter(|c| *c != color)
            .map(|c| env.cube_pos(c))
            .collect();
        let clearance = |yaw: f64, width: f64| {
            let reach = width / 2.0 + 0.03;
            // Finger axis is perpendicular to the hand yaw direction: hand y in the world.
            let axis = [yaw.sin(), -yaw.cos()];
            let mut best = f64::INFINITY;
            for sign in [-1.0, 1.0] {
                let f = [cube[0] + sign * reach * axis[0], cube[1] + sign * reach * axis[1]];
                for o in &others {
                    best = best.min(((f[0] - o[0]).powi(2) + (f[1] - o[1]).powi(2)).sqrt());
                }
            }
            best
        };
        let options: Vec<(f64, f64)> = geometry
            .grasp_options()
            .iter()
            .map(|g| (wrap_half_turn(cube_yaw + g.yaw_offset), g.width))
            .collect();
        let c: Vec<f64> = options.iter().map(|&(yaw, width)| clearance(yaw, width)).collect();
        let need = geometry.footprint_radius() + 0.012;
        let fitting: Vec<usize> = (0..options.len()).filter(|&i| c[i] > need).collect();
        let pick = match fitting.len() {
            2 => fitting[usize::from(self.rng.gen_bool(0.5))],
            n if n > 2 => fitting[self.rng.gen_range(0..n)],
            // None fits well: the roomiest (the first of equals).
            _ => (1..c.len()).fold(0, |best, i| if c[i] > c[best] { i } else { best }),
        };
        let (yaw, width) = options[pick];
        (yaw + self.rng.gen_range(-0.03..0.03), width)
    }
}

/// Wraps an angle into (-pi/4, pi/4]: a cube is symmetric under quarter turns.
fn wrap_quarter_turn(mut a: f64) -> f64 {
    while a > PI / 4.0 {
        a -= FRAC_PI_2;
    }
    while a <= -PI / 4.0 {
        a += FRAC_PI_2;
    }
    a
}

/// Outcome of one expert episode.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeOutcome {
    /// The episode's seed.
    pub seed: u64,
    /// Task completed.
    pub success: bool,
    /// Final staged reward.
    pub reward: u32,
    /// Control steps taken.
    pub steps: usize,
}

/// Resets `env` to `seed` and runs the expert until the episode ends, calling `on_step`
/// before each step with the env and the action about to be executed (to record or render).
pub fn run_expert_episode(
    env: &mut TabletopEnv,
    seed: u64,
    mut on_step: impl FnMut(&mut TabletopEnv, &Expert, &Action) -> Result<(), crate::SimError>,
) -> Result<EpisodeOutcome, crate::SimError> {
    env.reset(seed);
    let mut expert = Expert::new(env, seed);
    while !env.done() {
        let action = expert.act(env);
        on_step(env, &expert, &action)?;
        env.step(&action)?;
    }
    Ok(EpisodeOutcome { seed, success: env.success(), reward: env.reward(), steps: env.steps() })
}
