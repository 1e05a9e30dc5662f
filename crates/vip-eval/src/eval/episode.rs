//! The episode loop: render the policy cameras, build the instruction, ask for an action
//! chunk, execute it (whole, part with `execute_steps`, or ACT-style temporal ensembling),
//! re-plan; and the open-loop check against the scripted expert.

use std::collections::VecDeque;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use vip_collect::observe::{action_vector, state_feature};
use vip_nn::checkpoint::InstructionMode;
use vip_nn::policy::resize_bilinear_rgb;
use vip_nn::preprocess::{expand_box, ImageRef};
use vip_nn::runner::{OwnedInstruction, PolicyBackend};
use vip_nn::text::stage_text;
use vip_nn::worldmodel::WorldModelRunner;
use vip_sim::camera::{CameraImage, CameraRig};
use vip_sim::env::{Action, TabletopEnv};
use vip_sim::expert::Expert;

use super::config::EvalConfig;
use super::gripper::{safe_end_effector, GripperLatch};
use super::plumbing::{plumbing, Plumbing};
use super::report::EpisodeResult;
use super::stage::StageTracker;
use super::video::{draw_tiles, EpisodeVideo};
use super::workers::{simulator, PolicyLink};
use crate::error::Result;

/// What one worker runs its episodes with: the settings, the plumbing, its own simulator and
/// camera rig, and its line to the policy.
pub(super) struct EpisodeRunner<'a> {
    pub cfg: &'a EvalConfig,
    pub plumbing: &'a Plumbing,
    pub env: TabletopEnv,
    pub rig: CameraRig,
    pub policy: PolicyLink,
    /// The world model predicting the `future` instruction (None: the expert's true future).
    pub world_model: Option<WorldModelRunner>,
}

impl EpisodeRunner<'_> {
    /// Runs episode `k` (seed `cfg.seed + k`).
    pub fn run(&mut self, k: usize) -> Result<EpisodeResult> {
        let (cfg, p) = (self.cfg, self.plumbing);
        let (env, rig) = (&mut self.env, &mut self.rig);
        let seed = cfg.seed + k as u64;
        let future = match p.instruction {
            InstructionMode::Future if self.world_model.is_none() => {
                Some(expert_future_frames(p, env, rig, seed)?)
            }
            _ => None,
        };
        let layout = env.reset(seed);
        let (width, height) = p.size;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x005E_ED0F_E7A1);
        let record = cfg.video_every > 0 && k % cfg.video_every == 0;
        let mut video = EpisodeVideo::new(cfg, k, seed);
        let first = p.state_vector(env);
        let mut history: Vec<Vec<f32>> = vec![first; p.history];
        let stages = if layout.instruction.on_top.is_some() { 2 } else { 1 };
        let mut stage = StageTracker::new(p.stage_source, stages);
        let mut inferences = 0;
        let execute =
            if cfg.ensemble { 1 } else { cfg.execute_steps.unwrap_or(p.chunk).clamp(1, p.chunk) };
        let mut queue: VecDeque<Vec<f32>> = Default::default();
        let mut ensemble: Vec<(usize, Vec<f32>)> = Vec::new();
        let mut latch = GripperLatch::default();
        let mut last_box = [0.0f32; 4];
        while !env.done() {
            let t = env.steps();
            let need = queue.is_empty();
            if need || record {
                let mut frames = Vec::with_capacity(p.cameras.len());
                for &c in &p.cameras {
                    let mut img = rig.render_camera(env, c)?;
                    cfg.perturb.apply(&mut img.rgb, width, height, &mut rng);
                    frames.push(img);
                }
                if need {
                    let first = layout.instruction.target;
                    stage.before_call(env.at_place_goal(first) && env.released(first));
                    let target = layout.instruction.object_at_stage(stage.stage());
                    let instruction = match p.instruction {
                        InstructionMode::Crop => p.crop_instruction(env, &frames, target),
                        InstructionMode::Future => match (&self.world_model, &future) {
                            (Some(wm), _) => {
                                p.whole_image(predicted_future(wm, p, env, &frames[p.crop_camera])?)
                            }
                            (None, Some(f)) => {
                                p.whole_image(f[(t + p.future_offset).min(f.len() - 1)].clone())
                            }
                            (None, None) => unreachable!("the oracle's frames are rendered above"),
                        },
                        InstructionMode::None => OwnedInstruction::Blank,
                        InstructionMode::Text => {
                            let task = layout.instruction.text();
                            OwnedInstruction::Prompt(stage_text(&task, stage.stage()).to_string())
                        }
                    };
                    if let OwnedInstruction::Crop { bbox, expand, .. } = &instruction {
                        last_box = expand_box(*bbox, *expand);
                    }
                    let out = self.policy.infer(p.request(&frames, &history, instruction))?;
                    inferences += 1;
                    stage.after_call(out.stage);
                    if cfg.ensemble {
                        ensemble.push((t, out.actions.clone()));
                        ensemble.retain(|(t0, _)| t < t0 + p.chunk);
                        queue.push_back(ensembled(&ensemble, t, p.action_dim));
                    } else {
                        for i in 0..execute {
                            queue.push_back(
                                out.actions[i * p.action_dim..(i + 1) * p.action_dim].to_vec(),
                            );
                        }
                    }
                }
                if record {
                    let draw_box = p.instruction == InstructionMode::Crop;
                    video.frame(&draw_tiles(&frames, p.size, p.crop_camera, draw_box, last_box))?;
                }
            }
            let a = queue.pop_front().expect("filled above");
            let mut values: Vec<f64> = a.iter().map(|&v| v as f64).collect();
            if p.end_effector {
                values[7] = cfg.gripper.command(&mut latch, values[7], env.robot_state().gripper);
                safe_end_effector(&mut values);
            }
            let action = Action::from_slice(&values, p.end_effector)?;
            env.step(&action)?;
            history.remove(0);
            history.push(p.state_vector(env));
        }
        Ok(EpisodeResult {
            episode: k,
            seed,
            success: env.success(),
            reward: env.reward(),
            length: env.steps(),
            inferences,
            stage_switches: stage.switches(),
            final_target_pos: env.cube_pos(layout.instruction.target),
            video: video.finish()?,
        })
    }
}

