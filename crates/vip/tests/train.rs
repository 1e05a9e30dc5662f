//! End to end through the binary: collect a few episodes, extract flows, pre-train and
//! fine-tune a tiny VIRT, resume, recover from what a crash during a checkpoint write leaves.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{collect_move_box, finetune_tiny, losses, run_ok, vip};
use vip_nn::checkpoint;

/// A 3-episode move_box dataset at 64x48 with KLT flows of two cameras, made once per test binary.
fn dataset() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &DIR.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let ds = tmp.path().join("ds");
        collect_move_box(3, &ds);
        run_ok(
            vip()
                .args(["flows", "--tracker", "klt", "--cameras", "front,left", "--dataset"])
                .arg(&ds),
        );
        (tmp, ds)
    })
    .1
}

fn mean(v: &[(u64, f64)]) -> f64 {
    v.iter().map(|x| x.1).sum::<f64>() / v.len() as f64
}

const TINY: [&str; 10] = [
    "--steps",
    "40",
    "--batch-size",
    "8",
    "--checkpoint-every",
    "10",
    "--log-every",
    "1",
    "--lr",
    "1e-3",
];

#[test]
fn pretrain_resume_and_finetune_learn_and_resume_exactly() {
    let ds = dataset();
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, ft) = (tmp.path().join("a"), tmp.path().join("b"), tmp.path().join("ft"));

    run_ok(vip().arg("pretrain").arg("--dataset").arg(ds).arg("--out").arg(&a).args(TINY));
    let la = losses(&a);
    assert_eq!(la.len(), 40);
    assert!(mean(&la[30..]) < mean(&la[..10]), "pre-training loss did not go down: {la:?}");

    // Same run stopped after 20 steps, then resumed: identical losses.
    run_ok(
        vip()
            .arg("pretrain")
            .arg("--dataset")
            .arg(ds)
            .arg("--out")
            .arg(&b)
            .args(TINY)
            .args(["--stop-after", "20"]),
    );
    assert_eq!(losses(&b).len(), 20);
    run_ok(vip().args(["pretrain", "--resume", "--out"]).arg(&b));
    assert_eq!(losses(&b), la, "resumed run differs from the uninterrupted one");

    // Fine-tune from it with the target crop; it learns and its checkpoint carries what eval needs.
    run_ok(
        vip()
            .arg("finetune")
            .arg("--dataset")
            .arg(ds)
            .arg("--from")
            .arg(&a)
            .arg("--out")
            .arg(&ft)
            .args(TINY),
    );
    let lf = losses(&ft);
    assert!(mean(&lf[30..]) < mean(&lf[..10]), "fine-tuning loss did not go down: {lf:?}");
    let ck = checkpoint::load(
        &ft.join("checkpoints/last/model.safetensors"),
        &burn::prelude::Device::flex(),
    )
    .unwrap();
    let spec = ck.spec.expect("data spec saved");
    assert_eq!(spec.task.as_deref(), Some("move_box"));
    assert_eq!(spec.instruction, checkpoint::InstructionMode::Crop);
    assert_eq!(spec.cameras, ["observation.images.front", "observation.images.left"]);

    // A fresh run folder is never overwritten.
    let out = vip().arg("pretrain").arg("--dataset").arg(ds).arg("--out").arg(&a).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--resume"));
}

#[test]
fn a_crash_while_writing_a_checkpoint_leaves_the_previous_one_as_last() {
    // What a kill in the middle of a checkpoint write leaves (tests/kill.rs kills real runs at
    // random points): the step-20 checkpoint published but `last` not yet moved, and the step-30
    // one half-written in its partial folder.
    let ds = dataset();
    let tmp = tempfile::tempdir().unwrap();
    let (run, reference) = (tmp.path().join("run"), tmp.path().join("reference"));
    let pretrain = |out: &Path| {
        let mut cmd = vip();
        cmd.arg("pretrain").arg("--dataset").arg(ds).arg("--out").arg(out).args(TINY);
        cmd
    };
    run_ok(&mut pretrain(&reference));
    run_ok(pretrain(&run).args(["--stop-after", "10"]));
    let ckpts = run.join("checkpoints");
    let copy = |from: &Path, to: &Path| {
        std::fs::create_dir_all(to.join("training_state")).unwrap();
        for f in ["model.safetensors", "training_state/state.json"] {
            std::fs::copy(from.join(f), to.join(f)).unwrap();
        }
    };
    copy(&ckpts.join("000010"), &ckpts.join("000020"));
    copy(&ckpts.join("000010"), &ckpts.join(".000030.partial"));
    let model = ckpts.join(".000030.partial/model.safetensors");
    let half = std::fs::read(&model).unwrap();
    std::fs::write(&model, &half[..half.len() / 2]).unwrap();
    assert_eq!(std::fs::read_link(ckpts.join("last")).unwrap(), PathBuf::from("000010"));
    checkpoint::load(&ckpts.join("last/model.safetensors"), &burn::prelude::Device::flex())
        .expect("previous last loads");
    // Resuming cleans the partial write, continues from `last` and ends as the uninterrupted run.
    run_ok(vip().args(["pretrain", "--resume", "--out"]).arg(&run));
    assert!(!ckpts.join(".000030.partial").exists());
    assert_eq!(std::fs::read_link(ckpts.join("last")).unwrap(), PathBuf::from("000040"));
    assert_eq!(losses(&run), losses(&reference));
    let weights = |r: &Path| std::fs::read(r.join("checkpoints/last/model.safetensors")).unwrap();
    assert!(weights(&run) == weights(&reference), "the resumed run's weights differ");
}

