//! Data-parallel training: a step whose batch is split over several devices equals the step on
//! one device at the same global batch. On a CPU both "devices" are burn's one flex device, which
//! tests the split, the weighting and the gradient sum (`vip_train::optim::step_parallel`).

use burn::prelude::*;
use vip_nn::import::{max_relative_difference, module_tensors, TensorMap};
use vip_nn::policies::{preset, AnyPolicy, PolicyConfig};
use vip_nn::policy::{scalar, Batch};
use vip_nn::tokens::PixelMaskKind;
use vip_train::optim::{adamw, step, step_parallel};
use vip_train::TrainConfig;

fn values(p: &AnyPolicy) -> TensorMap {
    module_tensors(p).unwrap()
}

/// Largest |a − b| over the largest |b| of each tensor.
fn worst_relative(a: &TensorMap, b: &TensorMap) -> f32 {
    max_relative_difference(a, b).unwrap().0
}

/// VIRT without randomness in its loss (no dropout, no pixel mask): the replicas' draws cannot
/// differ from one device's.
fn deterministic_virt() -> PolicyConfig {
    let mut config = preset("virt-tiny").unwrap();
    if let PolicyConfig::Virt(v) = &mut config {
        v.dropout = 0.0;
        v.pixel_mask = PixelMaskKind::None;
    }
    config
}

#[test]
fn a_step_split_over_devices_equals_the_step_on_one() {
    let device = Device::flex().autodiff();
    device.seed(7);
    let config = deterministic_virt();
    let policy = config.init(&device).unwrap();
    // AdamW's first update is lr · g / (|g| + ε): with PyTorch's ε = 1e-8 it is lr · sign(g), and
    // float noise in a near-zero gradient becomes a whole step. With ε = 1 and lr = 1 the update
    // is a smooth function of the gradient, so comparing weights compares the summed gradients.
    let train = TrainConfig { epsilon: 1.0, ..TrainConfig::default() };
    let lr = 1.0;
    let before = values(&policy);
    for (rows, replicas) in [(6, 2), (7, 3)] {
        let mut batch = Batch::random(config.io(), rows, 8, config.stages(), &device);
        // Every action step real: VIRT's loss is then a mean over samples, which the split keeps.
        batch.action_valid = batch.action_valid.ones_like();
        let (one, one_out) = step(policy.clone(), &mut adamw(&train), &batch, lr, 1.0);
        let devices = vec![device.clone(); replicas];
        let (many, many_out) = step_parallel(
            policy.clone(),
            &mut adamw(&train),
            &batch,
            &devices,
            |k| k as u64,
            lr,
            1.0,
        );
        let (l1, lk) = (scalar(&one_out.loss.total), scalar(&many_out.loss.total));
        assert!((l1 - lk).abs() <= 1e-5 * l1.abs(), "{replicas} devices: loss {lk} vs {l1}");
        let (g1, gk) = (one_out.grad_norm, many_out.grad_norm);
        assert!((g1 - gk).abs() <= 1e-4 * g1, "{replicas} devices: grad norm {gk} vs {g1}");
        let (w1, wk) = (values(&one), values(&many));
        let moved = worst_relative(&w1, &before);
        assert!(moved > 1e-4, "the step changed nothing ({moved})");
        let err = worst_relative(&wk, &w1);
        eprintln!(
            "{replicas} devices: loss {l1} vs {lk}, weights {err:e} relative, moved {moved:e}"
        );
        assert!(err < 1e-4, "{replicas} devices: weights differ by {err} (relative)");
        for (name, _) in &one_out.loss.parts {
            let (a, b) = (one_out.loss.part(name).unwrap(), many_out.loss.part(name).unwrap());
            assert!((a - b).abs() <= 1e-4 * a.abs().max(1e-3), "{name}: {b} vs {a}");
        }
    }
}

#[test]
fn one_device_is_the_plain_step_exactly() {
    let device = Device::flex().autodiff();
    device.seed(11);
    let config = preset("virt-tiny").unwrap(); // with its pixel mask: the seed must be the same
    let policy = config.init(&device).unwrap();
    let batch = Batch::random(config.io(), 4, 8, config.stages(), &device);
    let train = TrainConfig::default();
    device.seed(5);
    let (a, out_a) = step(policy.clone(), &mut adamw(&train), &batch, 1e-3, 1.0);
    let (b, out_b) = step_parallel(
        policy,
        &mut adamw(&train),
        &batch,
        std::slice::from_ref(&device),
        |_| 5,
        1e-3,
        1.0,
    );
    assert_eq!(scalar(&out_a.loss.total), scalar(&out_b.loss.total));
    assert_eq!(values(&a), values(&b));
}