/// The world model's prediction of the crop camera's frame `future_offset` steps ahead, at
/// the policy's camera size.
fn predicted_future(
    wm: &WorldModelRunner,
    p: &Plumbing,
    env: &TabletopEnv,
    frame: &CameraImage,
) -> Result<Vec<u8>> {
    let (w, h) = p.size;
    let state = state_feature(&env.robot_state(), &wm.info.state_key).expect("checked in plumbing");
    let image = ImageRef { rgb: &frame.rgb, width: w, height: h };
    let pred = wm.predict(&[image], &[&state])?.remove(0);
    let c = &wm.info.config;
    if (c.width, c.height) == (w, h) {
        return Ok(pred);
    }
    Ok(resize_bilinear_rgb(&pred, c.width, c.height, w, h))
}

/// Frames of the crop camera along the expert's episode of this seed (the "future" oracle).
fn expert_future_frames(
    p: &Plumbing,
    env: &mut TabletopEnv,
    rig: &mut CameraRig,
    seed: u64,
) -> Result<Vec<Vec<u8>>> {
    env.reset(seed);
    let mut expert = Expert::new(env, seed);
    let cam = p.cameras[p.crop_camera];
    let mut frames = Vec::new();
    while !env.done() {
        frames.push(rig.render_camera(env, cam)?.rgb);
        let a = expert.act(env);
        env.step(&a)?;
    }
    frames.push(rig.render_camera(env, cam)?.rgb);
    Ok(frames)
}

/// ACT's temporal ensemble: the action for step `t` averaged over every stored chunk that
/// covers it, weights `exp(-0.01 i)` with i = 0 for the oldest chunk.
fn ensembled(chunks: &[(usize, Vec<f32>)], t: usize, action_dim: usize) -> Vec<f32> {
    let mut sum = vec![0f32; action_dim];
    let mut total = 0f32;
    for (i, (t0, a)) in chunks.iter().enumerate() {
        let j = t - t0;
        if (j + 1) * action_dim > a.len() {
            continue;
        }
        let wgt = (-0.01 * i as f32).exp();
        for d in 0..action_dim {
            sum[d] += wgt * a[j * action_dim + d];
        }
        total += wgt;
    }
    sum.iter().map(|v| v / total.max(1e-12)).collect()
}

/// Open-loop check: drives episode `seed` with the scripted expert and, every step, asks the
/// policy for a chunk from the same observation the expert saw. Returns the mean absolute
/// error of the first predicted action per action dimension, in robot units (what a policy
/// that imitates well should keep small), and the number of steps compared.
pub fn open_loop_error(
    backend: &dyn PolicyBackend,
    cfg: &EvalConfig,
    seed: u64,
) -> Result<(Vec<f64>, usize)> {
    let p = plumbing(backend, cfg)?;
    let (mut env, mut rig) = simulator(cfg, p.size)?;
    let layout = env.reset(seed);
    let mut expert = Expert::new(&env, seed);
    let mut history: Vec<Vec<f32>> = vec![p.state_vector(&env); p.history];
    let mut err = vec![0f64; p.action_dim];
    let mut n = 0;
    while !env.done() {
        let frames = p
            .cameras
            .iter()
            .map(|&c| rig.render_camera(&mut env, c))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let stage = expert.stage().min(layout.instruction.on_top.map_or(0, |_| 1));
        let target = layout.instruction.object_at_stage(stage);
        let instruction = p.crop_instruction(&env, &frames, target);
        let out = backend.infer(&[p.request(&frames, &history, instruction).input()])?.remove(0);
        let action = expert.act(&env);
        let target = action_vector(&action);
        for d in 0..p.action_dim {
            err[d] += (out.actions[d] as f64 - target[d]).abs();
        }
        n += 1;
        env.step(&action)?;
        history.remove(0);
        history.push(p.state_vector(&env));
    }
    Ok((err.iter().map(|e| e / n.max(1) as f64).collect(), n))
}
