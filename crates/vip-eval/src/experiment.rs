//! Experiment grids that mirror the paper's tables: a TOML spec names the policies, pre-training
//! on/off, tasks, instructions and perturbations, and a size preset (`cpu`: what finishes on a
//! laptop-class CPU; `paper`: the paper's sizes, for a GPU). [`run_experiment`] runs every stage
//! as a `vip` subcommand (so `commands.sh` in the output folder replays it), skips what is already
//! done (re-running resumes), and writes `report.md` with our numbers beside the paper's and
//! PNG bar charts. Each arm trains one run per training seed (`seeds` in the size preset); the
//! report pools an arm's seeds and gives VIP − scratch with a 95 % interval
//! ([`Difference`]).

mod report;
mod run;
mod spec;

pub use report::{differences, write_report, CellResult, Difference};
pub use run::run_experiment;
pub use spec::{ExperimentSpec, PaperCell, SizePreset, TaskSettings, Variant};

/// The paper's success rate for (policy, pre-trained, task) with the crop instruction under
/// `perturbation`: Table 1 without one, Table 5 (VIRT with VIP) with `brightness`, `blur` or
/// `noise`; 100 trials each (docs/architecture.md, *Models*).
pub fn paper_success(
    policy: &str,
    pretrained: bool,
    task: &str,
    perturbation: &str,
) -> Option<f64> {
    let row: [f64; 3] = match (policy, pretrained, perturbation) {
        ("virt", true, "none") => [0.92, 0.74, 0.68],
        ("virt", false, "none") => [0.87, 0.65, 0.54],
        ("act", true, "none") => [0.90, 0.65, 0.58],
        ("act", false, "none") => [0.84, 0.61, 0.47],
        ("diffusion", true, "none") => [0.85, 0.60, 0.56],
        ("diffusion", false, "none") => [0.72, 0.51, 0.43],
        ("convmlp", true, "none") => [0.38, 0.17, 0.11],
        ("convmlp", false, "none") => [0.24, 0.12, 0.03],
        ("virt", true, "brightness") => [0.86, 0.67, 0.60],
        ("virt", true, "blur") => [0.88, 0.71, 0.65],
        ("virt", true, "noise") => [0.75, 0.64, 0.52],
        _ => return None,
    };
    let i = ["move_box", "transport_box", "stack_boxes"].iter().position(|t| *t == task)?;
    Some(row[i])
}

/// The paper's number for the cell (policy, pre-trained, task, row, instruction, perturbation):
/// a named row's own (its table reports no perturbations), else Table 1's or Table 5's for the
/// crop instruction; only for the instruction the row is reported with (its own, or the crop).
pub fn paper_number(
    policy: &str,
    pretrained: bool,
    task: &str,
    row: &Variant,
    instruction: &str,
    perturbation: &str,
) -> Option<f64> {
    if instruction != row.instruction.as_deref().unwrap_or("crop") {
        return None;
    }
    if !row.name.is_empty() {
        let own = row.runs_arm(pretrained) && perturbation == "none";
        return own.then(|| row.paper.get(task).copied()).flatten();
    }
    paper_success(policy, pretrained, task, perturbation)
}
