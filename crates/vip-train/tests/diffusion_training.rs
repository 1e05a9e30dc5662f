//! Diffusion Policy training progress (alone in its binary so that burn's process-wide
//! random stream, and so the result, is the same on every run).

use burn::prelude::*;
use vip_nn::loss::masked_l1;
use vip_nn::policies::{Diffusion, DiffusionConfig};
use vip_nn::policy::{scalar, Batch, Policy};
use vip_train::optim::{adamw, step};
use vip_train::TrainConfig;

/// Mean of `n` draws of the (stochastic) training loss.
fn mean_loss(p: &Diffusion, batch: &Batch, n: usize) -> f32 {
    (0..n).map(|_| scalar(&p.loss(batch).total)).sum::<f32>() / n as f32
}

/// Diffusion's loss is the ε-prediction MSE at random noise levels (averaged over 32 draws
/// here); it falls more slowly than the other policies' losses, so this test takes more
/// steps (1400, batch 8). It also checks that sampling (DDIM, EMA weights) ends closer to the
/// targets than predicting the mean (zeros) does.
#[test]
fn diffusion_training_reduces_the_denoising_loss() {
    let config = DiffusionConfig::tiny();
    let device = Device::flex().autodiff();
    device.seed(7);
    let initial = config.init(&device);
    let batch = Batch::random(&config.io, 8, 3, 0, &device);
    let sample_l1 = |p: &Diffusion| {
        let pred = p.predict_chunk(&batch.observation, &batch.instruction);
        scalar(&masked_l1(pred, batch.actions.clone(), batch.action_valid.clone()))
    };
    let (loss_before, l1_before) = (mean_loss(&initial, &batch, 32), sample_l1(&initial));
    let mut optim = adamw(&TrainConfig { weight_decay: 0.0, beta_2: 0.999, ..Default::default() });
    let mut policy = initial;
    for _ in 0..1400 {
        policy = step(policy, &mut optim, &batch, 2e-3, 0.0).0;
    }
    let (loss_after, l1_after) = (mean_loss(&policy, &batch, 32), sample_l1(&policy));
    eprintln!("diffusion: eps-MSE {loss_before} -> {loss_after}, DDIM/EMA sample L1 {l1_before} -> {l1_after}");
    let zeros_l1 = scalar(&masked_l1(
        batch.actions.zeros_like(),
        batch.actions.clone(),
        batch.action_valid.clone(),
    ));
    assert!(loss_after * 10.0 <= loss_before, "eps-MSE {loss_before} -> {loss_after}");
    assert!(
        l1_after < 0.5 * zeros_l1 && l1_after < l1_before,
        "sample L1 {l1_before} -> {l1_after} (zeros: {zeros_l1})"
    );
}
