//! What a grid reports: one [`CellResult`] per evaluated cell and training seed, the arms
//! pooled over training seeds, VIP − scratch per [`Difference`], and the files
//! `results.json`, `report.md` and the bar charts.

use std::path::Path;

use serde::Serialize;

use super::{paper_success, ExperimentSpec};
use crate::error::{EvalError, Result};
use crate::plot::{bar_chart, BarChart, BarSeries};
use crate::stats::{newcombe_interval, wilson_interval};
use crate::write_whole;

/// One evaluated cell of the grid: (policy, pre-training, task, row, instruction,
/// perturbation, training seed).
#[derive(Debug, Clone, Serialize)]
pub struct CellResult {
    /// Policy kind.
    pub policy: String,
    /// Pre-trained with VIP.
    pub pretrained: bool,
    /// Task.
    pub task: String,
    /// The spec's row ([`super::Variant`]) the cell was trained for; empty for a spec without
    /// rows.
    pub variant: String,
    /// Instruction at inference.
    pub instruction: String,
    /// Perturbation.
    pub perturbation: String,
    /// Seed of the pre-training and fine-tuning runs.
    pub training_seed: u64,
    /// Seed of the first evaluation episode (episode k uses `eval_seed + k`).
    pub eval_seed: u64,
    /// Successful episodes.
    pub successes: usize,
    /// Episodes.
    pub episodes: usize,
    /// Our success rate, `successes / episodes`.
    pub success_rate: f64,
    /// Its 95 % Wilson interval.
    pub ci95: (f64, f64),
    /// Policy calls per second at batch 1.
    pub inference_hz: f64,
    /// The paper's number, where it reports one.
    pub paper: Option<f64>,
}

impl CellResult {
    /// Which cell this is, in the order reports list it: policy, pre-training (the word
    /// `with` when pre-trained, else `without`), row, task, instruction, perturbation.
    pub fn cell(&self, [with, without]: [&'static str; 2]) -> [&str; 6] {
        let pretraining = if self.pretrained { with } else { without };
        let row = if self.variant.is_empty() { "–" } else { &self.variant };
        [&self.policy, pretraining, row, &self.task, &self.instruction, &self.perturbation]
    }

    fn same_arm(&self, o: &CellResult) -> bool {
        self.pretrained == o.pretrained && self.same_comparison(o)
    }

    fn same_comparison(&self, o: &CellResult) -> bool {
        (&self.policy, &self.task, &self.variant, &self.instruction, &self.perturbation)
            == (&o.policy, &o.task, &o.variant, &o.instruction, &o.perturbation)
    }
}

/// One arm of the grid, (policy, pre-training, task, row, instruction, perturbation): its cells of
/// every training seed, pooled.
struct Arm<'a> {
    /// The cells, one per training seed, in the grid's order.
    cells: Vec<&'a CellResult>,
    successes: usize,
    episodes: usize,
}

impl<'a> Arm<'a> {
    /// The arms of `results`, in first-seen order.
    fn all(results: &'a [CellResult]) -> Vec<Arm<'a>> {
        let mut arms: Vec<Arm> = Vec::new();
        for c in results {
            match arms.iter_mut().find(|a| a.cells[0].same_arm(c)) {
                Some(a) => a.cells.push(c),
                None => arms.push(Arm { cells: vec![c], successes: 0, episodes: 0 }),
            }
        }
        for a in &mut arms {
            a.successes = a.cells.iter().map(|c| c.successes).sum();
            a.episodes = a.cells.iter().map(|c| c.episodes).sum();
        }
        arms
    }

    fn first(&self) -> &'a CellResult {
        self.cells[0]
    }

    fn rate(&self) -> f64 {
        self.successes as f64 / self.episodes as f64
    }

    fn ci95(&self) -> (f64, f64) {
        wilson_interval(self.successes, self.episodes)
    }
}

