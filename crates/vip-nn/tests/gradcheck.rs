//! Finite-difference gradient checks (f64 on flex) of the loss and one block of each model.

use burn::prelude::*;
use burn::tensor::Distribution;
use vip_nn::gradcheck::{check_input_gradient, check_param_gradients, f64_device};
use vip_nn::loss::laplace_nll;
use vip_nn::vit::BlockConfig;

const TOL: f64 = 1e-5;

/// burn's random stream is process-wide and `project` reseeds it on every call: two
/// tests drawing at once would change the projection between the two sides of a finite
/// difference. The tests of this file therefore run one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The turn of one test, and the f64 device it checks on.
fn serial_f64() -> (std::sync::MutexGuard<'static, ()>, Device) {
    (SERIAL.lock().unwrap_or_else(|poisoned| poisoned.into_inner()), f64_device())
}

/// A fixed random projection so that a block's output becomes a scalar loss.
fn project<const D: usize>(y: Tensor<D>, seed: u64) -> Tensor<1> {
    let d = y.device();
    d.seed(seed);
    let w = Tensor::<D>::random(y.shape(), Distribution::Normal(0.0, 1.0), &d);
    (y * w).sum()
}

/// Checks the gradients of `forward(block, x)` (projected to a scalar with `seeds[0]`) with
/// respect to the parameters of `block` and to `x` (probes drawn with `seeds[1]`, `seeds[2]`);
/// a failure names `what` and then `params` or `input`.
fn check_block<M: Module + Clone, const D: usize, const E: usize>(
    what: &str,
    block: &M,
    x: Tensor<D>,
    forward: impl Fn(&M, Tensor<D>) -> Tensor<E>,
    [projection, params, input]: [u64; 3],
) {
    let xi = x.clone();
    let loss = |b: &M| project(forward(b, xi.clone()), projection);
    let r = check_param_gradients(block, loss, 30, 1e-6, params);
    assert!(r.max_rel_err < TOL, "{what}params: {r:?}");
    let r = check_input_gradient(x, |x| project(forward(block, x), projection), 10, 1e-6, input);
    assert!(r.max_rel_err < TOL, "{what}input: {r:?}");
}

#[test]
fn f64_device_is_f64() {
    let (_serial, d) = serial_f64();
    assert_eq!(Tensor::<1>::zeros([2], &d).dtype(), burn::tensor::DType::F64);
}

#[test]
fn laplace_nll_gradients() {
    let (_serial, d) = serial_f64();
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
    let (_serial, d) = serial_f64();
    d.seed(4);
    let block = BlockConfig::new(8, 2, 16).with_layer_scale_init(0.7).init(&d);
    let x = Tensor::<3>::random([2, 5, 8], Distribution::Normal(0.0, 1.0), &d);
    check_block("", &block, x, |b, x| b.forward(x), [9, 5, 6]);
}

#[test]
fn gradcheck_detects_a_wrong_gradient() {
    let (_serial, d) = serial_f64();
    // d/dx of detach(x)·x as autodiff sees it is x; the true derivative of x² is 2x.
    let x = Tensor::<1>::from_data(TensorData::new(vec![1.0f64, -2.0, 3.0], [3]), &d);
    let r = check_input_gradient(x, |x| (x.clone().detach() * x).sum(), 3, 1e-6, 0);
    assert!((r.max_rel_err - 0.5).abs() < 1e-6, "{r:?}");
}

#[test]
fn detr_decoder_layer_gradients() {
    let (_serial, d) = serial_f64();
    use vip_nn::transformer::TransformerLayerConfig;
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
        l.forward(tgt.clone(), qpos.clone(), mem, mpos.clone(), Some(pad.clone())).0
    };
    check_block("memory ", &layer, mem, f, [13, 14, 15]);
}

#[test]
fn resnet_basic_block_gradients() {
    let (_serial, d) = serial_f64();
    use vip_nn::resnet::{BasicBlockConfig, NormKind};
    for (seed, norm) in [(16, NormKind::Batch), (17, NormKind::Group)] {
        d.seed(seed);
        // stride 2 with a projection shortcut: every part of the block is exercised
        let block = BasicBlockConfig::new(4, 16, 2, norm).init(&d);
        let x = Tensor::<4>::random([2, 4, 6, 6], Distribution::Normal(0.0, 1.0), &d);
        check_block(&format!("{norm:?} "), &block, x, |b, x| b.forward(x), [18, 19, 20]);
    }
}

#[test]
fn unet_residual_block_gradients() {
    let (_serial, d) = serial_f64();
    use vip_nn::unet1d::ResidualBlock1dConfig;
    d.seed(21);
    // in != out: the 1x1 residual projection is exercised too
    let block = ResidualBlock1dConfig::new(4, 8, 6, 5, 4).init(&d);
    let x = Tensor::<3>::random([2, 4, 8], Distribution::Normal(0.0, 1.0), &d);
    let cond = Tensor::<2>::random([2, 6], Distribution::Normal(0.0, 1.0), &d);
    let xi = x.clone();
    check_block("", &block, x, |b, x| b.forward(x, cond.clone()), [22, 23, 24]);
    let r = check_input_gradient(cond, |c| project(block.forward(xi.clone(), c), 22), 10, 1e-6, 25);
    assert!(r.max_rel_err < TOL, "condition: {r:?}");
}
