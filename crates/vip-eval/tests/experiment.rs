//! The shipped experiment specs parse and name presets for every policy and size; a report is
//! written with our numbers beside the paper's and a chart.

use std::path::PathBuf;

use vip_eval::experiment::{paper_success, write_report, CellResult, ExperimentSpec};

fn specs() -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../experiments");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

#[test]
fn shipped_specs_parse_and_are_complete() {
    let all = specs();
    assert!(all.len() >= 5, "{all:?}");
    for path in all {
        let spec =
            ExperimentSpec::from_file(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(spec.sizes.contains_key("cpu"), "{}: no cpu size", path.display());
        if spec.name != "demo" {
            assert!(spec.sizes.contains_key("paper"), "{}: no paper size", path.display());
        }
        for (name, size) in &spec.sizes {
            for p in &spec.policies {
                let preset = size.preset_for(name, p).unwrap_or_else(|e| {
                    panic!("{}: size {name} has no preset for {p}: {e}", path.display())
                });
                assert!(
                    vip_nn::policies::preset(&preset).is_some(),
                    "{}: unknown preset {preset}",
                    path.display()
                );
            }
        }
        for t in &spec.tasks {
            t.parse::<vip_sim::task::TaskKind>().unwrap();
        }
    }
}

#[test]
fn the_paper_size_defaults_to_the_registrys_paper_presets() {
    let size = r#"presets = { act = "act-tiny" }
image_size = "64x48"
finetune_episodes = 1
pretrain_episodes = 1
pretrain_task = "pretrain_mix"
flow_tracker = "klt"
pretrain_steps = 1
finetune_steps = 1
batch_size = 1
lr = 1e-4
eval_episodes = 1
"#;
    let head = r#"name = "x"
title = "t"
policies = ["virt", "act"]
pretrain = [true]
tasks = ["move_box"]
"#;
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.toml");
    std::fs::write(&p, format!("{head}[sizes.paper]\n{size}[sizes.cpu]\n{size}")).unwrap();
    let spec = ExperimentSpec::from_file(&p).unwrap();
    let (paper, cpu) = (&spec.sizes["paper"], &spec.sizes["cpu"]);
    assert_eq!(paper.preset_for("paper", "virt").unwrap(), "virt-s14");
    assert_eq!(paper.preset_for("paper", "act").unwrap(), "act-tiny", "the spec's own wins");
    assert!(cpu.preset_for("cpu", "virt").unwrap_err().to_string().contains("virt"));
}

#[test]
fn bad_specs_are_refused_with_the_file_named() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "name = \"x\"\ntitle = \"t\"\npolicies = []\npretrain = [true]\ntasks = [\"move_box\"]\n[sizes]\n").unwrap();
    let e = ExperimentSpec::from_file(&p).unwrap_err().to_string();
    assert!(e.contains("bad.toml"), "{e}");
    std::fs::write(&p, "nme = 1").unwrap();
    assert!(ExperimentSpec::from_file(&p).unwrap_err().to_string().contains("bad.toml"));
}

#[test]
fn report_puts_our_numbers_beside_the_papers() {
    let spec =
        ExperimentSpec::from_file(&specs().into_iter().find(|p| p.ends_with("main.toml")).unwrap())
            .unwrap();
    let cell = |pt: bool, task: &str, rate: f64| CellResult {
        policy: "virt".into(),
        pretrained: pt,
        task: task.into(),
        instruction: "crop".into(),
        perturbation: "none".into(),
        success_rate: rate,
        ci95: vip_eval::stats::wilson_interval((rate * 50.0) as usize, 50),
        episodes: 50,
        inference_hz: 100.0,
        paper: paper_success("virt", pt, task),
    };
    let results = vec![
        cell(true, "move_box", 0.3),
        cell(false, "move_box", 0.1),
        cell(true, "stack_boxes", 0.0),
    ];
    let dir = tempfile::tempdir().unwrap();
    write_report(dir.path(), &spec, "cpu", &results).unwrap();
    let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(md.contains("| virt | VIP | move_box | crop | none | 0.30 |"), "{md}");
    assert!(md.contains("| 0.92 |") && md.contains("| 0.87 |") && md.contains("| 0.68 |"), "{md}");
    assert!(dir.path().join("success_crop_none.png").exists());
    assert_eq!(paper_success("act", false, "move_box"), None);
}