/// VIP − scratch for one (policy, task, row, instruction, perturbation), each arm's successes
/// and episodes summed over its training seeds.
#[derive(Debug, Clone, Serialize)]
pub struct Difference {
    /// Policy kind.
    pub policy: String,
    /// Task.
    pub task: String,
    /// The spec's row; empty for a spec without rows.
    pub variant: String,
    /// Instruction at inference.
    pub instruction: String,
    /// Perturbation.
    pub perturbation: String,
    /// Successes with VIP pre-training, all training seeds.
    pub vip_successes: usize,
    /// Episodes with VIP pre-training, all training seeds.
    pub vip_episodes: usize,
    /// Successes from scratch, all training seeds.
    pub scratch_successes: usize,
    /// Episodes from scratch, all training seeds.
    pub scratch_episodes: usize,
    /// VIP's pooled success rate minus scratch's.
    pub difference: f64,
    /// Its 95 % interval, Newcombe's hybrid score method ([`newcombe_interval`]).
    pub ci95: (f64, f64),
    /// The paper's difference, where it reports both rates.
    pub paper: Option<f64>,
}

/// The paper's VIP − scratch for (policy, task), to its two decimals (Table 1: the crop
/// instruction, no perturbation).
fn paper_difference(policy: &str, task: &str) -> Option<f64> {
    let d =
        paper_success(policy, true, task, "none")? - paper_success(policy, false, task, "none")?;
    Some((d * 100.0).round() / 100.0)
}

/// VIP − scratch wherever `results` has both arms, in the grid's order.
pub fn differences(results: &[CellResult]) -> Vec<Difference> {
    let arms = Arm::all(results);
    let mut out = Vec::new();
    for vip in arms.iter().filter(|a| a.first().pretrained) {
        let c = vip.first();
        let Some(scratch) =
            arms.iter().find(|a| !a.first().pretrained && a.first().same_comparison(c))
        else {
            continue;
        };
        out.push(Difference {
            policy: c.policy.clone(),
            task: c.task.clone(),
            variant: c.variant.clone(),
            instruction: c.instruction.clone(),
            perturbation: c.perturbation.clone(),
            vip_successes: vip.successes,
            vip_episodes: vip.episodes,
            scratch_successes: scratch.successes,
            scratch_episodes: scratch.episodes,
            difference: vip.rate() - scratch.rate(),
            ci95: newcombe_interval(
                vip.successes,
                vip.episodes,
                scratch.successes,
                scratch.episodes,
            ),
            // Table 1 has both arms, for the crop instruction without perturbation and the
            // policies as they are (no row).
            paper: (c.variant.is_empty() && c.instruction == "crop" && c.perturbation == "none")
                .then(|| paper_difference(&c.policy, &c.task))
                .flatten(),
        });
    }
    out
}

/// `results.json`.
#[derive(Serialize)]
struct ResultsFile<'a> {
    /// One per (policy, pre-training, task, row, instruction, perturbation, training seed).
    cells: &'a [CellResult],
    /// VIP − scratch per (policy, task, row, instruction, perturbation), pooled over training
    /// seeds.
    differences: Vec<Difference>,
}

