//! Running a grid: every stage as a `vip` command, logged to `commands.sh`, skipped when its
//! output is already there.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use super::report::{write_report, CellResult};
use super::{paper_success, ExperimentSpec, SizePreset};
use crate::error::{EvalError, Result};

impl SizePreset {
    /// The flags `vip pretrain` and `vip finetune` share at this size: steps, batch, learning
    /// rate, workers, the run folder, then the spec's extra training arguments.
    fn training_flags(&self, steps: usize, workers: &str, run: &Path) -> Vec<String> {
        let mut args = vec![s("--steps"), s(steps), s("--batch-size"), s(self.batch_size)];
        args.extend([s("--lr"), s(self.lr), s("--workers"), s(workers)]);
        args.extend([s("--out"), s(run.display())]);
        args.extend(self.train_args.iter().cloned());
        args
    }
}

struct Runner {
    exe: PathBuf,
    log: fs::File,
}

impl Runner {
    fn run(&mut self, args: &[String]) -> Result<String> {
        let line = std::iter::once("vip".to_string())
            .chain(args.iter().map(|a| shell_quote(a)))
            .collect::<Vec<_>>()
            .join(" ");
        eprintln!("+ {line}");
        let t0 = std::time::Instant::now();
        let out = Command::new(&self.exe)
            .args(args)
            .stderr(std::process::Stdio::inherit())
            .output()
            .map_err(|e| EvalError::Usage(format!("running {}: {e}", self.exe.display())))?;
        let secs = t0.elapsed().as_secs_f64();
        writeln!(
            self.log,
            "{line}  # {secs:.0} s{}",
            if out.status.success() { "" } else { ", failed" }
        )
        .map_err(|e| EvalError::Usage(format!("commands.sh: {e}")))?;
        if !out.status.success() {
            return Err(EvalError::Usage(format!("`{line}` failed ({})", out.status)));
        }
        Ok(String::from_utf8_lossy(&out.stdout).to_string())
    }
}

fn shell_quote(s: &str) -> String {
    if s.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=:,".contains(c)) {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', "'\\''"))
    }
}

fn s(v: impl ToString) -> String {
    v.to_string()
}

fn run_finished(run: &Path, steps: usize) -> bool {
    let Ok(target) = fs::read_link(run.join("checkpoints/last")) else { return false };
    target.to_string_lossy().parse::<usize>().is_ok_and(|n| n >= steps)
}

/// Trains (or resumes) a run unless it already finished.
fn train(r: &mut Runner, run: &Path, steps: usize, args: Vec<String>) -> Result<()> {
    if run_finished(run, steps) {
        return Ok(());
    }
    if run.join("run.json").exists() {
        let stage = args[0].clone();
        r.run(&[stage, s("--resume"), s("--out"), s(run.display())])?;
    } else {
        r.run(&args)?;
    }
    Ok(())
}

