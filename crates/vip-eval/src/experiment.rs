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
pub use spec::{ExperimentSpec, SizePreset, TaskSettings};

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
