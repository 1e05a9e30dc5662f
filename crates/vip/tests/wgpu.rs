//! The wgpu backend against burn's flex CPU backend, built with `--features wgpu` (`make test`
//! runs it on Mesa's lavapipe, a software Vulkan adapter, on a machine without a GPU):
//! one training step matches, a short run learns, and `vip eval` and `vip serve` on wgpu give
//! the CPU's episodes.
#![cfg(feature = "wgpu")]

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use burn::prelude::*;
use common::{collect_move_box, finetune_tiny, losses, run_ok, vip, Server};
use vip_nn::import::{max_relative_difference, module_tensors, TensorMap};
use vip_nn::policies::{preset, AnyPolicy, PolicyConfig};
use vip_nn::policy::{scalar, Batch};
use vip_nn::tokens::PixelMaskKind;
use vip_nn::DeviceSpec;
use vip_train::optim::{adamw, step};
use vip_train::TrainConfig;

const WGPU: DeviceSpec = DeviceSpec::Wgpu(None);

fn values(p: &AnyPolicy) -> TensorMap {
    module_tensors(p).unwrap()
}

#[test]
fn a_training_step_on_wgpu_matches_flex() {
    let cpu = DeviceSpec::Cpu.device().unwrap().autodiff();
    let gpu = WGPU.device().unwrap().autodiff();
    cpu.seed(3);
    // No randomness in the loss (dropout, pixel mask): both devices must compute the same thing.
    let mut config = preset("virt-tiny").unwrap();
    if let PolicyConfig::Virt(v) = &mut config {
        v.dropout = 0.0;
        v.pixel_mask = PixelMaskKind::None;
    }
    let on_cpu = config.init(&cpu).unwrap();
    let on_gpu = on_cpu.clone().fork(&gpu);
    assert_eq!(values(&on_gpu), values(&on_cpu), "the copy to wgpu changed the weights");
    let batch = Batch::random(config.io(), 4, 8, config.stages(), &cpu);
    // AdamW's first update is lr · g / (|g| + ε); with ε = 1 it is a smooth function of the
    // gradient (with ε = 1e-8 it is lr · sign(g), and float noise in a near-zero gradient flips
    // a whole step), so the weights compare the gradients.
    let train = TrainConfig { epsilon: 1.0, ..TrainConfig::default() };
    let (a, out_a) = step(on_cpu, &mut adamw(&train), &batch, 1.0, 1.0);
    let (b, out_b) = step(on_gpu, &mut adamw(&train), &batch.rows(0, 4, &gpu), 1.0, 1.0);
    let (la, lb) = (scalar(&out_a.loss.total), scalar(&out_b.loss.total));
    eprintln!("loss flex {la} wgpu {lb}; grad norm {} vs {}", out_a.grad_norm, out_b.grad_norm);
    assert!((la - lb).abs() <= 1e-4 * la.abs(), "loss: wgpu {lb}, flex {la}");
    let (vb, va) = (values(&b), values(&a));
    // The whole weight vector within 1e-4; a single tensor within 1e-3 of its largest value (a
    // LayerNorm bias that starts at zero has only its first update, whose float error is larger).
    let (mut diff, mut norm) = (0.0f64, 0.0f64);
    for (k, x) in &va {
        for (p, q) in x.data.iter().zip(&vb[k].data) {
            (diff, norm) = (diff + ((p - q) as f64).powi(2), norm + (*p as f64).powi(2));
        }
    }
    let overall = (diff / norm).sqrt();
    let (worst, name) = max_relative_difference(&vb, &va).unwrap();
    eprintln!(
        "updated weights: |wgpu - flex| / |flex| = {overall:e}; worst tensor {worst:e} ({name})"
    );
    assert!(overall <= 1e-4, "updated weights differ by {overall} (relative)");
    assert!(worst <= 1e-3, "{name} differs by {worst} of its largest value");
}

/// A 2-episode move_box dataset at 64x48, made once.
fn dataset() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &DIR.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let ds = tmp.path().join("ds");
        collect_move_box(2, &ds);
        (tmp, ds)
    })
    .1
}

