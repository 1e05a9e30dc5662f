//! Every shipped experiment spec runs: `vip experiment --size smoke --task move_box` for each of
//! `experiments/*.toml`, so a spec whose flags, rows or presets rot fails here. Each report
//! has one cell per (policy, arm, row, instruction, perturbation) the spec plans for the task,
//! and the cells with a paper number carry it.

mod common;

use std::path::PathBuf;

use common::{run_ok, vip};
use vip_eval::experiment::ExperimentSpec;

#[test]
fn every_spec_runs_its_move_box_column_at_the_smoke_size() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../experiments");
    let specs = ExperimentSpec::files_in(&dir).unwrap();
    assert!(specs.len() >= 7, "{specs:?}");
    let tmp = tempfile::tempdir().unwrap();
    for path in specs {
        let spec = ExperimentSpec::from_file(&path).unwrap();
        let out = tmp.path().join(&spec.name);
        let t0 = std::time::Instant::now();
        run_ok(
            vip()
                .args(["experiment", "--size", "smoke", "--task", "move_box", "--workers", "2"])
                .arg("--spec")
                .arg(&path)
                .arg("--out")
                .arg(&out),
        );
        eprintln!("{}: {:.0} s", spec.name, t0.elapsed().as_secs_f64());
        let results: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
        let cells = results["cells"].as_array().unwrap();
        let rows = spec.rows();
        let planned: usize = rows
            .iter()
            .map(|v| {
                let arms = spec.pretrain.iter().filter(|&&p| v.runs_arm(p)).count();
                spec.policies.len() * arms * v.instructions(&spec).len() * spec.perturbations.len()
            })
            .sum();
        assert_eq!(cells.len(), planned, "{}: {cells:?}", spec.name);
        assert!(cells.iter().all(|c| c["task"] == "move_box" && c["episodes"] == 1));
        let with_paper = cells.iter().filter(|c| c["paper"].is_number()).count();
        let expected = spec.paper_cells().iter().filter(|c| c.task == "move_box").count();
        assert_eq!(with_paper, expected, "{}: paper numbers", spec.name);
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        assert!(md.contains(&spec.title), "{}", spec.name);
    }
}