#[test]
fn flow_masking_follows_alpha_n() {
    use vip_train::data::TrainData;
    use vip_train::{Stage, TrainConfig};
    let config =
        TrainConfig { stage: Stage::Pretrain, steps: 100, batch_size: 16, ..Default::default() };
    let io = vip_nn::policies::preset("virt-tiny").unwrap().io().clone();
    let data = TrainData::open(&[dataset().to_path_buf()], &config, &io, 3, None).unwrap();
    let samples: Vec<usize> = (0..data.len().min(16)).collect();
    for (step, alpha) in [(0, 0.0), (50, 0.625), (80, 1.0), (100, 1.0)] {
        let b = data.assemble(step, &samples).unwrap();
        let (kept, total) = b.flows_kept;
        assert!(total > 0, "the fixture has moving flows");
        let masked = 1.0 - kept as f64 / total as f64;
        assert!((masked - alpha).abs() < 0.03, "step {step}: masked {masked:.3}, alpha {alpha}");
    }
}

#[test]
fn bad_training_inputs_are_one_line_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec![
                "pretrain".into(),
                "--dataset".into(),
                "/nonexistent".into(),
                "--out".into(),
                tmp.path().join("x").display().to_string(),
            ],
            "/nonexistent",
        ),
        (
            vec![
                "finetune".into(),
                "--dataset".into(),
                dataset().display().to_string(),
                "--from-scratch".into(),
                "--cameras".into(),
                "top".into(),
                "--out".into(),
                tmp.path().join("y").display().to_string(),
            ],
            "camera `top`",
        ),
        (
            vec![
                "pretrain".into(),
                "--resume".into(),
                "--out".into(),
                tmp.path().display().to_string(),
            ],
            "not a run folder",
        ),
        (
            vec![
                "pretrain".into(),
                "--dataset".into(),
                dataset().display().to_string(),
                "--device".into(),
                "cuda:1".into(),
                "--out".into(),
                tmp.path().join("z").display().to_string(),
            ],
            "--features cuda",
        ),
    ];
    for (args, needle) in cases {
        let out = vip().args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(needle), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    }
}

fn devices_in_run_json(run: &Path) -> Vec<String> {
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    serde_json::from_value(meta["train"]["devices"].clone()).unwrap()
}

#[test]
fn a_run_trains_data_parallel_and_resumes_on_another_device() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    run_ok(
        vip()
            .arg("pretrain")
            .arg("--dataset")
            .arg(dataset())
            .arg("--out")
            .arg(&run)
            .args(["--devices", "cpu,cpu", "--stop-after", "20"])
            .args(TINY),
    );
    assert_eq!(devices_in_run_json(&run), ["cpu", "cpu"]);
    run_ok(vip().args(["pretrain", "--resume", "--device", "cpu", "--out"]).arg(&run));
    assert_eq!(devices_in_run_json(&run), ["cpu"], "run.json names where the run trains now");
    let l = losses(&run);
    assert_eq!(l.len(), 40);
    assert!(l.iter().all(|(_, x)| x.is_finite()));
    assert!(mean(&l[30..]) < mean(&l[..10]), "loss did not go down across the move: {l:?}");
}

