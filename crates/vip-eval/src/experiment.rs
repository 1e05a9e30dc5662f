//! Experiment grids that mirror the paper's tables: a TOML spec names the policies, pre-training
//! on/off, tasks, instructions and perturbations, and a size preset (`cpu`: what finishes on a
//! laptop-class CPU; `paper`: the paper's sizes, for a GPU). [`run_experiment`] runs every stage
//! as a `vip` subcommand (so `commands.sh` in the output folder replays it), skips what is already
//! done (re-running resumes), and writes `report.md` with our numbers beside the paper's and
//! PNG bar charts.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde::{Deserialize, Serialize};

use crate::error::{EvalError, Result};
use crate::plot::{bar_chart, BarChart, BarSeries};
use crate::write_whole;

/// Sizes of one preset of a spec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SizePreset {
    /// Policy preset per policy kind (e.g. `virt = "virt-tiny"`); a kind the `paper` size
    /// leaves out gets its paper-size preset (`vip_nn::policies::paper_preset`).
    #[serde(default)]
    pub presets: BTreeMap<String, String>,
    /// Camera image size of the collected datasets, WIDTHxHEIGHT.
    pub image_size: String,
    /// Fine-tuning episodes collected per task.
    pub finetune_episodes: usize,
    /// Pre-training episodes collected.
    pub pretrain_episodes: usize,
    /// Simulator scenario of the pre-training corpus.
    pub pretrain_task: String,
    /// Point tracker for the pre-training flows (`sim`, `klt`, `onnx:PATH`).
    pub flow_tracker: String,
    /// Pre-training steps.
    pub pretrain_steps: usize,
    /// Fine-tuning steps.
    pub finetune_steps: usize,
    /// Batch size of both stages.
    pub batch_size: usize,
    /// Peak learning rate of both stages.
    pub lr: f64,
    /// Evaluation episodes per cell.
    pub eval_episodes: usize,
    /// Extra arguments for `vip pretrain` and `vip finetune` (e.g. `["--chunk", "16"]`).
    #[serde(default)]
    pub train_args: Vec<String>,
    /// Extra arguments for `vip eval`.
    #[serde(default)]
    pub eval_args: Vec<String>,
}

/// An experiment spec (`experiments/<name>.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentSpec {
    /// Short name.
    pub name: String,
    /// Title of the report (which paper table it mirrors).
    pub title: String,
    /// Policy kinds (`virt`, `act`, `diffusion`, `convmlp`).
    pub policies: Vec<String>,
    /// Pre-training on and/or off.
    pub pretrain: Vec<bool>,
    /// Tasks.
    pub tasks: Vec<String>,
    /// Inference instructions (`crop`, `future`, `none`).
    #[serde(default = "default_instructions")]
    pub instructions: Vec<String>,
    /// Perturbations (`none`, `brightness`, `noise`, `blur`).
    #[serde(default = "default_perturbations")]
    pub perturbations: Vec<String>,
    /// Size presets by name (`cpu`, `paper`).
    pub sizes: BTreeMap<String, SizePreset>,
}

fn default_instructions() -> Vec<String> {
    vec!["crop".into()]
}
fn default_perturbations() -> Vec<String> {
    vec!["none".into()]
}

impl ExperimentSpec {
    /// Reads a spec file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
        let spec: Self = toml::from_str(&text)
            .map_err(|e| EvalError::Usage(format!("{}: {e}", path.display())))?;
        if spec.policies.is_empty() || spec.tasks.is_empty() || spec.pretrain.is_empty() {
            return Err(EvalError::Usage(format!(
                "{}: policies, tasks and pretrain must not be empty",
                path.display()
            )));
        }
        Ok(spec)
    }
}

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

    /// The policy preset of `policy` at this size, named `size` in its spec: the spec's own,
    /// or for the `paper` size the registry's paper-size preset of that kind.
    pub fn preset_for(&self, size: &str, policy: &str) -> Result<String> {
        if let Some(name) = self.presets.get(policy) {
            return Ok(name.clone());
        }
        match vip_nn::policies::paper_preset(policy) {
            Some(name) if size == "paper" => Ok(name.to_string()),
            _ => Err(EvalError::Usage(format!(
                "size `{size}` names no policy preset for `{policy}`"
            ))),
        }
    }
}

/// The paper's success rate for (policy, pre-trained, task), docs/architecture.md, *Models* (100 trials each).
pub fn paper_success(policy: &str, pretrained: bool, task: &str) -> Option<f64> {
    let row: [f64; 3] = match (policy, pretrained) {
        ("virt", true) => [0.92, 0.74, 0.68],
        ("virt", false) => [0.87, 0.65, 0.54],
        ("act", true) => [0.90, 0.65, 0.58],
        ("diffusion", true) => [0.85, 0.60, 0.56],
        ("convmlp", true) => [0.38, 0.17, 0.11],
        _ => return None,
    };
    let i = ["move_box", "transport_box", "stack_boxes"].iter().position(|t| *t == task)?;
    Some(row[i])
}

