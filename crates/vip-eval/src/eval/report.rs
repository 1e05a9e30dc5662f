//! What an evaluation reports: per-episode results, the summary with its Wilson interval,
//! and the files `eval.json` and `eval.md`.

use std::path::Path;

use serde::Serialize;
use vip_nn::checkpoint::InstructionMode;
use vip_nn::runner::PolicyBackend;
use vip_sim::perturb::Perturbation;

use super::config::EvalConfig;
use super::plumbing::Plumbing;
use super::stage::StageSource;
use crate::error::{EvalError, Result};
use crate::stats::wilson_interval;
use crate::write_whole;

/// One episode's outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeResult {
    /// Episode index.
    pub episode: usize,
    /// Its seed.
    pub seed: u64,
    /// Task predicate met.
    pub success: bool,
    /// Staged reward at the end.
    pub reward: u32,
    /// Control steps run.
    pub length: usize,
    /// Policy calls.
    pub inferences: usize,
    /// Times the instruction crop moved to another object.
    pub stage_switches: usize,
    /// Final position of the (first) target object: a fingerprint of the whole trajectory.
    pub final_target_pos: [f64; 3],
    /// Video of the episode, if recorded.
    pub video: Option<String>,
}

/// What `vip eval` reports.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// Task.
    pub task: String,
    /// Policy kind.
    pub policy: String,
    /// Instruction used.
    pub instruction: InstructionMode,
    /// With the `future` instruction, the world model that predicted it (None: the expert's
    /// true future, an oracle).
    pub world_model: Option<String>,
    /// Perturbation used.
    pub perturbation: Perturbation,
    /// Seed of episode 0.
    pub seed: u64,
    /// Episodes run.
    pub episodes: usize,
    /// Successful episodes.
    pub successes: usize,
    /// `successes / episodes`.
    pub success_rate: f64,
    /// 95 % Wilson interval of the success rate.
    pub success_ci95: (f64, f64),
    /// Where the next object of a multi-stage task came from.
    pub stage_source: StageSource,
    /// Mean final staged reward divided by the task's maximum.
    pub mean_reward: f64,
    /// Episodes by final staged reward, `[reward 0, 1, …, the task's maximum]`: how many got
    /// how far (stacking: A in the container, B in the container, B on A).
    pub reached: Vec<usize>,
    /// Mean episode length (control steps).
    pub mean_length: f64,
    /// Policy calls per second at batch 1 (one request, on this machine).
    pub inference_hz: f64,
    /// Control steps per second per simulator, end to end (render + policy + physics).
    pub control_hz: f64,
    /// Parallel simulators.
    pub workers: usize,
    /// Wall seconds.
    pub seconds: f64,
    /// Every episode.
    pub results: Vec<EpisodeResult>,
}

impl EvalReport {
    /// The summary of `results` (any order; sorted by episode here).
    pub(super) fn new(
        backend: &dyn PolicyBackend,
        cfg: &EvalConfig,
        plumbing: &Plumbing,
        mut results: Vec<EpisodeResult>,
        inference_hz: f64,
        workers: usize,
        seconds: f64,
    ) -> Self {
        results.sort_by_key(|r| r.episode);
        let n = results.len();
        let successes = results.iter().filter(|r| r.success).count();
        let steps: usize = results.iter().map(|r| r.length).sum();
        EvalReport {
            task: cfg.task.name().to_string(),
            policy: backend.kind().to_string(),
            instruction: plumbing.instruction,
            world_model: plumbing.world_model.as_ref().map(|p| p.display().to_string()),
            perturbation: cfg.perturb,
            seed: cfg.seed,
            episodes: n,
            successes,
            success_rate: successes as f64 / n as f64,
            success_ci95: wilson_interval(successes, n),
            stage_source: cfg.stage_source,
            reached: (0..=cfg.task.max_reward())
                .map(|k| results.iter().filter(|r| r.reward == k).count())
                .collect(),
            mean_reward: results.iter().map(|r| r.reward as f64).sum::<f64>()
                / (n as f64 * cfg.task.max_reward() as f64),
            mean_length: steps as f64 / n as f64,
            inference_hz,
            control_hz: steps as f64 / (seconds * workers as f64),
            workers,
            seconds,
            results,
        }
    }
}

/// Writes the report as Markdown (`eval.md`) and JSON (`eval.json`, last) into `dir`, each file
/// whole (written under a temporary name and renamed).
pub fn write_report(dir: &Path, report: &EvalReport, checkpoint: &str) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| EvalError::io(dir, e))?;
    let json = serde_json::to_string_pretty(report).expect("serialisable");
    // eval.json last: it is the evaluation's completion marker (`vip experiment` skips a cell
    // whose eval.json exists).
    write_whole(dir, "eval.md", &markdown(report, checkpoint))?;
    write_whole(dir, "eval.json", &json)
}

/// The instruction as `vip eval --instruction` names it, with the world model if one predicted
/// the future frame.
fn instruction_name(r: &EvalReport) -> String {
    match (r.instruction, &r.world_model) {
        (InstructionMode::Future, Some(wm)) => format!("future (world model `{wm}`)"),
        (InstructionMode::Future, None) => "future-oracle (the expert's true future frame)".into(),
        (i, _) => i.to_string(),
    }
}

/// The Markdown summary of an evaluation.
pub fn markdown(r: &EvalReport, checkpoint: &str) -> String {
    let mut s = format!(
        "# Evaluation: {} on `{}`\n\nCheckpoint: `{checkpoint}`  \nInstruction: {}; perturbation: {}; seeds {}..{}; {} workers\n\n",
        r.policy,
        r.task,
        instruction_name(r),
        perturbation_name(&r.perturbation),
        r.seed,
        r.seed + r.episodes as u64 - 1,
        r.workers
    );
    s += "| success rate | 95 % CI | mean reward | mean length | inference Hz (batch 1) | control Hz |\n|---|---|---|---|---|---|\n";
    s += &format!(
        "| {:.2} ({}/{}) | {:.2}–{:.2} | {:.2} | {:.0} | {:.1} | {:.1} |\n\n",
        r.success_rate,
        r.successes,
        r.episodes,
        r.success_ci95.0,
        r.success_ci95.1,
        r.mean_reward,
        r.mean_length,
        r.inference_hz,
        r.control_hz
    );
    if r.reached.len() > 2 {
        let counts: Vec<String> =
            r.reached.iter().enumerate().map(|(k, n)| format!("reward {k}: {n}")).collect();
        s += &format!(
            "Episodes by final staged reward ({}; next object from the {}): {}\n\n",
            STAGE_REWARDS,
            r.stage_source.name(),
            counts.join(", ")
        );
    }
    let videos: Vec<&String> = r.results.iter().filter_map(|e| e.video.as_ref()).collect();
    if !videos.is_empty() {
        s += "Videos (the instruction crop box drawn in yellow):\n\n";
        for v in videos {
            s += &format!("- `{v}`\n");
        }
    }
    s
}

/// What each staged reward of the stacking task means.
const STAGE_REWARDS: &str = "1: A in the container, 2: B in too, 3: B on A";

/// Short name of a perturbation (`none`, `brightness:0.6`, `noise:10`, `blur`).
pub fn perturbation_name(p: &Perturbation) -> String {
    match p {
        Perturbation::None => "none".into(),
        Perturbation::Brightness { factor } => format!("brightness:{factor}"),
        Perturbation::Noise { sigma } => format!("noise:{sigma}"),
        Perturbation::Blur => "blur".into(),
    }
}