/// Writes the dataset's own `sim.target_bbox` as a box file in pixels (only the visible boxes
/// of `cameras`, short names), as a user's labelling tool would.
fn ground_truth_box_file(ds: &Path, cameras: &[&str], out: &Path) {
    let d = vip_data::LeRobotDataset::open(ds).unwrap();
    let (boxes, dim) = d.vector("sim.target_bbox").unwrap();
    let frames = d.ints("frame_index").unwrap();
    let mut records = Vec::new();
    for row in 0..d.num_frames() {
        for cam in cameras {
            let c = vip_sim::scene::CAMERA_NAMES.iter().position(|n| n == cam).unwrap();
            let b = &boxes[row * dim + 4 * c..row * dim + 4 * c + 4];
            if b[0] >= 0.0 {
                records.push(vip_flow::boxes::BoxRecord {
                    episode_index: d.episodes[d.episode_of(row)].episode_index,
                    frame_index: frames[row],
                    camera: cam.to_string(),
                    x1: (b[0] * 64.0).round(),
                    y1: (b[1] * 48.0).round(),
                    x2: (b[2] * 64.0).round(),
                    y2: (b[3] * 48.0).round(),
                    score: None,
                });
            }
        }
    }
    vip_flow::boxes::write_box_file(out, &records).unwrap();
}

#[test]
fn a_box_file_gives_the_same_crops_as_the_dataset_boxes() {
    use vip_train::data::TrainData;
    use vip_train::TrainConfig;
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("boxes.csv");
    ground_truth_box_file(dataset(), &["front", "left"], &file);
    let io = vip_nn::policies::preset("virt-tiny").unwrap().io().clone();
    let plain = TrainConfig { steps: 10, batch_size: 8, ..Default::default() };
    let from_file = TrainConfig {
        boxes: vec![file.clone()],
        box_key: "no.such.feature".into(),
        ..plain.clone()
    };
    let a = TrainData::open(&[dataset().to_path_buf()], &plain, &io, 3, None).unwrap();
    let b = TrainData::open(&[dataset().to_path_buf()], &from_file, &io, 3, None).unwrap();
    assert_eq!(a.len(), b.len());
    let samples: Vec<usize> = (0..a.len()).step_by(7).collect();
    let device = burn::prelude::Device::flex();
    let (_, ia) = a.assemble(3, &samples).unwrap().inputs.into_tensors(&device).unwrap();
    let (_, ib) = b.assemble(3, &samples).unwrap().inputs.into_tensors(&device).unwrap();
    assert_eq!(
        ia.image.into_data().try_to_vec::<f32>().unwrap(),
        ib.image.into_data().try_to_vec::<f32>().unwrap()
    );
    assert_eq!(
        ia.boxes.into_data().try_to_vec::<f32>().unwrap(),
        ib.boxes.into_data().try_to_vec::<f32>().unwrap()
    );

    // Fine-tuning reads it from the command line too.
    let run = tmp.path().join("ft");
    run_ok(
        finetune_tiny(dataset(), 2, &run, &["--batch-size", "4", "--log-every", "1"])
            .arg("--boxes")
            .arg(&file),
    );
    assert_eq!(losses(&run).len(), 2);
}

#[test]
fn bad_box_files_are_refused_with_the_line() {
    let tmp = tempfile::tempdir().unwrap();
    let header = "episode_index,frame_index,camera,x1,y1,x2,y2\n";
    let cases = [
        (format!("{header}0,0,front,10,10,20,20\n0,1,front,10,x,20,20\n"), "line 3"),
        (format!("{header}0,0,front,20,10,10,20\n"), "line 2: box [20, 10, 10, 20] is empty"),
        (format!("{header}0,0,top,10,10,20,20\n"), "no camera `top`"),
        (format!("{header}0,99999,front,10,10,20,20\n"), "no frame 99999 in episode 0"),
        (format!("{header}0,0,front,70,50,80,60\n"), "outside the 64x48 image"),
        (format!("{header}0,0,right,10,10,20,20\n"), "no box for the policy cameras"),
        ("episode_index,frame\n0,0\n".to_string(), "line 2"),
    ];
    for (i, (text, needle)) in cases.iter().enumerate() {
        let file = tmp.path().join(format!("bad{i}.csv"));
        std::fs::write(&file, text).unwrap();
        let out = finetune_tiny(dataset(), 1, &tmp.path().join(format!("run{i}")), &[])
            .arg("--boxes")
            .arg(&file)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(needle),
            "case {i}: want `{needle}`, got: {err}"
        );
        assert_eq!(err.trim().lines().count(), 1, "case {i}: {err}");
    }
    // One box file per dataset.
    let file = tmp.path().join("bad0.csv");
    let out = vip()
        .args(["finetune", "--from-scratch", "--steps", "1", "--dataset"])
        .arg(dataset())
        .arg("--dataset")
        .arg(dataset())
        .arg("--boxes")
        .arg(&file)
        .arg("--out")
        .arg(tmp.path().join("two"))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("1 box files for 2 datasets"));
}

