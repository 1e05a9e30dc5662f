//! Finite-difference gradient checks, used by the tests of every model.
//!
//! Central differences `(f(θ + ε) − f(θ − ε)) / 2ε` on randomly chosen parameter elements
//! (and input elements) against burn's autodiff gradients. Run them on a device configured
//! for f64 (see [`f64_device`]) so that ε can be small without round-off dominating.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::prelude::*;
use burn::tensor::FloatDType;
use rand::{Rng, SeedableRng};

/// The flex device with f64 as its default float type, with autodiff. The first call
/// configures the (process-wide) flex device, so call it before any other tensor is made.
pub fn f64_device() -> Device {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let mut d = Device::flex();
        // Already initialised by an earlier tensor: the checks then run in that precision.
        let _ = d.configure(FloatDType::F64);
    });
    Device::flex().autodiff()
}

/// Worst agreement seen by a gradient check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GradCheckReport {
    /// Number of elements probed.
    pub probes: usize,
    /// Largest `|analytic − numeric| / max(|analytic|, |numeric|, 1e-3)` over the probes.
    pub max_rel_err: f64,
    /// Analytic and numeric derivative at the worst probe.
    pub worst: (f64, f64),
}

struct GradCollector<'a> {
    grads: &'a burn::tensor::Gradients,
    out: Vec<Vec<f64>>,
}

impl ModuleVisitor for GradCollector<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val();
        let numel = value.shape().num_elements();
        let g = value
            .grad(self.grads)
            .map(|g| g.into_data().convert::<f64>().try_to_vec::<f64>().expect("f64 grad"))
            .unwrap_or_else(|| vec![0.0; numel]);
        self.out.push(g);
    }
}

struct Perturb {
    target: usize,
    element: usize,
    delta: f64,
    seen: usize,
}

impl ModuleMapper for Perturb {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let index = self.seen;
        self.seen += 1;
        if index != self.target {
            return param;
        }
        let (element, delta) = (self.element, self.delta);
        param.map(|t| {
            let shape = t.shape();
            let mut bump = vec![0f64; shape.num_elements()];
            bump[element] = delta;
            let bump =
                Tensor::<D>::from_data(TensorData::new(bump, shape), &t.device()).cast(t.dtype());
            t.detach() + bump
        })
    }
}

/// Checks the gradient of `loss(module)` with respect to `probes` random parameter elements.
/// `module` must live on an autodiff device.
pub fn check_param_gradients<M: Module + Clone>(
    module: &M,
    loss: impl Fn(&M) -> Tensor<1>,
    probes: usize,
    eps: f64,
    seed: u64,
) -> GradCheckReport {
    let grads = loss(module).backward();
    let mut collector = GradCollector { grads: &grads, out: Vec::new() };
    module.visit(&mut collector);
    let analytic = collector.out;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let candidates: Vec<usize> = (0..analytic.len()).filter(|&i| !analytic[i].is_empty()).collect();
    let eval = |target: usize, element: usize, delta: f64| -> f64 {
        let m = module.clone().map(&mut Perturb { target, element, delta, seen: 0 });
        loss(&m).into_data().convert::<f64>().try_to_vec::<f64>().expect("scalar")[0]
    };
    let mut worst = 0f64;
    let mut worst_pair = (0.0, 0.0);
    for _ in 0..probes {
        let target = candidates[rng.gen_range(0..candidates.len())];
        let element = rng.gen_range(0..analytic[target].len());
        let numeric = (eval(target, element, eps) - eval(target, element, -eps)) / (2.0 * eps);
        let a = analytic[target][element];
        let rel = (a - numeric).abs() / a.abs().max(numeric.abs()).max(1e-3);
        if rel >= worst {
            worst = rel;
            worst_pair = (a, numeric);
        }
    }
    GradCheckReport { probes, max_rel_err: worst, worst: worst_pair }
}

/// Checks the gradient of `loss(x)` with respect to `probes` random elements of `x`.
pub fn check_input_gradient<const D: usize>(
    x: Tensor<D>,
    loss: impl Fn(Tensor<D>) -> Tensor<1>,
    probes: usize,
    eps: f64,
    seed: u64,
) -> GradCheckReport {
    let x = x.detach().require_grad();
    let grads = loss(x.clone()).backward();
    let analytic = x.grad(&grads).expect("input takes part in the loss");
    let analytic = analytic.into_data().convert::<f64>().try_to_vec::<f64>().expect("f64");
    let shape = x.shape();
    let base = x.to_data().convert::<f64>().try_to_vec::<f64>().expect("f64");
    let device = x.device();
    let dtype = x.dtype();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let eval = |element: usize, delta: f64| -> f64 {
        let mut v = base.clone();
        v[element] += delta;
        let xp = Tensor::<D>::from_data(TensorData::new(v, shape.clone()), &device).cast(dtype);
        loss(xp).into_data().convert::<f64>().try_to_vec::<f64>().expect("scalar")[0]
    };
    let mut worst = 0f64;
    let mut worst_pair = (0.0, 0.0);
    for _ in 0..probes {
        let element = rng.gen_range(0..base.len());
        let numeric = (eval(element, eps) - eval(element, -eps)) / (2.0 * eps);
        let a = analytic[element];
        let rel = (a - numeric).abs() / a.abs().max(numeric.abs()).max(1e-3);
        if rel >= worst {
            worst = rel;
            worst_pair = (a, numeric);
        }
    }
    GradCheckReport { probes, max_rel_err: worst, worst: worst_pair }
}
