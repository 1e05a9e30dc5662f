//! VIRT, ACT and ConvMLP drive their error down ≥ 10x on a tiny fixed batch.
//!
//! The criterion is the L1 error of `predict_chunk` (inference mode: no pixel masking, z = 0
//! for ACT) on the training batch, before vs after training: VIRT's Laplace NLL can go
//! negative, so a ratio of it would mean nothing. Diffusion Policy, whose prediction is
//! sampled, has its own criterion in `tests/diffusion.rs` (ε-MSE ≥ 10x down).

use burn::prelude::*;
use vip_nn::loss::masked_l1;
use vip_nn::policies::PolicyConfig;
use vip_nn::policy::{Batch, Policy, adamw, scalar, train_step};

fn predict_l1<P: Policy>(p: &P, batch: &Batch) -> f32 {
    let pred = p.predict_chunk(&batch.observation, &batch.instruction);
    scalar(&masked_l1(pred, batch.actions.clone(), batch.action_valid.clone()))
}

/// Trains `steps` steps and returns (L1 before, L1 after).
fn overfit(config: &PolicyConfig, steps: usize, lr: f64, flow_frames: usize, stages: usize) -> (f32, f32) {
    let device = Device::flex().autodiff();
    device.seed(7);
    let mut policy = config.init(&device).unwrap();
    let batch = Batch::random(&config.io_shapes(), 2, 3, flow_frames, stages, &device);
    let before = predict_l1(&policy, &batch);
    let mut optim = adamw(0.0, 0.999);
    for step in 0..steps {
        let (p, out) = train_step(policy, &mut optim, &batch, lr);
        policy = p;
        if step % 50 == 0 {
            eprintln!("{} step {step}: {:?}", config.kind(), out.parts.iter().map(|(n, t)| (*n, scalar(t))).collect::<Vec<_>>());
        }
    }
    let after = predict_l1(&policy, &batch);
    eprintln!("{}: L1 {before} -> {after}", config.kind());
    (before, after)
}

#[test]
fn virt_overfits_tiny_batch() {
    let config = PolicyConfig::Virt(vip_nn::policies::VirtConfig::tiny());
    let (before, after) = overfit(&config, 500, 3e-3, 4, 3);
    assert!(after * 10.0 <= before, "L1 {before} -> {after}");
}

#[test]
fn convmlp_overfits_tiny_batch() {
    let config = PolicyConfig::Convmlp(vip_nn::policies::ConvMlpConfig::tiny());
    let (before, after) = overfit(&config, 300, 1e-3, 4, 0);
    assert!(after * 10.0 <= before, "L1 {before} -> {after}");
}

#[test]
fn act_overfits_tiny_batch() {
    let config = PolicyConfig::Act(vip_nn::policies::ActConfig::tiny());
    let (before, after) = overfit(&config, 300, 1e-3, 4, 0);
    assert!(after * 10.0 <= before, "L1 {before} -> {after}");
}
