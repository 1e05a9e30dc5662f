//! Diffusion Policy: the EMA decay and noise schedules (training with the EMA is tested in
//! vip-train's `tests/diffusion.rs`).

use burn::prelude::*;
use vip_nn::policies::diffusion::squared_cosine_alphas_cumprod;
use vip_nn::policies::DiffusionConfig;

#[test]
fn ema_decay_follows_the_power_schedule() {
    let p = DiffusionConfig::tiny().init(&Device::flex());
    assert_eq!(p.ema_decay(1), 0.0);
    assert!((p.ema_decay(2) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-12);
    assert_eq!(p.ema_decay(10_000_000_000), 0.9999);
}

#[test]
fn squared_cosine_schedule() {
    let ac = squared_cosine_alphas_cumprod(100);
    assert_eq!(ac.len(), 100);
    assert!(ac.windows(2).all(|w| w[1] < w[0]));
    assert!(ac[0] > 0.999 && ac[99] < 1e-3);
}
