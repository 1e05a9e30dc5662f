//! Training settings are checked at the boundary. The trainer refuses a bad number before it
//! reads a dataset or starts a loader thread; and a property test with a fixed budget (256
//! cases, nothing persisted, the same cases every run): a training-settings TOML from hostile
//! hands gives Ok or a one-line Err naming the setting, never a panic, and a config that
//! validates is usable by the trainer's own arithmetic (learning rate, flow mask).

#[path = "../../vip-nn/tests/support/byte_edit.rs"]
mod byte_edit;

use byte_edit::ByteEdit;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use vip_train::trainer::{train, TrainPlan};
use vip_train::TrainConfig;

#[test]
fn the_trainer_refuses_bad_settings_before_reading_anything() {
    let dir = tempfile::tempdir().unwrap();
    let plan = |train: TrainConfig| TrainPlan {
        datasets: vec![dir.path().join("no-such-dataset")],
        policy: vip_nn::policies::preset("virt-tiny").unwrap(),
        train,
        out: dir.path().join("run"),
        init_from: None,
        transfer: Default::default(),
        cache_dir: None,
        encoder_weights: None,
        encoder_format: None,
    };
    let bad = TrainConfig { proprio_noise: f32::INFINITY, ..TrainConfig::default() };
    let err = train(&plan(bad), None, &mut |_| {}).unwrap_err().to_string();
    assert!(err.contains("proprio_noise = inf") && !err.contains('\n'), "{err}");
    let bad = TrainConfig { crop_expand: f32::NAN, ..TrainConfig::default() };
    let err = train(&plan(bad), None, &mut |_| {}).unwrap_err().to_string();
    assert!(err.contains("crop_expand = NaN"), "{err}");
    let mut policy = plan(TrainConfig::default());
    if let vip_nn::policies::PolicyConfig::Virt(v) = &mut policy.policy {
        v.n_heads = 0;
    }
    let err = train(&policy, None, &mut |_| {}).unwrap_err().to_string();
    assert!(err.contains("model.n_heads = 0"), "{err}");
    assert!(!dir.path().join("run").exists());
}

/// Edge values a mutated setting becomes.
const EDGES: &[&str] = &[
    "0",
    "1",
    "-1",
    "2",
    "18446744073709551615",
    "18446744073709551616",
    "9223372036854775807",
    "1e308",
    "-1e308",
    "1e-45",
    "0.5",
    "nan",
    "-nan",
    "inf",
    "-inf",
    "\"crop\"",
    "\"\"",
    "[]",
    "true",
];

#[derive(Debug, Clone)]
enum Edit {
    /// Replace the value of the n-th `key = value` line (modulo the count).
    Value(usize, usize),
    /// Overwrite, insert or delete one byte.
    Byte(ByteEdit),
}

fn mutate(text: &str, edits: &[Edit]) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    for e in edits {
        if let Edit::Value(n, v) = *e {
            let keyed: Vec<usize> =
                (0..lines.len()).filter(|&i| lines[i].contains(" = ")).collect();
            if let Some(&i) = keyed.get(n % keyed.len().max(1)) {
                let key = lines[i].split(" = ").next().unwrap_or_default().to_string();
                lines[i] = format!("{key} = {}", EDGES[v]);
            }
        }
    }
    let mut bytes = lines.join("\n").into_bytes();
    for e in edits {
        if let Edit::Byte(b) = e {
            b.apply(&mut bytes);
        }
    }
    String::from_utf8_lossy(&bytes).into_owned()
}

#[test]
fn mutated_train_config_tomls_never_panic() {
    let seed = toml::to_string(&TrainConfig::default()).unwrap();
    // 256 cases in CI; `VIP_FUZZ_CASES=N` searches deeper by hand (same seed).
    let cases = std::env::var("VIP_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(256);
    let config = Config { cases, failure_persistence: None, ..Config::default() };
    let rng = TestRng::from_seed(RngAlgorithm::ChaCha, &[7u8; 32]);
    let mut runner = TestRunner::new_with_rng(config, rng);
    let edit = prop_oneof![
        6 => (any::<usize>(), 0..EDGES.len()).prop_map(|(n, v)| Edit::Value(n, v)),
        1 => (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Edit::Byte(ByteEdit::Overwrite(p, b))),
        1 => (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Edit::Byte(ByteEdit::Insert(p, b))),
        1 => any::<usize>().prop_map(|p| Edit::Byte(ByteEdit::Delete(p))),
    ];
    runner
        .run(&prop::collection::vec(edit, 1..5), |edits| {
            let text = mutate(&seed, &edits);
            match TrainConfig::from_toml(&text) {
                Ok(c) => {
                    c.validate().unwrap();
                    for n in [0, 1, c.warmup_steps, c.steps / 2, c.steps.saturating_sub(1)] {
                        prop_assert!(c.lr_at(n).is_finite(), "lr_at({n}) of {c:?}");
                        prop_assert!((0.0..=1.0).contains(&c.flow_mask_at(n)), "{c:?}");
                    }
                }
                Err(e) => prop_assert!(!e.to_string().contains('\n'), "multi-line error: {e}"),
            }
            Ok(())
        })
        .unwrap();
}
