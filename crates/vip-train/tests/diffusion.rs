//! Diffusion Policy trained with the trainer's step: the EMA is updated and used.

use burn::prelude::*;
use vip_nn::import::module_tensors;
use vip_nn::policies::{Diffusion, DiffusionConfig};
use vip_nn::policy::Batch;
use vip_train::optim::{adamw, step};
use vip_train::TrainConfig;

fn trained(steps: usize, batch_size: usize, lr: f64) -> (Diffusion, Diffusion, Batch) {
    let config = DiffusionConfig::tiny();
    let device = Device::flex().autodiff();
    device.seed(3);
    let initial = config.init(&device);
    let batch = Batch::random(&config.io, batch_size, 3, 0, &device);
    let mut optim = adamw(&TrainConfig { weight_decay: 0.0, beta_2: 0.999, ..Default::default() });
    let mut policy = initial.clone();
    for _ in 0..steps {
        policy = step(policy, &mut optim, &batch, lr, 0.0).0;
    }
    (initial, policy, batch)
}

#[test]
fn ema_is_updated_and_differs_from_the_raw_weights() {
    let (initial, policy, _) = trained(5, 2, 1e-3);
    assert_eq!(policy.ema_updates, 5);
    let key = "unet.final_conv.weight";
    let (raw, ema, ema0) = (
        module_tensors(&policy.net).unwrap(),
        module_tensors(&policy.ema).unwrap(),
        module_tensors(&initial.ema).unwrap(),
    );
    // the EMA starts equal to the model ...
    assert_eq!(ema0[key], module_tensors(&initial.net).unwrap()[key]);
    // ... moves with it, but lags behind it
    assert_ne!(ema[key], ema0[key]);
    assert_ne!(ema[key], raw[key]);
    // and is never trained directly: it has no gradient-tracked parameters
    let grads_free = module_tensors(&policy.ema).unwrap().len();
    assert!(grads_free > 0);
    assert!(!policy.ema.unet.final_conv.weight.is_require_grad());
}

#[test]
fn predict_samples_with_the_ema_weights() {
    let (_, policy, batch) = trained(5, 2, 1e-3);
    let noise = policy.initial_noise(2, &batch.actions.device());
    let (obs, ins) = (&batch.observation, &batch.instruction);
    let predicted = policy.predict_with_noise(obs, ins, noise.clone());
    let with_ema = policy.sample(&policy.ema, obs, ins, noise.clone());
    let with_raw = policy.sample(&policy.net, obs, ins, noise);
    let diff =
        |a: &Tensor<3>, b: &Tensor<3>| (a.clone() - b.clone()).abs().max().into_scalar::<f32>();
    assert_eq!(diff(&predicted, &with_ema), 0.0);
    assert!(diff(&predicted, &with_raw) > 1e-6);
}