/// Writes `results.json`, `report.md` and one bar chart per (instruction, perturbation).
pub fn write_report(
    out: &Path,
    spec: &ExperimentSpec,
    size: &str,
    results: &[CellResult],
) -> Result<()> {
    let diffs = differences(results);
    let file = ResultsFile { cells: results, differences: diffs.clone() };
    write_whole(out, "results.json", &serde_json::to_string_pretty(&file).expect("serialisable"))?;
    let arms = Arm::all(results);
    let mut md = format!(
        "# {}\n\nSpec `{}`, size `{size}`. Success rates over seeded episodes, pooled over the training seeds of each arm (95 % Wilson interval; the rate of each training seed beside it); the paper's numbers are over 100 trials on its own simulator (Isaac Gym) at full model size.\n\n",
        spec.title, spec.name
    );
    md += "| policy | pre-training | row | task | instruction | perturbation | ours | 95 % CI | successes | per training seed | paper | inference Hz |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n";
    for a in &arms {
        let [policy, pretraining, row, task, instruction, perturbation] =
            a.first().cell(["VIP", "none"]);
        let (lo, hi) = a.ci95();
        let per_seed: Vec<String> =
            a.cells.iter().map(|c| format!("{}: {:.2}", c.training_seed, c.success_rate)).collect();
        let hz = a.cells.iter().map(|c| c.inference_hz).sum::<f64>() / a.cells.len() as f64;
        md += &format!(
            "| {policy} | {pretraining} | {row} | {task} | {instruction} | {perturbation} | {:.2} | {lo:.2}–{hi:.2} | {}/{} | {} | {} | {hz:.0} |\n",
            a.rate(),
            a.successes,
            a.episodes,
            per_seed.join(", "),
            a.first().paper.map_or("–".into(), |p| format!("{p:.2}")),
        );
    }
    if !diffs.is_empty() {
        md += "\n## VIP − scratch\n\nPooled success rates (all training seeds of each arm), their difference with a 95 % interval by Newcombe's hybrid score method (from the two Wilson intervals; the pooled episodes count as independent trials, so variation between training seeds beyond that is not in it: see the per-seed rates above), and the paper's difference.\n\n";
        md += "| policy | row | task | instruction | perturbation | VIP | scratch | VIP − scratch | 95 % CI | paper | CI excludes 0 |\n|---|---|---|---|---|---|---|---|---|---|---|\n";
        for d in &diffs {
            let (lo, hi) = d.ci95;
            let excludes = if lo > 0.0 {
                "yes, above"
            } else if hi < 0.0 {
                "yes, below"
            } else {
                "no"
            };
            md += &format!(
                "| {} | {} | {} | {} | {} | {}/{} | {}/{} | {:+.2} | {lo:+.2} to {hi:+.2} | {} | {excludes} |\n",
                d.policy,
                if d.variant.is_empty() { "–" } else { &d.variant },
                d.task,
                d.instruction,
                d.perturbation,
                d.vip_successes,
                d.vip_episodes,
                d.scratch_successes,
                d.scratch_episodes,
                d.difference,
                d.paper.map_or("–".into(), |p| format!("{p:+.2}")),
            );
        }
    }
    md += "\nCommands: `commands.sh` (every stage as a `vip` command; re-running the experiment skips finished stages).\n";
    let mut combos: Vec<(&str, &str)> =
        arms.iter().map(|a| (&*a.first().instruction, &*a.first().perturbation)).collect();
    combos.sort();
    combos.dedup();
    for (ins, per) in combos {
        let name = format!("success_{ins}_{per}.png");
        let cells: Vec<&Arm> = arms
            .iter()
            .filter(|a| a.first().instruction == ins && a.first().perturbation == per)
            .collect();
        let mut series = Vec::new();
        // One series per (policy, pre-training, row), in first-seen order: arms come task by
        // task, so the same key recurs non-adjacently (dedup alone left one series per arm).
        let mut keys: Vec<(&str, bool, &str)> = Vec::new();
        for a in &cells {
            let c = a.first();
            let k = (&*c.policy, c.pretrained, &*c.variant);
            if !keys.contains(&k) {
                keys.push(k);
            }
        }
        for (policy, pt, row) in keys {
            let mut label = format!("{policy} {}", if pt { "VIP" } else { "scratch" });
            if !row.is_empty() {
                label = format!("{label} {row}");
            }
            let find = |t: &str| {
                cells.iter().find(|a| {
                    let c = a.first();
                    c.task == *t && c.policy == policy && c.pretrained == pt && c.variant == row
                })
            };
            let values = spec.tasks.iter().map(|t| find(t).map(|a| a.rate())).collect();
            let errors = spec.tasks.iter().map(|t| find(t).map(|a| a.ci95())).collect();
            series.push(BarSeries { name: format!("ours: {label}"), values, errors });
            let paper: Vec<Option<f64>> =
                spec.tasks.iter().map(|t| find(t).and_then(|a| a.first().paper)).collect();
            if paper.iter().any(Option::is_some) {
                series.push(BarSeries::new(format!("paper: {label}"), paper));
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
