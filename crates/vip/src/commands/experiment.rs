//! `vip experiment`: run a grid that mirrors one of the paper's tables and write its report.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use vip_eval::experiment::{differences, run_experiment, ExperimentSpec};

/// Arguments of `vip experiment`.
#[derive(Args, Debug)]
pub struct ExperimentArgs {
    /// Spec file (experiments/<name>.toml).
    #[arg(long)]
    spec: PathBuf,
    /// Size preset of the spec: smoke (minutes: a few episodes and steps, to check a spec runs),
    /// cpu (finishes on a CPU) or paper (the paper's sizes, for a GPU).
    #[arg(long, default_value = "cpu")]
    size: String,
    /// Run only these tasks of the spec (repeat or comma-separate; default: all). The report
    /// then covers what this call ran.
    #[arg(long = "task", value_delimiter = ',')]
    tasks: Vec<String>,
    /// Run only these policies of the spec (default: all).
    #[arg(long = "policy", value_delimiter = ',')]
    policies: Vec<String>,
    /// Run only these rows (`variants`) of the spec (default: all).
    #[arg(long = "variant", value_delimiter = ',')]
    variants: Vec<String>,
    /// Output folder (data/, runs/, evals/, report.md, commands.sh); re-running resumes it.
    #[arg(long)]
    out: PathBuf,
    /// Parallel simulators / data workers (default: all cores).
    #[arg(long)]
    workers: Option<usize>,
}

/// Runs `vip experiment`.
pub fn run(a: ExperimentArgs) -> Result<()> {
    let mut spec = ExperimentSpec::from_file(&a.spec)?;
    keep_only(&mut spec.tasks, &a.tasks, "task")?;
    keep_only(&mut spec.policies, &a.policies, "policy")?;
    let mut names: Vec<String> = spec.variants.iter().map(|v| v.name.clone()).collect();
    keep_only(&mut names, &a.variants, "variant")?;
    spec.variants.retain(|v| names.contains(&v.name));
    let exe = std::env::current_exe().context("locating the vip binary")?;
    let workers = a.workers.unwrap_or_else(super::default_workers);
    let results = run_experiment(&exe, &spec, &a.size, &a.out, workers)?;
    for c in &results {
        let [policy, pretraining, row, task, instruction, perturbation] =
            c.cell(["VIP", "scratch"]);
        println!(
            "{policy:<10} {pretraining:<8} {row:<10} {task:<14} {instruction:<7} {perturbation:<11} seed {:<3} success {:.2} [{:.2}, {:.2}]{}",
            c.training_seed,
            c.success_rate,
            c.ci95.0,
            c.ci95.1,
            c.paper.map_or(String::new(), |p| format!("  (paper {p:.2})"))
        );
    }
    for d in differences(&results) {
        println!(
            "{:<10} VIP − scratch {:<10} {:<14} {:<7} {:<11} {:+.2} [{:+.2}, {:+.2}] ({}/{} vs {}/{}){}",
            d.policy,
            if d.variant.is_empty() { "–" } else { &d.variant },
            d.task,
            d.instruction,
            d.perturbation,
            d.difference,
            d.ci95.0,
            d.ci95.1,
            d.vip_successes,
            d.vip_episodes,
            d.scratch_successes,
            d.scratch_episodes,
            d.paper.map_or(String::new(), |p| format!("  (paper {p:+.2})"))
        );
    }
    println!("report: {}", a.out.join("report.md").display());
    Ok(())
}

/// Keeps the entries of `all` named in `wanted` (all of them when it is empty); a name the spec
/// does not have is an error listing those it has.
fn keep_only(all: &mut Vec<String>, wanted: &[String], what: &str) -> Result<()> {
    if let Some(w) = wanted.iter().find(|w| !all.contains(w)) {
        anyhow::bail!("the spec has no {what} `{w}` (it has {all:?})");
    }
    if !wanted.is_empty() {
        all.retain(|x| wanted.contains(x));
    }
    Ok(())
}