/// Runs (or resumes) the grid of `spec` at size `size` under `out`, with the `vip` binary `exe`.
pub fn run_experiment(
    exe: &Path,
    spec: &ExperimentSpec,
    size: &str,
    out: &Path,
    workers: usize,
) -> Result<Vec<CellResult>> {
    let z = spec.sizes.get(size).ok_or_else(|| {
        EvalError::Usage(format!(
            "spec `{}` has no size `{size}` (it has {:?})",
            spec.name,
            spec.sizes.keys().collect::<Vec<_>>()
        ))
    })?;
    fs::create_dir_all(out).map_err(|e| EvalError::io(out, e))?;
    let log = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(out.join("commands.sh"))
        .map_err(|e| EvalError::io(out, e))?;
    let mut r = Runner { exe: exe.to_path_buf(), log };
    let data = out.join("data");
    let w = s(workers);
    let collect = |r: &mut Runner, task: &str, episodes: usize, seed: u64| -> Result<PathBuf> {
        let dir = data.join(task);
        if !dir.join("meta/info.json").exists() {
            r.run(&[
                s("collect"),
                s("--task"),
                s(task),
                s("--episodes"),
                s(episodes),
                s("--seed"),
                s(seed),
                s("--image-size"),
                z.image_size.clone(),
                s("--workers"),
                w.clone(),
                s("--out"),
                s(dir.display()),
            ])?;
        }
        Ok(dir)
    };
    let mut pretrained_runs: BTreeMap<String, PathBuf> = BTreeMap::new();
    if spec.pretrain.contains(&true) {
        // Pre-training corpus: its own seeds, far from the fine-tuning ones.
        let ds = collect(&mut r, &z.pretrain_task, z.pretrain_episodes, 500_000)?;
        // `vip flows` writes this marker last, once every episode has its flows (it skips the
        // episodes done before it was interrupted).
        if !ds.join("flows/complete.json").is_file() {
            r.run(&[
                s("flows"),
                s("--dataset"),
                s(ds.display()),
                s("--tracker"),
                z.flow_tracker.clone(),
            ])?;
        }
        for policy in &spec.policies {
            let preset = z.preset_for(size, policy)?;
            let run = out.join("runs").join(format!("pretrain-{policy}"));
            let mut args = vec![s("pretrain"), s("--dataset"), s(ds.display())];
            args.extend([s("--preset"), preset]);
            args.extend(z.training_flags(z.pretrain_steps, &w, &run));
            train(&mut r, &run, z.pretrain_steps, args)?;
            pretrained_runs.insert(policy.clone(), run);
        }
    }
    let mut results = Vec::new();
    for task in &spec.tasks {
        let ds = collect(&mut r, task, z.finetune_episodes, 0)?;
        for policy in &spec.policies {
            for &pt in &spec.pretrain {
                let tag = format!("{policy}-{}-{task}", if pt { "vip" } else { "scratch" });
                let run = out.join("runs").join(&tag);
                let mut args = vec![s("finetune"), s("--dataset"), s(ds.display())];
                if pt {
                    args.extend([s("--from"), s(pretrained_runs[policy].display())]);
                } else {
                    args.extend([s("--from-scratch"), s("--preset"), z.preset_for(size, policy)?]);
                }
                args.extend(z.training_flags(z.finetune_steps, &w, &run));
                train(&mut r, &run, z.finetune_steps, args)?;
                let _ = r.run(&[s("plot"), s(run.display())]);
                for instruction in &spec.instructions {
                    for perturbation in &spec.perturbations {
                        let dir =
                            out.join("evals").join(format!("{tag}-{instruction}-{perturbation}"));
                        if !dir.join("eval.json").exists() {
                            let mut args = vec![
                                s("eval"),
                                s("--checkpoint"),
                                s(run.display()),
                                s("--task"),
                                s(task),
                                s("--episodes"),
                                s(z.eval_episodes),
                            ];
                            args.extend([
                                s("--instruction"),
                                instruction.clone(),
                                s("--perturb"),
                                perturbation.clone(),
                                s("--workers"),
                                w.clone(),
                            ]);
                            args.extend([
                                s("--video-every"),
                                s(z.eval_episodes.max(1)),
                                s("--out"),
                                s(dir.display()),
                                s("--json"),
                            ]);
                            args.extend(z.eval_args.iter().cloned());
                            r.run(&args)?;
                        }
                        let v: serde_json::Value = serde_json::from_slice(
                            &fs::read(dir.join("eval.json")).map_err(|e| EvalError::io(&dir, e))?,
                        )
                        .map_err(|e| EvalError::Usage(format!("{}: {e}", dir.display())))?;
                        let ci = &v["success_ci95"];
                        results.push(CellResult {
                            policy: policy.clone(),
                            pretrained: pt,
                            task: task.clone(),
                            instruction: instruction.clone(),
                            perturbation: perturbation.clone(),
                            success_rate: v["success_rate"].as_f64().unwrap_or(f64::NAN),
                            ci95: (ci[0].as_f64().unwrap_or(0.0), ci[1].as_f64().unwrap_or(1.0)),
                            episodes: v["episodes"].as_u64().unwrap_or(0) as usize,
                            inference_hz: v["inference_hz"].as_f64().unwrap_or(f64::NAN),
                            paper: (instruction == "crop" && perturbation == "none")
                                .then(|| paper_success(policy, pt, task))
                                .flatten(),
                        });
                    }
                }
            }
        }
    }
    write_report(out, spec, size, &results)?;
    Ok(results)
}
