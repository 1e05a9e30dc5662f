//! What a grid reports: one [`CellResult`] per evaluated cell, `results.json`, `report.md`
//! and the bar charts.

use std::path::Path;

use serde::Serialize;

use super::{paper_success, ExperimentSpec};
use crate::error::{EvalError, Result};
use crate::plot::{bar_chart, BarChart, BarSeries};
use crate::write_whole;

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