#[test]
fn skip_idle_leaves_out_exactly_the_rows_where_the_demonstrator_holds_still() {
    use vip_train::config::{IDLE_LOOKAHEAD, IDLE_TOLERANCE};
    use vip_train::data::TrainData;
    use vip_train::TrainConfig;
    let io = vip_nn::policies::preset("virt-tiny").unwrap().io().clone();
    let all =
        TrainData::open(&[dataset().to_path_buf()], &TrainConfig::default(), &io, 3, None).unwrap();
    let busy = TrainData::open(
        &[dataset().to_path_buf()],
        &TrainConfig { skip_idle: true, ..Default::default() },
        &io,
        3,
        None,
    )
    .unwrap();
    let kept: std::collections::HashSet<usize> = busy.items.iter().map(|&(_, r)| r).collect();
    let d = vip_data::LeRobotDataset::open(dataset()).unwrap();
    let (a, dim) = d.vector("action").unwrap();
    let mut dropped = 0;
    for &(_, r) in &all.items {
        let end = r + IDLE_LOOKAHEAD;
        let idle = end < d.num_frames()
            && d.episode_of(end) == d.episode_of(r)
            && (r..=end).all(|k| {
                (0..dim).all(|j| (a[k * dim + j] - a[r * dim + j]).abs() < IDLE_TOLERANCE)
            });
        assert_eq!(!kept.contains(&r), idle, "row {r}");
        dropped += idle as usize;
    }
    // The expert pauses now and then and holds still after closing and before opening.
    assert!(dropped > 0 && dropped * 5 < all.len(), "{dropped} of {} rows idle", all.len());
}

#[test]
fn an_episode_fraction_trains_on_the_first_episodes_only() {
    use vip_train::data::TrainData;
    use vip_train::TrainConfig;
    let io = vip_nn::policies::preset("virt-tiny").unwrap().io().clone();
    let open = |episode_fraction: f64| {
        let c = TrainConfig { episode_fraction, ..Default::default() };
        TrainData::open(&[dataset().to_path_buf()], &c, &io, 3, None).unwrap()
    };
    let d = vip_data::LeRobotDataset::open(dataset()).unwrap();
    let episodes = |t: &TrainData| {
        let mut e: Vec<usize> = t.items.iter().map(|&(_, r)| d.episode_of(r)).collect();
        e.dedup();
        e
    };
    assert_eq!(episodes(&open(1.0)), [0, 1, 2]);
    // ⌈0.5 · 3⌉ = 2 episodes, every row of them.
    let half = open(0.5);
    assert_eq!(episodes(&half), [0, 1]);
    assert_eq!(half.items.len(), d.episodes[0].length + d.episodes[1].length);
    assert_eq!(episodes(&open(0.01)), [0], "at least one episode");
}

#[test]
fn pretraining_on_flows_alone_has_no_instruction_image_and_virt_flags_apply() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("s");
    run_ok(
        vip()
            .args(["pretrain", "--preset", "virt-tiny", "--steps", "2", "--no-future"])
            .args(["--no-uncertainty", "--pixel-mask", "random", "--pixel-mask-ratio", "0.25"])
            .args(["--episode-fraction", "0.5", "--dataset"])
            .arg(dataset())
            .arg("--out")
            .arg(&run),
    );
    let run_json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("run.json")).unwrap()).unwrap();
    let text = run_json.to_string();
    let train = &run_json["train"];
    assert_eq!(
        (train["use_future"].as_bool(), train["episode_fraction"].as_f64()),
        (Some(false), Some(0.5)),
        "{text}"
    );
    let path = vip_train::run::resolve_checkpoint(&run).unwrap();
    let ck = checkpoint::load(&path, &burn::prelude::Device::flex()).unwrap();
    assert_eq!(ck.spec.map(|s| s.instruction), Some(checkpoint::InstructionMode::None));
    let vip_nn::policies::PolicyConfig::Virt(v) = &ck.config else { panic!("a VIRT") };
    assert!(!v.use_uncertainty && v.pixel_mask_ratio == 0.25, "{v:?}");
    assert_eq!(v.pixel_mask, vip_nn::tokens::PixelMaskKind::Random);
    // The refusals.
    let out = tmp.path().join("x");
    let run_arg = run.display().to_string();
    let pretrain = ["pretrain", "--steps", "1"];
    let finetune = ["finetune", "--steps", "1", "--from", &run_arg];
    for (command, extra, needle) in [
        (&pretrain[..], &["--preset", "act-tiny", "--no-uncertainty"][..], "VIRT settings"),
        (&pretrain[..], &["--no-flows", "--no-future"][..], "cannot be used with"),
        (&pretrain[..], &["--episode-fraction", "0"][..], "episode_fraction"),
        (&finetune[..], &["--resnet-encoder"][..], "--resnet-encoder builds a new encoder"),
    ] {
        let mut cmd = vip();
        cmd.args(command).args(extra).arg("--dataset").arg(dataset()).arg("--out").arg(&out);
        let o = cmd.output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        // The first line says it (clap adds its usage below its own errors).
        let first = err.lines().next().unwrap_or("");
        assert!(!o.status.success() && first.contains(needle), "{extra:?}: {err}");
    }
}

