//! Training losses.
//!
//! [`laplace_nll`] is paper Eq. 1, `L = 1/T Σ_t (√2 |a_t − a*_t| / σ_t + log σ_t)`: the
//! negative log-likelihood (up to the constant `log √2`) of a Laplace distribution with
//! standard deviation σ_t, one σ per time step shared by the action dimensions. We read
//! `|a_t − a*_t|` per action dimension and average over dimensions, as ACT's L1 does, so the
//! plain-L1 ablation ([`masked_l1`]) is on the same scale. Padded steps (past the end of an
//! episode) are excluded through the mask; T counts valid steps only.

use burn::prelude::*;

/// Bounds of the predicted log σ (docs/architecture.md, *Models*).
pub const LOG_SIGMA_CLAMP: (f64, f64) = (-10.0, 10.0);

/// Paper Eq. 1 averaged over valid steps, action dimensions and the batch.
///
/// # Shapes
/// - `pred`, `target`: `[batch, steps, action_dim]`
/// - `log_sigma`: `[batch, steps]` (clamped to [`LOG_SIGMA_CLAMP`] here)
/// - `valid`: `[batch, steps]`, 1 for a real step, 0 for padding
/// - returns `[1]`
pub fn laplace_nll(
    pred: Tensor<3>,
    log_sigma: Tensor<2>,
    target: Tensor<3>,
    valid: Tensor<2>,
) -> Tensor<1> {
    let [b, t, a] = pred.dims();
    assert_eq!(target.dims(), [b, t, a], "laplace_nll: target shape");
    assert_eq!(log_sigma.dims(), [b, t], "laplace_nll: log_sigma shape");
    assert_eq!(valid.dims(), [b, t], "laplace_nll: mask shape");
    let log_sigma = log_sigma.clamp(LOG_SIGMA_CLAMP.0, LOG_SIGMA_CLAMP.1);
    let abs_err = (pred - target).abs().mean_dim(2).squeeze_dim::<2>(2); // [b, t]
    let per_step = abs_err * (-log_sigma.clone()).exp() * std::f64::consts::SQRT_2 + log_sigma;
    masked_mean(per_step, valid)
}

/// Mean absolute error over valid steps (the "no uncertainty" ablation, and ACT's loss).
///
/// # Shapes
/// - `pred`, `target`: `[batch, steps, action_dim]`; `valid`: `[batch, steps]`; returns `[1]`.
pub fn masked_l1(pred: Tensor<3>, target: Tensor<3>, valid: Tensor<2>) -> Tensor<1> {
    let abs_err = (pred - target).abs().mean_dim(2).squeeze_dim::<2>(2);
    masked_mean(abs_err, valid)
}

/// Mean squared error over valid steps.
///
/// # Shapes
/// - `pred`, `target`: `[batch, steps, action_dim]`; `valid`: `[batch, steps]`; returns `[1]`.
pub fn masked_mse(pred: Tensor<3>, target: Tensor<3>, valid: Tensor<2>) -> Tensor<1> {
    let sq = (pred - target).powi_scalar(2).mean_dim(2).squeeze_dim::<2>(2);
    masked_mean(sq, valid)
}

/// `Σ valid·x / max(Σ valid, 1)`.
fn masked_mean(x: Tensor<2>, valid: Tensor<2>) -> Tensor<1> {
    let denom = valid.clone().sum().clamp_min(1.0);
    (x * valid).sum() / denom
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t3(v: Vec<f32>, s: [usize; 3], d: &Device) -> Tensor<3> {
        Tensor::from_data(TensorData::new(v, s), d)
    }
    fn t2(v: Vec<f32>, s: [usize; 2], d: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(v, s), d)
    }

    #[test]
    fn laplace_nll_matches_hand_computation() {
        let d = Device::flex();
        // one sequence, 3 steps (the last is padding), 2 action dims
        let pred = t3(vec![1.0, 2.0, 0.5, -1.0, 9.0, 9.0], [1, 3, 2], &d);
        let target = t3(vec![0.0, 2.0, 0.0, 0.0, 0.0, 0.0], [1, 3, 2], &d);
        let log_sigma = t2(vec![0.0, (2.0f32).ln(), 50.0], [1, 3], &d);
        let valid = t2(vec![1.0, 1.0, 0.0], [1, 3], &d);
        let got = laplace_nll(pred.clone(), log_sigma, target.clone(), valid.clone())
            .into_scalar::<f32>();
        // step 0: mean|Δ| = 0.5, σ = 1: √2·0.5 + 0; step 1: mean|Δ| = 0.75, σ = 2: √2·0.375 + ln 2
        let s2 = std::f32::consts::SQRT_2;
        let expect = (s2 * 0.5 + s2 * 0.375 + 2f32.ln()) / 2.0;
        assert!((got - expect).abs() < 1e-6, "{got} vs {expect}");
        let l1 = masked_l1(pred, target, valid).into_scalar::<f32>();
        assert!((l1 - 0.625).abs() < 1e-6, "{l1}");
    }

    #[test]
    fn log_sigma_is_clamped() {
        let d = Device::flex();
        let z = t3(vec![0.0; 2], [1, 1, 2], &d);
        let got = laplace_nll(z.clone(), t2(vec![-50.0], [1, 1], &d), z, t2(vec![1.0], [1, 1], &d));
        assert!((got.into_scalar::<f32>() + 10.0).abs() < 1e-6);
    }
}
