//! VIRT (with its ViT, and with a ResNet18 in its place), ACT and ConvMLP drive their error down ≥ 10x on a tiny fixed batch, trained with
//! the step training runs ([`vip_train::optim::step`]: global-norm clipping, AdamW).
//!
//! The criterion is the L1 error of `predict_chunk` (inference mode: no pixel masking, z = 0
//! for ACT) on the training batch, before vs after training: VIRT's Laplace NLL can go
//! negative, so a ratio of it would mean nothing. Diffusion Policy, whose prediction is
//! sampled, has its own criterion in `tests/diffusion_training.rs` (ε-MSE ≥ 10x down).
//!
//! With both pixel masking and the NLL, a 2-sample batch can settle with one sample left
//! uncertain (large σ), which the NLL allows: we saw it for 1 seed in 6 (L1 stuck at 0.37);
//! so the NLL case runs without masking and the masking case with the L1 ablation.

use burn::prelude::*;
use vip_nn::loss::masked_l1;
use vip_nn::policies::PolicyConfig;
use vip_nn::policy::{scalar, Batch, Policy};
use vip_train::optim::{adamw, step};
use vip_train::TrainConfig;

fn predict_l1<P: Policy>(p: &P, batch: &Batch) -> f32 {
    let pred = p.predict_chunk(&batch.observation, &batch.instruction);
    scalar(&masked_l1(pred, batch.actions.clone(), batch.action_valid.clone()))
}

/// Trains `steps` steps and returns (L1 before, L1 after).
fn overfit(config: &PolicyConfig, steps: usize, lr: f64, stages: usize, clip: f32) -> (f32, f32) {
    let device = Device::flex().autodiff();
    device.seed(7);
    let mut policy = config.init(&device).unwrap();
    let batch = Batch::random(config.io(), 2, 3, stages, &device);
    let before = predict_l1(&policy, &batch);
    let mut optim = adamw(&TrainConfig { weight_decay: 0.0, beta_2: 0.999, ..Default::default() });
    for n in 0..steps {
        // cosine decay, so the last steps settle instead of bouncing around the minimum
        let lr = lr * 0.5 * (1.0 + (std::f64::consts::PI * n as f64 / steps as f64).cos());
        let (p, out) = step(policy, &mut optim, &batch, lr, clip);
        policy = p;
        if n % 50 == 0 {
            eprintln!(
                "{} step {n}: {:?}",
                config.kind(),
                out.loss.parts.iter().map(|(n, t)| (*n, scalar(t))).collect::<Vec<_>>()
            );
        }
    }
    let after = predict_l1(&policy, &batch);
    eprintln!("{}: L1 {before} -> {after}", config.kind());
    (before, after)
}

/// One test, so the cases run one after another: burn's random stream is process-wide, and
/// tests running side by side would draw from it in a different order each run.
#[test]
fn policies_overfit_tiny_batches() {
    use vip_nn::policies::{ActConfig, ConvMlpConfig, VirtConfig};
    use vip_nn::resnet::{NormKind, ResNetConfig};
    use vip_nn::tokens::PixelMaskKind;
    let cases = [
        // Laplace NLL (paper Eq. 1), pixel masking off
        (
            "virt nll",
            PolicyConfig::Virt(VirtConfig::tiny().with_pixel_mask_ratio(0.0)),
            800,
            3e-3,
            3,
            1.0,
        ),
        // pixel masking on (τ = 0.5, grid) with the plain-L1 ablation loss
        (
            "virt l1 masked",
            PolicyConfig::Virt(VirtConfig::tiny().with_use_uncertainty(false)),
            800,
            3e-3,
            3,
            1.0,
        ),
        // a ResNet18 in the ViT's place (the ablation without DINOv2), plain L1
        (
            "virt resnet",
            PolicyConfig::Virt(
                VirtConfig::tiny()
                    .with_resnet(Some(ResNetConfig::tiny(NormKind::Batch)))
                    .with_use_uncertainty(false)
                    .with_pixel_mask(PixelMaskKind::None),
            ),
            500,
            1e-3,
            3,
            1.0,
        ),
        ("convmlp", PolicyConfig::Convmlp(ConvMlpConfig::tiny()), 300, 1e-3, 0, 0.0),
        ("act", PolicyConfig::Act(ActConfig::tiny()), 500, 1e-3, 0, 0.0),
    ];
    let mut failures = Vec::new();
    for (name, config, steps, lr, stages, clip) in cases {
        let (before, after) = overfit(&config, steps, lr, stages, clip);
        eprintln!("{name}: predict L1 {before} -> {after} ({:.0}x)", before / after);
        if after * 10.0 > before {
            failures.push(format!("{name}: L1 {before} -> {after}"));
        }
    }
    assert!(failures.is_empty(), "{failures:?}");
}