/// One evaluated cell of the grid.
#[derive(Debug, Clone, Serialize)]
pub struct CellResult {
    /// Policy kind.
    pub policy: String,
    /// Pre-trained with VIP.
    pub pretrained: bool,
    /// Task.
    pub task: String,
    /// Instruction at inference.
    pub instruction: String,
    /// Perturbation.
    pub perturbation: String,
    /// Our success rate.
    pub success_rate: f64,
    /// Its 95 % Wilson interval.
    pub ci95: (f64, f64),
    /// Episodes.
    pub episodes: usize,
    /// Policy calls per second at batch 1.
    pub inference_hz: f64,
    /// The paper's number, where it reports one.
    pub paper: Option<f64>,
}

impl CellResult {
    /// Which cell this is, in the order reports list it: policy, pre-training (the word
    /// `with` when pre-trained, else `without`), task, instruction, perturbation.
    pub fn cell(&self, [with, without]: [&'static str; 2]) -> [&str; 5] {
        let pretraining = if self.pretrained { with } else { without };
        [&self.policy, pretraining, &self.task, &self.instruction, &self.perturbation]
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

/// Writes `report.md`, `results.json` and one bar chart per (instruction, perturbation).
pub fn write_report(
    out: &Path,
    spec: &ExperimentSpec,
    size: &str,
    results: &[CellResult],
) -> Result<()> {
    let json = serde_json::to_string_pretty(results).expect("serialisable");
    write_whole(out, "results.json", &json)?;
    let mut md = format!(
        "# {}\n\nSpec `{}`, size `{size}`. Success rates over seeded episodes (95 % Wilson interval); the paper's numbers are over 100 trials on its own simulator (Isaac Gym) at full model size.\n\n",
        spec.title, spec.name
    );
    md += "| policy | pre-training | task | instruction | perturbation | ours | 95 % CI | paper | inference Hz |\n|---|---|---|---|---|---|---|---|---|\n";
    for c in results {
        let [policy, pretraining, task, instruction, perturbation] = c.cell(["VIP", "none"]);
        md += &format!(
            "| {policy} | {pretraining} | {task} | {instruction} | {perturbation} | {:.2} | {:.2}–{:.2} | {} | {:.0} |\n",
            c.success_rate,
            c.ci95.0,
            c.ci95.1,
            c.paper.map_or("–".into(), |p| format!("{p:.2}")),
            c.inference_hz
        );
    }
    md += "\nCommands: `commands.sh` (every stage as a `vip` command; re-running the experiment skips finished stages).\n";
    let mut combos: Vec<(String, String)> =
        results.iter().map(|c| (c.instruction.clone(), c.perturbation.clone())).collect();
    combos.dedup();
    combos.sort();
    combos.dedup();
    for (ins, per) in combos {
        let name = format!("success_{ins}_{per}.png");
        let cells: Vec<&CellResult> =
            results.iter().filter(|c| c.instruction == ins && c.perturbation == per).collect();
        let mut series = Vec::new();
        // One series per (policy, pre-training), in first-seen order: cells come task by task,
        // so the same key recurs non-adjacently (dedup alone left one series per cell).
        let mut keys: Vec<(String, bool)> = Vec::new();
        for c in &cells {
            let k = (c.policy.clone(), c.pretrained);
            if !keys.contains(&k) {
                keys.push(k);
            }
        }
        for (policy, pt) in keys {
            let label = format!("{policy} {}", if pt { "VIP" } else { "scratch" });
            let find = |t: &str| {
                cells.iter().find(|c| c.task == *t && c.policy == policy && c.pretrained == pt)
            };
            let values = spec.tasks.iter().map(|t| find(t).map(|c| c.success_rate)).collect();
            let errors = spec.tasks.iter().map(|t| find(t).map(|c| c.ci95)).collect();
            series.push(BarSeries { name: format!("ours: {label}"), values, errors });
            if ins == "crop"
                && per == "none"
                && spec.tasks.iter().any(|t| paper_success(&policy, pt, t).is_some())
            {
                let values = spec.tasks.iter().map(|t| paper_success(&policy, pt, t)).collect();
                series.push(BarSeries::new(format!("paper: {label}"), values));
            }
        }
        let mut chart = BarChart::new(
            format!("{} — instruction {ins}, perturbation {per}", spec.title),
            "success rate".to_string(),
            spec.tasks.clone(),
        );
        chart.series = series;
        chart.y_max = Some(1.0);
        bar_chart(&out.join(&name), &chart)
            .map_err(|e| EvalError::Usage(format!("{name}: {e}")))?;
        md += &format!("\n![{ins} / {per}]({name})\n");
    }
    write_whole(out, "report.md", &md)
}
