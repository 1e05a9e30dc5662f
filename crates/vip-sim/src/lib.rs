//! `vip-sim`: the MuJoCo tabletop simulator of vip.
//!
//! A Panda-like 7-DoF arm ([`robot`]) on a table with a container and up to five coloured
//! cubes ([`scene`], written as MJCF by [`mjcf`]), three tasks with their success predicates
//! ([`task`]), a varied pre-training scenario of many shapes, colours, lights and camera poses
//! ([`mix`], [`object`]), a 30 Hz environment with end-effector (damped-least-squares IK) or
//! joint-position actions ([`env`]), four offscreen cameras with depth and segmentation
//! ([`camera`]), a human-like scripted expert ([`expert`]) and the evaluation image perturbations
//! ([`perturb`]). It knows nothing of neural networks.
//!
//! The modules use each other without a cycle, lowest first: `robot`, `scene`, `ik`, `object`,
//! `mix`, `task`, `mjcf`, `env`, `camera`, `expert`, `bench` (`tests/module_graph.rs` checks it).
//!
//! ```no_run
//! use vip_sim::{env::TabletopEnv, expert::Expert, task::TaskKind};
//! let mut env = TabletopEnv::new(TaskKind::MoveBox).unwrap();
//! env.reset(0);
//! let mut expert = Expert::new(&env, 0);
//! while !env.done() {
//!     let action = expert.act(&env);
//!     env.step(&action).unwrap();
//! }
//! println!("success: {}", env.success());
//! ```

pub mod bench;
pub mod camera;
pub mod env;
mod error;
pub mod expert;
pub mod ik;
pub mod mix;
pub mod mjcf;
pub mod object;
pub mod perturb;
pub mod robot;
pub mod scene;
pub mod task;

pub use error::SimError;
