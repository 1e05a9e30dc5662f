//! The optimisation step training runs ([`step`]: loss, backward, PyTorch-style global-norm
//! gradient clipping, AdamW, [`Policy::after_step`]), and parameter identities that survive a
//! save/load so AdamW's state can be resumed.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer, MultiGradientsParams};
use burn::prelude::*;
use vip_nn::policy::{Batch, LossOutput, Policy};

use crate::config::TrainConfig;
use crate::error::{Result, TrainError};

/// AdamW with the run's settings. Gradient clipping is not burn's (per tensor) but
/// [`clip_global_norm`], applied before the step.
pub fn adamw(config: &TrainConfig) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_beta_1(config.beta_1)
        .with_beta_2(config.beta_2)
        .with_epsilon(config.epsilon)
        .with_weight_decay(config.weight_decay)
        .init()
}

/// What one [`step`] did.
#[derive(Debug, Clone)]
pub struct StepOutput {
    /// The loss of the batch (before the update) and its named parts.
    pub loss: LossOutput,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
}

/// One optimisation step, as the trainer runs it: loss on `batch`, backward,
/// [`clip_global_norm`] to `clip_norm` (0: off), AdamW at `lr`, [`Policy::after_step`].
/// `policy` must live on an autodiff device.
pub fn step<P: Policy>(
    policy: P,
    optimizer: &mut ModuleOptimizer,
    batch: &Batch,
    lr: f64,
    clip_norm: f32,
) -> (P, StepOutput) {
    let loss = policy.loss(batch);
    let mut grads = GradientsParams::from_grads(loss.total.backward(), &policy);
    let grad_norm = clip_global_norm(&policy, &mut grads, clip_norm);
    let policy = optimizer.step(lr, policy, grads).after_step();
    (policy, StepOutput { loss, grad_norm })
}

/// [`step`] with the batch split over `devices` (data parallelism; `devices[0]` is the policy's
/// own). Replica k, the policy forked onto `devices[k]`, takes the k-th of `devices.len()`
/// near-equal shares of the rows, its device seeded with `seed(k)` first. Each share's gradient
/// is weighted by its share of the samples and all are summed on the policy's device by burn's
/// [`MultiGradientsParams`]; clipping and AdamW then run there as in [`step`]. As with PyTorch's
/// `DistributedDataParallel`, this equals [`step`] on the whole batch when the loss is a mean over
/// samples (VIRT's is a mean over valid action steps: equal when every step of the chunk is
/// valid). The reported loss is the same weighting of the replicas' losses.
pub fn step_parallel<P: Policy>(
    policy: P,
    optimizer: &mut ModuleOptimizer,
    batch: &Batch,
    devices: &[Device],
    seed: impl Fn(usize) -> u64,
    lr: f64,
    clip_norm: f32,
) -> (P, StepOutput) {
    let rows = batch.actions.dims()[0];
    let k = devices.len().clamp(1, rows.max(1));
    if k == 1 {
        devices[0].seed(seed(0));
        return step(policy, optimizer, batch, lr, clip_norm);
    }
    let mut multi = MultiGradientsParams::default();
    let mut loss: Option<LossOutput> = None;
    let home = &devices[0];
    for (i, device) in devices.iter().take(k).enumerate() {
        let (start, end) = (i * rows / k, (i + 1) * rows / k);
        let weight = (end - start) as f32 / rows as f32;
        let replica = if i == 0 { policy.clone() } else { policy.clone().fork(device) };
        device.seed(seed(i));
        let part = replica.loss(&batch.rows(start, end - start, device));
        let grads = GradientsParams::from_grads((part.total.clone() * weight).backward(), &replica);
        multi.grads.push((grads, device.clone()));
        let scaled = |t: Tensor<1>| t.to_device(home).detach() * weight;
        loss = Some(match loss {
            None => LossOutput {
                total: scaled(part.total),
                parts: part.parts.into_iter().map(|(n, t)| (n, scaled(t))).collect(),
            },
            Some(acc) => LossOutput {
                total: acc.total + scaled(part.total),
                parts: acc
                    .parts
                    .into_iter()
                    .zip(part.parts)
                    .map(|((n, a), (_, t))| (n, a + scaled(t)))
                    .collect(),
            },
        });
    }
    let mut gather = Gather { multi, home, grads: GradientsParams::new() };
    policy.visit(&mut gather);
    let mut grads = gather.grads;
    let grad_norm = clip_global_norm(&policy, &mut grads, clip_norm);
    let policy = optimizer.step(lr, policy, grads).after_step();
    (policy, StepOutput { loss: loss.expect("at least one device"), grad_norm })
}

/// Sums each parameter's gradients from every replica onto `home`.
struct Gather<'a> {
    multi: MultiGradientsParams,
    home: &'a Device,
    grads: GradientsParams,
}

impl ModuleVisitor for Gather<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some((g, _)) = self.multi.remove::<D>(param.id) {
            self.grads.register(param.id, g.to_device(self.home));
        }
    }
}

struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    total: Option<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let sq = g.square().sum();
            self.total = Some(match self.total.take() {
                Some(t) => t + sq,
                None => sq,
            });
        }
    }
}

struct Scale<'a> {
    grads: &'a mut GradientsParams,
    factor: f32,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register(param.id, g * self.factor);
        }
    }
}

/// Scales all gradients so their joint L2 norm is at most `max_norm` (PyTorch's
/// `clip_grad_norm_`, factor `max_norm / (norm + 1e-6)`). Returns the norm before clipping.
pub fn clip_global_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f32) -> f32 {
    let mut v = SquaredNorm { grads, total: None };
    module.visit(&mut v);
    let norm = v.total.map(|t| t.into_scalar::<f32>().sqrt()).unwrap_or(0.0);
    if max_norm > 0.0 && norm > max_norm {
        module.visit(&mut Scale { grads, factor: max_norm / (norm + 1e-6) });
    }
    norm
}

struct CollectIds(Vec<u64>);

impl ModuleVisitor for CollectIds {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.id.val());
    }
}

/// Identities of the module's float parameters, in visiting order (the optimiser's state is
/// keyed by them).
pub fn param_ids<M: Module>(module: &M) -> Vec<u64> {
    let mut c = CollectIds(Vec::new());
    module.visit(&mut c);
    c.0
}

struct AssignIds<'a> {
    ids: &'a [u64],
    next: usize,
}

impl ModuleMapper for AssignIds<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let id = self.ids.get(self.next).copied();
        self.next += 1;
        match id {
            Some(id) => {
                let (_, value, mapper) = param.consume();
                Param::from_mapped_value(ParamId::from(id), value, mapper)
            }
            None => param,
        }
    }
}

/// Gives the module's float parameters the identities `ids` (from [`param_ids`] of the same
/// architecture), so a saved optimiser state applies to a freshly loaded model.
pub fn with_param_ids<M: Module>(module: M, ids: &[u64]) -> Result<M> {
    let n = param_ids(&module).len();
    if n != ids.len() {
        return Err(TrainError::Usage(format!(
            "training state lists {} parameters, the model has {n}: resume with the same model config",
            ids.len()
        )));
    }
    Ok(module.map(&mut AssignIds { ids, next: 0 }))
}