/// The tiny DINOv2 of crates/vip-nn/tests/fixtures (gen_dinov2.py): 24 wide, 2 blocks, 2 heads,
/// patch 14, trained grid 4x4, Hugging Face layout.
fn tiny_dinov2() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../vip-nn/tests/fixtures/dinov2_tiny_hf.safetensors")
}

#[test]
fn encoder_weights_start_the_encoder_and_run_json_names_them_and_what_started_fresh() {
    use vip_nn::policies::{preset, PolicyConfig};
    use vip_nn::vit::VitConfig;
    let tmp = tempfile::tempdir().unwrap();
    // virt-tiny with the fixture's encoder, trained at a 3x3 grid (the file's 4x4 is resized).
    let PolicyConfig::Virt(virt) = preset("virt-tiny").unwrap() else { unreachable!() };
    let encoder = VitConfig::new(24, 2, 2).with_pretrain_image_size(42);
    let config = PolicyConfig::Virt(vip_nn::policies::VirtConfig { encoder, ..virt });
    let preset_file = tmp.path().join("virt-dino.toml");
    std::fs::write(&preset_file, config.to_toml()).unwrap();
    let run = tmp.path().join("run");
    run_ok(
        vip()
            .args(["finetune", "--from-scratch", "--steps", "2", "--lr", "1e-12"])
            .arg("--preset")
            .arg(&preset_file)
            .arg("--encoder-weights")
            .arg(tiny_dinov2())
            .arg("--dataset")
            .arg(dataset())
            .arg("--out")
            .arg(&run),
    );

    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    let w = &meta["encoder_weights"];
    assert_eq!(w["sha256"], "78a92970363a6a04c097a0c306a9655374e5036409ed230cdc27fae6e5bf9cf0");
    assert_eq!(w["format"], "hf");
    let from = &meta["started_from"];
    assert_eq!(from["encoder"], "encoder-weights", "{from}");
    assert_eq!(from["decoder"], "fresh", "{from}");
    assert_eq!(from["action_head"], "fresh", "{from}");

    // At a learning rate of 1e-12 the trained encoder is still the file's: block weights as
    // stored, the position embedding resized to 3x3.
    let ck = vip_nn::import::read_tensors(&run.join("checkpoints/last/model.safetensors")).unwrap();
    let file = vip_nn::import::read_tensors(&tiny_dinov2()).unwrap();
    let near = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
    let norm = &ck["encoder.blocks.1.norm1.weight"];
    assert!(near(&norm.data, &file["encoder.layer.1.norm1.weight"].data));
    assert_eq!(ck["encoder.pos_embed"].shape, [1, 10, 24]);

    // Weights for another encoder size: one line naming the tensor; a ResNet policy: refused.
    let refusal = |preset: &str| {
        let out = vip()
            .args(["finetune", "--from-scratch", "--preset", preset, "--steps", "1"])
            .arg("--encoder-weights")
            .arg(tiny_dinov2())
            .arg("--dataset")
            .arg(dataset())
            .arg("--out")
            .arg(tmp.path().join(preset))
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr).trim().to_string();
        assert_eq!(err.lines().count(), 1, "{err}");
        err
    };
    let err = refusal("virt-tiny");
    assert!(err.contains("--encoder-weights") && err.contains("blocks.0."), "{err}");
    let err = refusal("act-tiny");
    assert!(err.contains("only virt"), "{err}");
}
