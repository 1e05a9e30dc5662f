//! `vip sim bench`: physics steps/s, control steps/s with four cameras rendered, and
//! milliseconds per observation, measured on this machine.

use std::time::Instant;

use serde::Serialize;

use crate::camera::{CameraRig, RenderOptions};
use crate::env::{TabletopEnv, SUBSTEPS};
use crate::expert::Expert;
use crate::task::TaskKind;
use crate::SimError;

/// Benchmark figures (one JSON object).
#[derive(Debug, Clone, Serialize)]
pub struct SimBench {
    /// Task simulated.
    pub task: String,
    /// Image size rendered (width x height).
    pub image_size: String,
    /// Raw MuJoCo steps per second (no control, no rendering).
    pub physics_steps_per_s: f64,
    /// Expert control steps per second without rendering (IK + physics).
    pub control_steps_per_s: f64,
    /// Expert control steps per second with four RGB cameras rendered each step.
    pub control_steps_per_s_rendered: f64,
    /// Milliseconds per four-camera RGB observation.
    pub ms_per_observation: f64,
    /// Milliseconds per four-camera observation with depth and segmentation.
    pub ms_per_observation_depth_seg: f64,
}

/// Runs the benchmark for `steps` control steps per measurement.
pub fn run(
    task: TaskKind,
    width: usize,
    height: usize,
    steps: usize,
) -> Result<SimBench, SimError> {
    let mut env = TabletopEnv::for_images(task, width, height)?;
    env.reset(0);
    let t = Instant::now();
    let n_physics = steps * SUBSTEPS;
    env.step_physics(n_physics);
    let physics_steps_per_s = n_physics as f64 / t.elapsed().as_secs_f64();

    let control = |env: &mut TabletopEnv, rig: Option<&mut CameraRig>| -> Result<f64, SimError> {
        let mut rig = rig;
        let mut seed = 0;
        env.reset(seed);
        let mut expert = Expert::new(env, seed);
        let t = Instant::now();
        for _ in 0..steps {
            if env.done() {
                seed += 1;
                env.reset(seed);
                expert = Expert::new(env, seed);
            }
            if let Some(r) = rig.as_deref_mut() {
                r.render(env)?;
            }
            let a = expert.act(env);
            env.step(&a)?;
        }
        Ok(steps as f64 / t.elapsed().as_secs_f64())
    };
    let control_steps_per_s = control(&mut env, None)?;
    let mut rig = CameraRig::new(&mut env, width, height, RenderOptions::default())?;
    let control_steps_per_s_rendered = control(&mut env, Some(&mut rig))?;

    let time_obs = |env: &mut TabletopEnv, rig: &mut CameraRig| -> Result<f64, SimError> {
        let n = steps.clamp(10, 200);
        let t = Instant::now();
        for _ in 0..n {
            rig.render(env)?;
        }
        Ok(t.elapsed().as_secs_f64() * 1000.0 / n as f64)
    };
    let ms_per_observation = time_obs(&mut env, &mut rig)?;
    drop(rig);
    let mut rig_all =
        CameraRig::new(&mut env, width, height, RenderOptions { depth: true, segmentation: true })?;
    let ms_per_observation_depth_seg = time_obs(&mut env, &mut rig_all)?;
    Ok(SimBench {
        task: task.name().to_string(),
        image_size: format!("{width}x{height}"),
        physics_steps_per_s,
        control_steps_per_s,
        control_steps_per_s_rendered,
        ms_per_observation,
        ms_per_observation_depth_seg,
    })
}
