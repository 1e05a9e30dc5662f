//! Bad numbers at the command line or in a preset file: exit status 1 and one line on stderr
//! naming the setting, before anything is read or built.

mod common;

use common::vip;

/// Runs `vip` with `args`, expects exit status 1 and a single stderr line holding `needles`.
fn fails_with_one_line(args: &[&str], needles: &[&str]) {
    let out = vip().args(args).output().expect("vip runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{args:?}: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{args:?}: not one line: {stderr}");
    for n in needles {
        assert!(lines[0].contains(n), "{args:?}: `{n}` not in: {stderr}");
    }
}

#[test]
fn finetune_refuses_an_infinite_proprio_noise() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, out) = (tmp.path().join("ds"), tmp.path().join("run"));
    let (ds, out) = (ds.to_str().unwrap(), out.to_str().unwrap());
    let base = ["finetune", "--from-scratch", "--dataset", ds, "--out", out];
    fails_with_one_line(
        &[&base[..], &["--proprio-noise", "inf"]].concat(),
        &["proprio_noise = inf"],
    );
    fails_with_one_line(&[&base[..], &["--crop-expand", "NaN"]].concat(), &["crop_expand = NaN"]);
    assert!(!tmp.path().join("run").exists());
}

#[test]
fn nn_init_refuses_a_preset_with_zero_heads() {
    let tmp = tempfile::tempdir().unwrap();
    let preset = tmp.path().join("zero-heads.toml");
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/virt-tiny.toml"),
    )
    .unwrap();
    let text = text.replace("n_heads = 4", "n_heads = 0");
    assert!(text.contains("n_heads = 0"));
    std::fs::write(&preset, text).unwrap();
    let out = tmp.path().join("ckpt.safetensors");
    fails_with_one_line(
        &["nn", "init", "--preset", preset.to_str().unwrap(), "--out", out.to_str().unwrap()],
        &["zero-heads.toml", "model.n_heads = 0"],
    );
    assert!(!out.exists());
}