#[test]
fn a_short_run_on_wgpu_learns() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let tiny = ["--batch-size", "8", "--lr", "1e-3", "--log-every", "1", "--device", "wgpu"];
    run_ok(&mut finetune_tiny(dataset(), 40, &run, &tiny));
    let l: Vec<f64> = losses(&run).into_iter().map(|(_, x)| x).collect();
    assert_eq!(l.len(), 40);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(mean(&l[30..]) < 0.8 * mean(&l[..10]), "loss did not fall on wgpu: {l:?}");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(meta["train"]["devices"], serde_json::json!(["wgpu"]), "run.json names the device");
}

#[test]
fn a_run_resumes_on_wgpu_where_the_cpu_left_it() {
    // virt-small has no randomness in its loss (no dropout, no pixel mask): the run moved to
    // wgpu half-way must follow the CPU's uninterrupted run up to float error.
    let tmp = tempfile::tempdir().unwrap();
    let train = |out: &Path, extra: &[&str]| {
        let mut c = vip();
        c.args(["finetune", "--from-scratch", "--preset", "virt-small", "--steps", "20"])
            .args(["--batch-size", "8", "--lr", "1e-3", "--log-every", "1", "--checkpoint-every"])
            .args(["10", "--dataset"])
            .arg(dataset())
            .arg("--out")
            .arg(out)
            .args(extra);
        c
    };
    let (cpu, moved) = (tmp.path().join("cpu"), tmp.path().join("moved"));
    run_ok(&mut train(&cpu, &[]));
    run_ok(&mut train(&moved, &["--stop-after", "10"]));
    run_ok(vip().args(["finetune", "--resume", "--device", "wgpu", "--out"]).arg(&moved));
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(moved.join("run.json")).unwrap()).unwrap();
    assert_eq!(meta["train"]["devices"], serde_json::json!(["wgpu"]));
    let (a, b) = (losses(&cpu), losses(&moved));
    assert_eq!(a.len(), 20);
    assert_eq!(b.len(), 20);
    for ((step, x), (_, y)) in a.iter().zip(&b) {
        assert!((x - y).abs() <= 1e-3 * x.abs(), "step {step}: cpu {x}, resumed on wgpu {y}");
    }
}

/// A briefly trained checkpoint, made on the CPU.
fn checkpoint() -> &'static Path {
    static CK: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &CK.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let run = tmp.path().join("run");
        let tiny = ["--batch-size", "4", "--history", "1", "--chunk", "16"];
        run_ok(&mut finetune_tiny(dataset(), 5, &run, &tiny));
        (tmp, run)
    })
    .1
}

/// Each episode's outcome: success, reward, length, stage switches, and the target's final
/// position to the millimetre (float results differ between backends in the last bits).
fn outcomes(json: &str) -> Vec<(bool, u64, u64, u64, Vec<i64>)> {
    let v: serde_json::Value = serde_json::from_str(json.lines().last().unwrap()).unwrap();
    v["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let pos = e["final_target_pos"].as_array().unwrap();
            (
                e["success"].as_bool().unwrap(),
                e["reward"].as_u64().unwrap(),
                e["length"].as_u64().unwrap(),
                e["stage_switches"].as_u64().unwrap(),
                pos.iter().map(|x| (x.as_f64().unwrap() * 1e3).round() as i64).collect(),
            )
        })
        .collect()
}

fn eval(device: &str, out: &Path) -> String {
    run_ok(
        vip()
            .arg("eval")
            .arg("--checkpoint")
            .arg(checkpoint())
            .args(["--episodes", "2", "--workers", "1", "--json", "--device", device])
            .arg("--out")
            .arg(out),
    )
}

#[test]
fn eval_and_serve_on_wgpu_give_the_cpu_episodes() {
    let tmp = tempfile::tempdir().unwrap();
    let cpu = outcomes(&eval("cpu", &tmp.path().join("cpu")));
    assert_eq!(cpu.len(), 2);
    assert_eq!(outcomes(&eval("wgpu", &tmp.path().join("wgpu"))), cpu, "vip eval --device wgpu");

    let server = Server::start(checkpoint(), &["--device", "wgpu"]);
    let remote = vip()
        .args(["rollout", "--server", &server.url])
        .args(["--episodes", "2", "--workers", "1", "--json", "--out"])
        .arg(tmp.path().join("served"))
        .output()
        .unwrap();
    drop(server);
    assert!(remote.status.success(), "{}", String::from_utf8_lossy(&remote.stderr));
    assert_eq!(outcomes(&String::from_utf8_lossy(&remote.stdout)), cpu, "vip serve --device wgpu");
}
