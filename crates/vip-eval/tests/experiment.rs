//! The shipped experiment specs parse and name presets for every policy and size, and together
//! set a paper number beside every simulated cell they cover; training seeds parse (one seed
//! when absent); rows (variants) are checked; a report is written with our numbers beside the
//! paper's, VIP − scratch with its interval, and a chart.

use std::path::PathBuf;

use vip_eval::experiment::{paper_success, write_report, CellResult, ExperimentSpec};
use vip_eval::stats::{newcombe_interval, wilson_interval};

fn specs() -> Vec<PathBuf> {
    ExperimentSpec::files_in(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../experiments"))
        .unwrap()
}

#[test]
fn shipped_specs_parse_and_are_complete() {
    let all = specs();
    assert!(all.len() >= 5, "{all:?}");
    for path in all {
        let spec =
            ExperimentSpec::from_file(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(spec.sizes.contains_key("cpu"), "{}: no cpu size", path.display());
        assert!(spec.sizes.contains_key("smoke"), "{}: no smoke size", path.display());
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
        // A spec with a row that compares pre-training on and off can see a difference at the
        // cpu size: at least three training seeds and 200 episodes per arm and task.
        let compares = spec.rows().iter().any(|v| {
            spec.pretrain.iter().any(|&p| v.runs_arm(p)) && v.runs_arm(true) && v.runs_arm(false)
        });
        if spec.pretrain.contains(&true) && spec.pretrain.contains(&false) && compares {
            let cpu = &spec.sizes["cpu"];
            assert!(cpu.seeds.len() >= 3, "{}: seeds {:?}", path.display(), cpu.seeds);
            let per_arm = cpu.seeds.len() * cpu.eval_episodes;
            assert!(per_arm >= 200, "{}: {per_arm} episodes per arm", path.display());
        }
    }
}

/// The paper's simulated cells the shipped specs set a number beside, by table: Table 1 (4
/// policies x 2 arms x 3 tasks), Table 2 (the F, S and F+S rows of its 5; no text or world-model
/// instruction yet), Table 3 (its 4 rows), Table 4 (its 6 rows), Table 5 (4 perturbations,
/// none included). 75 of the paper's 81.
#[test]
fn the_shipped_specs_cover_the_papers_simulated_cells() {
    let mut per_spec = std::collections::BTreeMap::new();
    for path in specs() {
        let spec = ExperimentSpec::from_file(&path).unwrap();
        let cells = spec.paper_cells();
        // Every paper number is the table's: none is set twice within a spec.
        for (i, a) in cells.iter().enumerate() {
            for b in &cells[i + 1..] {
                let key = |c: &vip_eval::experiment::PaperCell| {
                    (
                        c.policy.clone(),
                        c.pretrained,
                        c.variant.clone(),
                        c.task.clone(),
                        c.instruction.clone(),
                        c.perturbation.clone(),
                    )
                };
                assert_ne!(key(a), key(b), "{}", path.display());
            }
        }
        per_spec.insert(spec.name.clone(), cells);
    }
    let count = |name: &str| per_spec[name].len();
    assert_eq!(count("baselines"), 24, "Table 1");
    assert_eq!(count("instructions"), 15, "Table 2");
    assert_eq!(count("ablation"), 12, "Table 3");
    assert_eq!(count("scaling"), 18, "Table 4");
    assert_eq!(count("robustness"), 12, "Table 5");
    let noise =
        per_spec["robustness"].iter().find(|c| c.perturbation == "noise" && c.task == "move_box");
    assert_eq!(noise.map(|c| c.paper), Some(0.75));
    let fine10 = per_spec["scaling"]
        .iter()
        .find(|c| c.variant == "pre100-fine10" && c.task == "stack_boxes")
        .unwrap();
    assert_eq!((fine10.paper, fine10.pretrained), (0.06, true));
    let scratch = per_spec["scaling"].iter().find(|c| !c.pretrained).unwrap();
    assert_eq!(scratch.variant, "pre0-fine100");
    // The oracle future frame is not the paper's world-model future: no number beside it.
    assert!(per_spec["instructions"].iter().all(|c| c.instruction != "future-oracle"));
    let future = per_spec["instructions"]
        .iter()
        .find(|c| c.instruction == "future" && c.task == "stack_boxes")
        .unwrap();
    assert_eq!((future.variant.as_str(), future.paper), ("F+S-future", 0.54));
    let text = per_spec["instructions"].iter().find(|c| c.instruction == "text").unwrap();
    assert_eq!(
        (text.variant.as_str(), text.task.as_str(), text.paper),
        ("F+S-text", "move_box", 0.85)
    );
}

#[test]
fn rows_are_checked_and_train_only_their_arm() {
    let row = |body: &str| format!("{HEAD}[[variants]]\n{body}\n[sizes.cpu]\n{SIZE}");
    let spec =
        spec_from(&row("name = \"a+b\"\npretrain = true\npaper = { move_box = 0.5 }")).unwrap();
    let cells = spec.paper_cells();
    assert_eq!(cells.len(), 2, "virt and act, the one task: {cells:?}");
    assert!(cells.iter().all(|c| c.variant == "a+b" && c.paper == 0.5 && c.pretrained));
    for (bad, says) in [
        ("name = \"../x\"", "variant name"),
        ("name = \"\"", "variant name"),
        ("name = \"a\"\npretrain = false", "arm"),
        ("name = \"a\"\npaper = { move_box = 0.5 }", "set `pretrain`"),
        ("name = \"a\"\npretrain = true\npaper = { stack_boxes = 0.5 }", "stack_boxes"),
    ] {
        let e = spec_from(&row(bad)).unwrap_err().to_string();
        assert!(e.contains("x.toml") && e.contains(says), "{bad}: {e}");
    }
    let twice = format!(
        "{HEAD}[[variants]]\nname = \"a\"\n[[variants]]\nname = \"a\"\n[sizes.cpu]\n{SIZE}"
    );
    assert!(spec_from(&twice).unwrap_err().to_string().contains("twice"));
}

const SIZE: &str = r#"presets = { act = "act-tiny" }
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

const HEAD: &str = r#"name = "x"
title = "t"
policies = ["virt", "act"]
pretrain = [true]
tasks = ["move_box"]
"#;

/// Writes `text` as a spec file and reads it.
fn spec_from(text: &str) -> vip_eval::Result<ExperimentSpec> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.toml");
    std::fs::write(&p, text).unwrap();
    ExperimentSpec::from_file(&p)
}

#[test]
fn the_paper_size_defaults_to_the_registrys_paper_presets() {
    let spec = spec_from(&format!("{HEAD}[sizes.paper]\n{SIZE}[sizes.cpu]\n{SIZE}")).unwrap();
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
fn training_seeds_parse_one_seed_when_absent() {
    let old = spec_from(&format!("{HEAD}[sizes.cpu]\n{SIZE}")).unwrap();
    assert_eq!(old.sizes["cpu"].seeds, [0], "a spec from before training seeds trains one");
    let spec = spec_from(&format!("{HEAD}[sizes.cpu]\nseeds = [0, 1, 2]\n{SIZE}")).unwrap();
    let cpu = &spec.sizes["cpu"];
    assert_eq!(cpu.seeds, [0, 1, 2]);
    // Seed 0 keeps `vip eval`'s default scenes; each other seed gets its own, after them.
    let first: Vec<_> = cpu.seeds.iter().map(|&s| cpu.eval_seed(s).unwrap()).collect();
    assert_eq!(first, [100_000, 100_001, 100_002]);
    for (bad, says) in [
        ("seeds = []", "seeds"),
        ("seeds = [1, 1]", "seeds"),
        ("seeds = [1000000]", "pre-training"),
        ("train_args = [\"--seed\", \"3\"]", "--seed"),
        ("eval_args = [\"--episodes=5\"]", "--episodes"),
    ] {
        let e = spec_from(&format!("{HEAD}[sizes.cpu]\n{bad}\n{SIZE}")).unwrap_err().to_string();
        assert!(e.contains("x.toml") && e.contains("`cpu`") && e.contains(says), "{bad}: {e}");
    }
}

#[test]
fn a_task_can_have_its_own_episodes_steps_image_size_and_flags() {
    let task = "[sizes.cpu.tasks.move_box]\nfinetune_episodes = 7\nimage_size = \"112x84\"\nfinetune_steps = 9\ntrain_args = [\"--image-size\", \"84x56\"]\n";
    let size = format!("{SIZE}train_args = [\"--chunk\", \"4\", \"--image-size\", \"56x42\"]\n");
    let spec = spec_from(&format!("{HEAD}[sizes.cpu]\n{size}{task}")).unwrap();
    let cpu = &spec.sizes["cpu"];
    assert_eq!(cpu.finetune_episodes_for("move_box"), 7);
    assert_eq!(cpu.finetune_steps_for("move_box"), 9);
    assert_eq!(cpu.image_size_for("move_box"), "112x84");
    assert_eq!(cpu.finetune_args_for("move_box"), ["--chunk", "4", "--image-size", "84x56"]);
    assert_eq!(
        cpu.finetune_steps_for("stack_boxes"),
        1,
        "a task without settings keeps the size's"
    );
    let other = task.replace("move_box", "stack_boxes");
    let e = spec_from(&format!("{HEAD}[sizes.cpu]\n{SIZE}{other}")).unwrap_err().to_string();
    assert!(e.contains("x.toml") && e.contains("tasks.stack_boxes"), "{e}");
}

fn cell(pretrained: bool, task: &str, training_seed: u64, successes: usize) -> CellResult {
    CellResult {
        policy: "virt".into(),
        pretrained,
        task: task.into(),
        variant: String::new(),
        instruction: "crop".into(),
        perturbation: "none".into(),
        training_seed,
        eval_seed: 100_000 + 50 * training_seed,
        successes,
        episodes: 50,
        success_rate: successes as f64 / 50.0,
        ci95: wilson_interval(successes, 50),
        inference_hz: 100.0,
        paper: paper_success("virt", pretrained, task, "none"),
    }
}

#[test]
fn report_puts_our_numbers_beside_the_papers() {
    let spec =
        ExperimentSpec::from_file(&specs().into_iter().find(|p| p.ends_with("main.toml")).unwrap())
            .unwrap();
    let results = vec![
        cell(true, "move_box", 0, 15),
        cell(true, "move_box", 1, 16),
        cell(false, "move_box", 0, 5),
        cell(false, "move_box", 1, 9),
        cell(true, "stack_boxes", 0, 0),
    ];
    let dir = tempfile::tempdir().unwrap();
    write_report(dir.path(), &spec, "cpu", &results).unwrap();
    let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    // An arm pooled over its training seeds, each seed's rate beside it.
    assert!(md.contains("| virt | VIP | – | move_box | crop | none | 0.31 | "), "{md}");
    assert!(md.contains("| 31/100 | 0: 0.30, 1: 0.32 | 0.92 |"), "{md}");
    assert!(md.contains("| 14/100 | 0: 0.10, 1: 0.18 | 0.87 |"), "{md}");
    assert!(md.contains("| 0/50 | 0: 0.00 | 0.68 |"), "{md}");
    let (lo, hi) = newcombe_interval(31, 100, 14, 100);
    let row = format!("| virt | – | move_box | crop | none | 31/100 | 14/100 | +0.17 | {lo:+.2} to {hi:+.2} | +0.05 | yes, above |");
    assert!(md.contains("## VIP − scratch") && md.contains(&row), "{row}\n{md}");
    assert!(
        !md.contains("| virt | – | stack_boxes | crop |"),
        "no scratch arm, no difference: {md}"
    );
    assert!(dir.path().join("success_crop_none.png").exists());
    assert_eq!(paper_success("act", false, "move_box", "none"), Some(0.84));
    assert_eq!(paper_success("act", true, "move_box", "noise"), None, "Table 5 is VIRT's");

    // results.json: every (cell, training seed) with its counts, and the differences apart.
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("results.json")).unwrap()).unwrap();
    let cells = json["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 5);
    assert_eq!(cells[1]["training_seed"], 1);
    assert_eq!(cells[1]["successes"], 16);
    assert_eq!(cells[1]["episodes"], 50);
    assert_eq!(cells[1]["eval_seed"], 100_050);
    assert_eq!(cells[1]["paper"], 0.92);
    let diffs = json["differences"].as_array().unwrap();
    assert_eq!(diffs.len(), 1, "{diffs:?}");
    let d = &diffs[0];
    assert_eq!((d["task"].as_str(), d["instruction"].as_str()), (Some("move_box"), Some("crop")));
    assert_eq!((d["vip_successes"].as_u64(), d["vip_episodes"].as_u64()), (Some(31), Some(100)));
    assert_eq!(
        (d["scratch_successes"].as_u64(), d["scratch_episodes"].as_u64()),
        (Some(14), Some(100))
    );
    assert!((d["difference"].as_f64().unwrap() - 0.17).abs() < 1e-12);
    assert_eq!(d["ci95"][0].as_f64().unwrap(), lo);
    assert_eq!(d["ci95"][1].as_f64().unwrap(), hi);
    assert_eq!(d["paper"], 0.05, "the paper's 0.92 − 0.87 to its two decimals");
}
