//! Seeded evaluation episodes in the simulator: one simulator per worker thread, the policy
//! on the calling thread answering the workers' requests in batches.
//!
//! Episode `k` uses seed `seed + k` (the default first seed, 100 000, is far from the seeds
//! `vip collect` uses for training data). A worker renders the policy cameras, builds the
//! instruction (the target's crop from the segmentation, the expert's future frame, or
//! nothing), asks for an action chunk, executes it (whole, or part with `execute_steps`, or
//! ACT-style temporal ensembling), and re-plans. For multi-stage tasks the next object comes
//! from outside the policy, as in the paper: by default a rule (A placed ⇒ B), or the policy's
//! stage head when asked for (`stage`).
//!
//! - `config`: what to evaluate ([`EvalConfig`]) and the defaults;
//! - `gripper`: predicted gripper openings to commands ([`GripperMode`]), workspace limits;
//! - `plumbing`: how the simulator is fed to the policy (cameras, state, instruction);
//! - `workers`: the threads and the batching of their requests ([`evaluate`]);
//! - `episode`: the episode loop and ensembling, and the open-loop check;
//! - `stage`: which object the instruction shows ([`StageSource`]);
//! - `video`: the camera tiles written to MP4;
//! - `report`: [`EvalReport`], its Markdown and the files.
//!
//! Everything public is re-exported here: the paths are `vip_eval::eval::*`.

mod attention;
mod config;
mod episode;
mod gripper;
mod plumbing;
mod report;
mod stage;
mod video;
mod workers;

pub use attention::{attention_map, AttentionMap};
pub use config::{EvalConfig, DEFAULT_EVAL_SEED};
pub use episode::open_loop_error;
pub use gripper::{
    safe_end_effector, GripperLatch, GripperMode, GRIPPER_INTENT_MARGIN, GRIPPER_THRESHOLD,
    MIN_TCP_Z,
};
pub use report::{markdown, perturbation_name, write_report, EpisodeResult, EvalReport};
pub use stage::StageSource;
pub use workers::evaluate;
