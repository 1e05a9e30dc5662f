//! Evaluation through the binary: determinism, refusing a checkpoint for another task, and the
//! deployment path (`vip serve` + `vip rollout`) reproducing `vip eval` episode for episode.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{collect_move_box, finetune_tiny, run_ok, vip, Server};

/// A briefly trained move_box checkpoint (one 64x48 episode, a few steps), made once.
fn checkpoint() -> &'static Path {
    static CK: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &CK.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let ds = tmp.path().join("ds");
        let run = tmp.path().join("run");
        collect_move_box(1, &ds);
        let tiny = ["--batch-size", "4", "--history", "1", "--chunk", "16"];
        run_ok(&mut finetune_tiny(&ds, 5, &run, &tiny));
        (tmp, run)
    })
    .1
}

fn episodes(json: &str) -> serde_json::Value {
    let v: serde_json::Value = serde_json::from_str(json.lines().last().unwrap()).unwrap();
    let mut r = v["results"].clone();
    for e in r.as_array_mut().unwrap() {
        e.as_object_mut().unwrap().remove("video");
    }
    r
}

fn eval_json(extra: &[&str], out: &Path) -> String {
    run_ok(
        vip()
            .arg("eval")
            .arg("--checkpoint")
            .arg(checkpoint())
            .args(["--episodes", "3", "--json"])
            .args(extra)
            .arg("--out")
            .arg(out),
    )
}

#[test]
fn eval_is_deterministic_for_a_seed_and_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let a = episodes(&eval_json(&["--workers", "2"], &tmp.path().join("a")));
    let b = episodes(&eval_json(&["--workers", "2"], &tmp.path().join("b")));
    let c = episodes(&eval_json(&["--workers", "1"], &tmp.path().join("c")));
    assert_eq!(a, b);
    assert_eq!(a, c, "the worker count changed the episodes");
    assert_eq!(a.as_array().unwrap().len(), 3);
    let other_seed =
        episodes(&eval_json(&["--workers", "2", "--seed", "7"], &tmp.path().join("d")));
    assert_ne!(a, other_seed, "different seeds, same episodes?");
    assert!(tmp.path().join("a/eval.md").exists());
}

#[test]
fn attention_maps_of_a_text_and_a_crop_policy_side_by_side() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = checkpoint().parent().unwrap().join("ds");
    let text = tmp.path().join("text");
    let tiny = ["--batch-size", "4", "--history", "1", "--chunk", "16", "--instruction", "text"];
    run_ok(&mut finetune_tiny(&ds, 3, &text, &tiny));
    // The text policy's episode runs through `vip eval` too.
    let json = run_ok(
        vip()
            .arg("eval")
            .arg("--checkpoint")
            .arg(&text)
            .args(["--episodes", "1", "--json"])
            .arg("--out")
            .arg(tmp.path().join("eval")),
    );
    assert_eq!(episodes(&json).as_array().unwrap().len(), 1);
    let png = tmp.path().join("attention.png");
    let out = run_ok(
        vip()
            .args(["viz", "attention", "--seed", "3", "--scale", "2", "--checkpoint"])
            .arg(&text)
            .arg("--checkpoint")
            .arg(checkpoint())
            .arg("--out")
            .arg(&png),
    );
    assert!(
        out.contains("row 1:") && out.contains("text: \"put the red box in the container\""),
        "{out}"
    );
    assert!(out.contains("row 2:") && out.contains("(crop;"), "{out}");
    // Two rows of two 64x48 cameras over their heat maps, at scale 2, 4 px apart.
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png).unwrap()));
    let info = decoder.read_info().unwrap().info().clone();
    assert_eq!((info.width, info.height), (2 * 64 * 2, 2 * (2 * 48 * 2) + 4));
    // Words for a crop policy (or a crop for a text policy) are refused before any episode.
    let out = vip()
        .arg("eval")
        .arg("--checkpoint")
        .arg(checkpoint())
        .args(["--episodes", "1", "--instruction", "text"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("trained with `crop`"), "{err}");
    // A path that holds no checkpoint is one line naming it.
    let out = vip()
        .args(["viz", "attention", "--checkpoint", "/nonexistent", "--out"])
        .arg(tmp.path().join("x.png"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("/nonexistent") && err.lines().count() == 1,
        "{err}"
    );
}

#[test]
fn a_checkpoint_for_another_task_or_camera_set_is_refused() {
    let out = vip()
        .arg("eval")
        .arg("--checkpoint")
        .arg(checkpoint())
        .args(["--task", "stack_boxes", "--episodes", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("trained on `move_box`"), "{err}");
    let out =
        vip().args(["eval", "--checkpoint", "/nonexistent/model.safetensors"]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a checkpoint"));
}

#[test]
fn rollout_through_the_server_reproduces_eval() {
    // Rollout takes eval's episode flags (one shared block): the same seeds give the same episodes.
    let tmp = tempfile::tempdir().unwrap();
    // The run folder, as `vip eval` is given it: serve resolves it to the same `last` checkpoint.
    let server = Server::start(checkpoint(), &[]);
    let remote = vip()
        .args(["rollout", "--server", &server.url, "--episodes", "3", "--json", "--out"])
        .arg(tmp.path().join("r"))
        .output()
        .unwrap();
    drop(server);
    assert!(remote.status.success(), "{}", String::from_utf8_lossy(&remote.stderr));
    let remote = String::from_utf8_lossy(&remote.stdout).to_string();
    let local = eval_json(&["--workers", "1"], &tmp.path().join("l"));
    assert_eq!(episodes(&remote), episodes(&local), "the server path changed the episodes");
    let v: serde_json::Value = serde_json::from_str(remote.lines().last().unwrap()).unwrap();
    assert!(v["latency"]["requests"].as_u64().unwrap() > 0);
    assert!(v["latency"]["p99_ms"].as_f64().unwrap() >= v["latency"]["p50_ms"].as_f64().unwrap());
}
