//! Running a grid: every stage as a `vip` command, logged to `commands.sh`, skipped when its
//! output is already there.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use super::report::{write_report, CellResult};
use super::spec::{replace_flags, without_flags, PRETRAIN_DATA_SEED};
use super::{paper_number, ExperimentSpec, SizePreset, Variant};
use crate::error::{EvalError, Result};

impl SizePreset {
    /// The flags `vip pretrain` and `vip finetune` share at this size: steps, batch, learning
    /// rate, seed, workers, the run folder, then the spec's extra training arguments.
    fn training_flags(
        &self,
        steps: usize,
        seed: u64,
        workers: &str,
        run: &Path,
        extra: Vec<String>,
    ) -> Vec<String> {
        let mut args = vec![s("--steps"), s(steps), s("--batch-size"), s(self.batch_size)];
        args.extend([s("--lr"), s(self.lr), s("--seed"), s(seed), s("--workers"), s(workers)]);
        args.extend([s("--out"), s(run.display())]);
        args.extend(extra);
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
    // `vip collect` on a finished dataset with the same settings has nothing to do, and refuses
    // one collected with other settings (a changed spec), so it always runs.
    let collect = |r: &mut Runner, task: &str, episodes: usize, seed: u64| -> Result<PathBuf> {
        let dir = data.join(task);
        let size =
            if task == z.pretrain_task { z.image_size.clone() } else { z.image_size_for(task) };
        r.run(&[
            s("collect"),
            s("--task"),
            s(task),
            s("--episodes"),
            s(episodes),
            s("--seed"),
            s(seed),
            s("--image-size"),
            size,
            s("--workers"),
            w.clone(),
            s("--out"),
            s(dir.display()),
        ])?;
        Ok(dir)
    };
    let rows = spec.rows();
    // Pre-training runs by (policy, seed, the row's pre-training arguments and the flags it
    // leaves out): rows that pre-train alike share them.
    type Key<'a> = (&'a str, u64, Vec<String>, Vec<String>);
    let pretraining = |v: &Variant| (v.pretrain_args.clone(), v.without_args.clone());
    let mut pretrained_runs: BTreeMap<Key, PathBuf> = BTreeMap::new();
    if spec.pretrain.contains(&true) && rows.iter().any(|v| v.runs_arm(true)) {
        // Pre-training corpus: its own seeds, far from the fine-tuning ones.
        let ds = collect(&mut r, &z.pretrain_task, z.pretrain_episodes, PRETRAIN_DATA_SEED)?;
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
            for v in rows.iter().filter(|v| v.runs_arm(true)) {
                for &seed in &z.seeds {
                    let (args, without) = pretraining(v);
                    let key = (policy.as_str(), seed, args, without);
                    if pretrained_runs.contains_key(&key) {
                        continue;
                    }
                    // The first row with these arguments names the run; none: the plain name.
                    let name = if key.2.is_empty() && key.3.is_empty() {
                        format!("pretrain-{policy}")
                    } else {
                        format!("pretrain-{policy}-{}", v.name)
                    };
                    let run = out.join("runs").join(seeded(name, seed));
                    let mut args = vec![s("pretrain"), s("--dataset"), s(ds.display())];
                    args.extend([s("--preset"), preset.clone()]);
                    let base = without_flags(&z.train_args, &v.without_args);
                    let extra = replace_flags(&base, &v.pretrain_args);
                    args.extend(z.training_flags(z.pretrain_steps, seed, &w, &run, extra));
                    train(&mut r, &run, z.pretrain_steps, args)?;
                    pretrained_runs.insert(key, run);
                }
            }
        }
    }
    // Both arms of every policy and row, and every (instruction, perturbation) of a fine-tuned
    // run.
    let arms: Vec<(&str, bool)> = spec
        .policies
        .iter()
        .flat_map(|p| spec.pretrain.iter().map(move |&pt| (&**p, pt)))
        .collect();
    let mut results = Vec::new();
    for task in &spec.tasks {
        let ds = collect(&mut r, task, z.finetune_episodes_for(task), 0)?;
        let steps = z.finetune_steps_for(task);
        // The world model of the `future` cells: one per task, on its fine-tuning dataset.
        let world_model = out.join("runs").join(format!("worldmodel-{task}"));
        let predicts = rows.iter().any(|v| v.instructions(spec).contains(&"future"));
        if predicts && !world_model.join("run.json").is_file() {
            let mut args = vec![s("worldmodel"), s("train"), s("--dataset"), s(ds.display())];
            args.extend([s("--out"), s(world_model.display())]);
            args.extend(z.worldmodel_args.iter().cloned());
            r.run(&args)?;
        }
        for v in &rows {
            let instructions = v.instructions(spec);
            for &(policy, pt) in arms.iter().filter(|(_, pt)| v.runs_arm(*pt)) {
                for &seed in &z.seeds {
                    let arm = if pt { "vip" } else { "scratch" };
                    let mut tag = format!("{policy}-{arm}-{task}");
                    if !v.name.is_empty() {
                        tag = format!("{tag}-{}", v.name);
                    }
                    let tag = seeded(tag, seed);
                    let run = out.join("runs").join(&tag);
                    let mut args = vec![s("finetune"), s("--dataset"), s(ds.display())];
                    if pt {
                        let (pre, without) = pretraining(v);
                        let key = (policy, seed, pre, without);
                        args.extend([s("--from"), s(pretrained_runs[&key].display())]);
                    } else {
                        let preset = z.preset_for(size, policy)?;
                        args.extend([s("--from-scratch"), s("--preset"), preset]);
                    }
                    let base = without_flags(&z.finetune_args_for(task), &v.without_args);
                    let mut extra = replace_flags(&base, &v.finetune_args);
                    if let Some(i) = v.finetune_instruction() {
                        extra = replace_flags(&extra, &[s("--instruction"), s(i)]);
                    }
                    args.extend(z.training_flags(steps, seed, &w, &run, extra));
                    train(&mut r, &run, steps, args)?;
                    let _ = r.run(&[s("plot"), s(run.display())]);
                    for &instruction in &instructions {
                        for perturbation in &spec.perturbations {
                            let cell = Cell {
                                policy,
                                pretrained: pt,
                                task,
                                variant: v,
                                instruction,
                                perturbation,
                                seed,
                            };
                            let dir = out
                                .join("evals")
                                .join(format!("{tag}-{instruction}-{perturbation}"));
                            let wm = (instruction == "future").then_some(world_model.as_path());
                            results.push(evaluate(&mut r, z, &cell, &run, &dir, &w, wm)?);
                        }
                    }
                }
            }
        }
    }
    write_report(out, spec, size, &results)?;
    Ok(results)
}

