//! Finite-difference gradient checks (f64 on flex) of the loss and one block of each model.

use burn::prelude::*;
use burn::tensor::Distribution;
use vip_nn::gradcheck::{check_input_gradient, check_param_gradients, f64_device};
use vip_nn::loss::laplace_nll;
use vip_nn::vit::BlockConfig;

const TOL: f64 = 1e-5;

/// burn's random stream is process-wide and `project3`/`project4` reseed it on every call: two
/// tests drawing at once would change the projection between the two sides of a finite
/// difference. The tests of this file therefore run one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A fixed random projection so that a block's output becomes a scalar loss.
fn project3(y: Tensor<3>, seed: u64) -> Tensor<1> {
    let d = y.device();
    d.seed(seed);
    let w = Tensor::<3>::random(y.shape(), Distribution::Normal(0.0, 1.0), &d);
    (y * w).sum()
}

#[test]
fn f64_device_is_f64() {
    let _serial = serial();
    let d = f64_device();
    assert_eq!(Tensor::<1>::zeros([2], &d).dtype(), burn::tensor::DType::F64);
}

#[test]
fn laplace_nll_gradients() {
    let _serial = serial();
    let d = f64_device();
    d.seed(1);
    let target = Tensor::<3>::random([2, 4, 3], Distribution::Normal(0.0, 1.0), &d);
    let pred = Tensor::<3>::random([2, 4, 3], Distribution::Normal(0.0, 1.0), &d);
    let log_sigma = Tensor::<2>::random([2, 4], Distribution::Uniform(-1.0, 1.0), &d);
    let valid = Tensor::<2>::from_data(
        TensorData::new(vec![1.0f64, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0], [2, 4]),
        &d,
    );
    let (t, ls, v) = (target.clone(), log_sigma.clone(), valid.clone());
    let r = check_input_gradient(
        pred.clone(),
        |p| laplace_nll(p, ls.clone(), t.clone(), v.clone()),
        20,
        1e-6,
        2,
    );
    assert!(r.max_rel_err < TOL, "d/d pred: {r:?}");
    let r = check_input_gradient(
        log_sigma,
        |s| laplace_nll(pred.clone(), s, target.clone(), valid.clone()),
        8,
        1e-6,
        3,
    );
    assert!(r.max_rel_err < TOL, "d/d log_sigma: {r:?}");
}

#[test]
fn vit_block_gradients() {
    let _serial = serial();
    let d = f64_device();
    d.seed(4);
    let block = BlockConfig::new(8, 2, 16).with_layer_scale_init(0.7).init(&d);
    let x = Tensor::<3>::random([2, 5, 8], Distribution::Normal(0.0, 1.0), &d);
    let xi = x.clone();
    let r = check_param_gradients(&block, |b| project3(b.forward(xi.clone()), 9), 30, 1e-6, 5);
    assert!(r.max_rel_err < TOL, "params: {r:?}");
    let r = check_input_gradient(x, |x| project3(block.forward(x), 9), 10, 1e-6, 6);
    assert!(r.max_rel_err < TOL, "input: {r:?}");
}

#[test]
fn gradcheck_detects_a_wrong_gradient() {
    let _serial = serial();
    // d/dx of detach(x)·x as autodiff sees it is x; the true derivative of x² is 2x.
    let d = f64_device();
    let x = Tensor::<1>::from_data(TensorData::new(vec![1.0f64, -2.0, 3.0], [3]), &d);
    let r = check_input_gradient(x, |x| (x.clone().detach() * x).sum(), 3, 1e-6, 0);
    assert!((r.max_rel_err - 0.5).abs() < 1e-6, "{r:?}");
}

#[test]
fn detr_decoder_layer_gradients() {
    let _serial = serial();
    use vip_nn::transformer::TransformerLayerConfig;
    let d = f64_device();
    d.seed(12);
    let layer = TransformerLayerConfig::new(8, 2, 16).with_dropout(0.0).init_decoder(&d);
    let rnd = |s: [usize; 3]| Tensor::<3>::random(s, Distribution::Normal(0.0, 1.0), &d);
    let (tgt, qpos, mem, mpos) = (rnd([2, 3, 8]), rnd([2, 3, 8]), rnd([2, 5, 8]), rnd([2, 5, 8]));
    let pad = Tensor::<2>::from_data(
        TensorData::new(vec![0.0f64, 0., 0., 0., 1., 0., 0., 0., 0., 0.], [2, 5]),
        &d,
    )
    .greater_elem(0.5);
    let f = |l: &vip_nn::transformer::DecoderLayer, mem: Tensor<3>| {
        project3(l.forward(tgt.clone(), qpos.clone(), mem, mpos.clone(), Some(pad.clone())), 13)
    };
    let r = check_param_gradients(&layer, |l| f(l, mem.clone()), 30, 1e-6, 14);
    assert!(r.max_rel_err < TOL, "params: {r:?}");
    let r = check_input_gradient(mem.clone(), |m| f(&layer, m), 10, 1e-6, 15);
    assert!(r.max_rel_err < TOL, "memory: {r:?}");
}

fn project4(y: Tensor<4>, seed: u64) -> Tensor<1> {
    let d = y.device();
    d.seed(seed);
    let w = Tensor::<4>::random(y.shape(), Distribution::Normal(0.0, 1.0), &d);
    (y * w).sum()
}

#[test]
fn resnet_basic_block_gradients() {
    let _serial = serial();
    use vip_nn::resnet::{BasicBlockConfig, NormKind};
    let d = f64_device();
    for (seed, norm) in [(16, NormKind::Batch), (17, NormKind::Group)] {
        d.seed(seed);
        // stride 2 with a projection shortcut: every part of the block is exercised
        let block = BasicBlockConfig::new(4, 16, 2, norm).init(&d);
        let x = Tensor::<4>::random([2, 4, 6, 6], Distribution::Normal(0.0, 1.0), &d);
        let xi = x.clone();
        let r =
            check_param_gradients(&block, |b| project4(b.forward(xi.clone()), 18), 30, 1e-6, 19);
        assert!(r.max_rel_err < TOL, "{norm:?} params: {r:?}");
        let r = check_input_gradient(x, |x| project4(block.forward(x), 18), 10, 1e-6, 20);
        assert!(r.max_rel_err < TOL, "{norm:?} input: {r:?}");
    }
}

#[test]
fn unet_residual_block_gradients() {
    let _serial = serial();
    use vip_nn::unet1d::ResidualBlock1dConfig;
    let d = f64_device();
    d.seed(21);
    // in != out: the 1x1 residual projection is exercised too
    let block = ResidualBlock1dConfig::new(4, 8, 6, 5, 4).init(&d);
    let x = Tensor::<3>::random([2, 4, 8], Distribution::Normal(0.0, 1.0), &d);
    let cond = Tensor::<2>::random([2, 6], Distribution::Normal(0.0, 1.0), &d);
    let (xi, ci) = (x.clone(), cond.clone());
    let r = check_param_gradients(
        &block,
        |b| project3(b.forward(xi.clone(), ci.clone()), 22),
        30,
        1e-6,
        23,
    );
    assert!(r.max_rel_err < TOL, "params: {r:?}");
    let r = check_input_gradient(x, |x| project3(block.forward(x, cond.clone()), 22), 10, 1e-6, 24);
    assert!(r.max_rel_err < TOL, "input: {r:?}");
    let r = check_input_gradient(ci, |c| project3(block.forward(xi.clone(), c), 22), 10, 1e-6, 25);
    assert!(r.max_rel_err < TOL, "condition: {r:?}");
}
