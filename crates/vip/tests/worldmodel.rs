//! The world model through the binary: `vip worldmodel train` learns (its loss falls, the same
//! seed gives the same run), `vip worldmodel eval` judges it on the held-out episode with a
//! contact sheet, and `vip eval --instruction future --world-model RUN` instructs a
//! future-trained policy with its predictions (the oracle is `future-oracle`; mismatches are
//! refused in one line).

mod common;

use std::path::Path;

use common::{collect_move_box, finetune_tiny, run_ok, vip};

fn train_world_model(ds: &Path, out: &Path, extra: &[&str]) -> serde_json::Value {
    let stdout = run_ok(
        vip()
            .args(["worldmodel", "train", "--widths", "8,8,16", "--batch-size", "8"])
            .args(["--held-out", "1", "--lr", "3e-3", "--json"])
            .args(extra)
            .arg("--dataset")
            .arg(ds)
            .arg("--out")
            .arg(out),
    );
    serde_json::from_str(stdout.lines().last().unwrap()).unwrap()
}

fn fails_with(cmd: &mut std::process::Command, needle: &str) {
    let out = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{cmd:?} succeeded");
    assert!(err.contains(needle), "{cmd:?}: {err}");
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
}

#[test]
fn a_world_model_trains_is_judged_and_instructs_a_policy() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    collect_move_box(3, &ds);
    let wm = tmp.path().join("wm");
    let run = train_world_model(&ds, &wm, &["--steps", "60"]);
    assert_eq!(run["held_out_episodes"], serde_json::json!([2]));
    let (first, last) = (run["loss_first"].as_f64().unwrap(), run["loss_last"].as_f64().unwrap());
    assert!(last < first, "the loss did not fall: {first} -> {last}");
    let again = train_world_model(&ds, &tmp.path().join("wm2"), &["--steps", "60"]);
    assert_eq!(run["loss_last"], again["loss_last"], "same seed, another run");
    let mut over = vip();
    over.args(["worldmodel", "train", "--steps", "1", "--dataset"]).arg(&ds).arg("--out").arg(&wm);
    fails_with(&mut over, "already holds a world model");

    let report: serde_json::Value = serde_json::from_str(
        run_ok(vip().args(["worldmodel", "eval", "--json", "--run"]).arg(&wm))
            .lines()
            .last()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(report["episodes"], serde_json::json!([2]));
    assert!(report["pairs"].as_u64().unwrap() > 10, "{report}");
    for k in ["psnr", "copy_psnr", "ssim", "copy_ssim"] {
        assert!(report[k].as_f64().unwrap().is_finite(), "{k}: {report}");
    }
    let file = std::fs::File::open(wm.join("contact_sheet.png")).unwrap();
    let info = png::Decoder::new(std::io::BufReader::new(file)).read_info().unwrap().info().clone();
    // 3 columns, 6 rows, 2 px gaps, 3x enlarged.
    assert_eq!((info.width, info.height), (3 * (3 * 64 + 4), 3 * (6 * 48 + 10)));

    // A policy fine-tuned on the true future frame, evaluated with the world model's.
    let policy = tmp.path().join("policy");
    let tiny = ["--batch-size", "4", "--history", "1", "--chunk", "16", "--instruction", "future"];
    run_ok(&mut finetune_tiny(&ds, 2, &policy, &tiny));
    let eval = |extra: &[&str], out: &str| {
        let mut cmd = vip();
        cmd.args(["eval", "--episodes", "1", "--workers", "1", "--json", "--checkpoint"])
            .arg(&policy)
            .args(extra)
            .arg("--out")
            .arg(tmp.path().join(out));
        cmd
    };
    let wm_arg = wm.to_str().unwrap();
    let out = run_ok(&mut eval(&["--instruction", "future", "--world-model", wm_arg], "e1"));
    let v: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(v["world_model"], wm_arg);
    assert_eq!(v["episodes"], 1);
    let md = std::fs::read_to_string(tmp.path().join("e1/eval.md")).unwrap();
    assert!(md.contains("future (world model"), "{md}");
    let out = run_ok(&mut eval(&["--instruction", "future-oracle"], "e2"));
    let v: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert!(v["world_model"].is_null());

    fails_with(&mut eval(&["--instruction", "future"], "e3"), "--world-model");
    fails_with(
        &mut eval(&["--instruction", "crop", "--world-model", wm_arg], "e4"),
        "--instruction future",
    );
    let short = tmp.path().join("short");
    train_world_model(&ds, &short, &["--steps", "1", "--horizon", "10"]);
    fails_with(&mut eval(&["--world-model", short.to_str().unwrap()], "e5"), "--horizon 30");
    fails_with(
        &mut eval(&["--world-model", ds.to_str().unwrap()], "e6"),
        "world_model.safetensors",
    );
}

#[test]
fn bad_world_model_settings_are_refused_in_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    collect_move_box(1, &ds);
    let train = |extra: &[&str]| {
        let mut cmd = vip();
        cmd.args(["worldmodel", "train", "--steps", "1"])
            .args(if extra.contains(&"--held-out") { &[][..] } else { &["--held-out", "0"][..] })
            .args(extra)
            .arg("--dataset")
            .arg(&ds)
            .arg("--out")
            .arg(tmp.path().join("wm"));
        cmd
    };
    fails_with(&mut train(&["--held-out", "1"]), "keep at least one");
    fails_with(&mut train(&["--widths", "8,12,16"]), "multiple of 8");
    fails_with(&mut train(&["--widths", "8,16"]), "three numbers");
    fails_with(&mut train(&["--camera", "nope"]), "camera `nope`");
    fails_with(&mut train(&["--size", "62x48"]), "multiples of 4");
    fails_with(&mut train(&["--lr", "0"]), "--lr");
    fails_with(&mut train(&["--horizon", "0"]), "--horizon");
    fails_with(
        vip().args(["worldmodel", "eval", "--run"]).arg(tmp.path().join("missing")),
        "missing",
    );
}