/// The name of a run or evaluation folder of training seed `seed`: `name` itself for seed 0
/// (the folders of an experiment from before training seeds keep resuming), else
/// `name-seed<seed>`.
fn seeded(name: String, seed: u64) -> String {
    if seed == 0 {
        name
    } else {
        format!("{name}-seed{seed}")
    }
}

/// Which cell of the grid.
struct Cell<'a> {
    policy: &'a str,
    pretrained: bool,
    task: &'a str,
    variant: &'a Variant,
    instruction: &'a str,
    perturbation: &'a str,
    seed: u64,
}

/// Evaluates the run `run` into `dir` unless `dir/eval.json` already holds this cell's
/// episodes (the same count and first seed: a spec whose `eval_episodes` changed evaluates
/// again), and reads the result.
fn evaluate(
    r: &mut Runner,
    z: &SizePreset,
    c: &Cell,
    run: &Path,
    dir: &Path,
    workers: &str,
    world_model: Option<&Path>,
) -> Result<CellResult> {
    let eval_seed = z.eval_seed(c.seed).expect("checked by ExperimentSpec::from_file");
    let read = || -> Result<serde_json::Value> {
        let bytes = fs::read(dir.join("eval.json")).map_err(|e| EvalError::io(dir, e))?;
        serde_json::from_slice(&bytes)
            .map_err(|e| EvalError::Usage(format!("{}: {e}", dir.display())))
    };
    let done = |v: &serde_json::Value| {
        v["episodes"].as_u64() == Some(z.eval_episodes as u64)
            && v["seed"].as_u64() == Some(eval_seed)
    };
    if !dir.join("eval.json").exists() || !done(&read()?) {
        let mut args = vec![s("eval"), s("--checkpoint"), s(run.display()), s("--task"), s(c.task)];
        args.extend([s("--episodes"), s(z.eval_episodes), s("--seed"), s(eval_seed)]);
        args.extend([s("--instruction"), s(c.instruction), s("--perturb"), s(c.perturbation)]);
        args.extend([s("--workers"), s(workers), s("--video-every"), s(z.eval_episodes.max(1))]);
        args.extend([s("--out"), s(dir.display()), s("--json")]);
        if let Some(wm) = world_model {
            args.extend([s("--world-model"), s(wm.display())]);
        }
        args.extend(z.eval_args.iter().cloned());
        r.run(&args)?;
    }
    let v = read()?;
    let ci = &v["success_ci95"];
    Ok(CellResult {
        policy: s(c.policy),
        pretrained: c.pretrained,
        task: s(c.task),
        variant: c.variant.name.clone(),
        instruction: s(c.instruction),
        perturbation: s(c.perturbation),
        training_seed: c.seed,
        eval_seed,
        successes: v["successes"].as_u64().unwrap_or(0) as usize,
        episodes: v["episodes"].as_u64().unwrap_or(0) as usize,
        success_rate: v["success_rate"].as_f64().unwrap_or(f64::NAN),
        ci95: (ci[0].as_f64().unwrap_or(0.0), ci[1].as_f64().unwrap_or(1.0)),
        inference_hz: v["inference_hz"].as_f64().unwrap_or(f64::NAN),
        paper: paper_number(
            c.policy,
            c.pretrained,
            c.task,
            c.variant,
            c.instruction,
            c.perturbation,
        ),
    })
}
