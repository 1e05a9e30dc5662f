//! The training loop shared by `vip pretrain` and `vip finetune`.
//!
//! Step `n` (0-based): reseed burn's random stream with (seed, n) (pixel masks, dropout,
//! CVAE and diffusion noise), take batch `n` from the loader, loss, backward, global-norm
//! clipping, AdamW at the scheduled learning rate, `Policy::after_step` (all of it
//! [`crate::optim::step`]). Everything random is a function of (seed, n), so `--resume` from a
//! checkpoint repeats the losses of an uninterrupted run.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::prelude::*;
use serde::Serialize;
use vip_nn::checkpoint;
use vip_nn::import::{module_tensor_shapes, VitFormat};
use vip_nn::policies::{AnyPolicy, PolicyConfig, Transfer};
use vip_nn::policy::scalar;
use vip_nn::DeviceSpec;

use crate::config::{Stage, TrainConfig};
use crate::data::{Loader, TrainData};
use crate::error::{Result, TrainError};
use crate::optim::{adamw, param_ids, step_parallel, with_param_ids, StepOutput};
use crate::run::{
    resolve_checkpoint, CheckpointContent, EncoderWeights, RunDir, RunMeta, TrainingState, FRESH,
    FROM_CHECKPOINT, FROM_ENCODER_WEIGHTS, MODEL_FILE, RUN_FORMAT,
};
use vip_nn::checkpoint::InstructionMode;

/// A new training run.
#[derive(Debug, Clone)]
pub struct TrainPlan {
    /// Training datasets (the first one's statistics normalise all).
    pub datasets: Vec<PathBuf>,
    /// The policy (data-dependent shapes are filled in from the datasets).
    pub policy: PolicyConfig,
    /// Training settings.
    pub train: TrainConfig,
    /// Run folder to create.
    pub out: PathBuf,
    /// Initialise parameters with these name prefixes from a checkpoint (fine-tuning from a
    /// pre-trained model); `None`: from scratch.
    pub init_from: Option<PathBuf>,
    /// What to load from `init_from` ([`PolicyConfig::transfer_prefixes`]).
    pub transfer: Transfer,
    /// Memory-map decoded frames from this folder (see `vip_data::frames`).
    pub cache_dir: Option<PathBuf>,
    /// Start the ViT encoder from these weights (DINOv2 layouts, `vip_nn::import`), before
    /// `init_from`; VIRT only.
    pub encoder_weights: Option<PathBuf>,
    /// Their layout (`None`: detected from the keys).
    pub encoder_format: Option<VitFormat>,
}

/// What [`train`] reports as it goes.
#[derive(Debug, Clone)]
pub enum TrainEvent {
    /// Data and model are ready; steps `start..total` will run.
    Started {
        /// First step to run.
        start: usize,
        /// Total steps of the run.
        total: usize,
        /// Training samples in the mix.
        samples: usize,
        /// Model parameters.
        parameters: usize,
    },
    /// A step finished.
    Step(StepMetrics),
    /// A checkpoint was written.
    Checkpoint(PathBuf),
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct StepMetrics {
    /// Steps done.
    pub step: usize,
    /// The loss the optimiser minimised.
    pub loss: f32,
    /// Named loss components (`l1`, `nll`, `kl`, `stage`, …).
    pub parts: Vec<(String, f32)>,
    /// Learning rate of this step.
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    /// Fraction of flows masked by the schedule (α_n; pre-training).
    pub flow_mask: f64,
    /// Training samples per second since the start of this call.
    pub samples_per_s: f64,
    /// Fraction of wall time spent waiting for data since the start of this call.
    pub data_wait_fraction: f64,
    /// Seconds since the start of this call.
    pub elapsed_s: f64,
}

/// What a finished call of [`train`] did.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    /// The run folder.
    pub run: PathBuf,
    /// Stage.
    pub stage: Stage,
    /// Steps done in total.
    pub steps: usize,
    /// Steps run by this call.
    pub steps_this_call: usize,
    /// Loss of the last step.
    pub final_loss: f32,
    /// Mean loss of the first and last tenth of this call's steps.
    pub loss_first_tenth: f32,
    /// See `loss_first_tenth`.
    pub loss_last_tenth: f32,
    /// Training samples per second.
    pub samples_per_s: f64,
    /// Fraction of wall time spent waiting for data.
    pub data_wait_fraction: f64,
    /// Seconds of this call.
    pub seconds: f64,
    /// The newest checkpoint (`model.safetensors`).
    pub checkpoint: PathBuf,
}

/// Starts a new run (see [`TrainPlan`]); `stop_after` ends this call early after that many
/// steps in total (the run can then be resumed).
pub fn train(
    plan: &TrainPlan,
    stop_after: Option<usize>,
    on_event: &mut dyn FnMut(&TrainEvent),
) -> Result<TrainSummary> {
    // Settings and shapes first: nothing is read, built or started on a bad number.
    plan.train.validate()?;
    plan.policy.validate()?;
    if plan.train.stage == Stage::Finetune && plan.train.instruction == InstructionMode::Text {
        plan.policy.clone().with_text_dim(1)?; // only VIRT reads text: say so before any data
    }
    let stages = plan.policy.stages();
    let data = TrainData::open(
        &plan.datasets,
        &plan.train,
        plan.policy.io(),
        stages,
        plan.cache_dir.as_deref(),
    )?;
    // The data decides the policy's shapes and whether it reads text.
    let mut policy_config = plan.policy.clone().with_text_dim(data.text_dim())?;
    *policy_config.io_mut() = data.io.clone();
    policy_config.validate()?;
    let (load, keep_fresh) = policy_config.transfer_prefixes(plan.transfer);
    let strings = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let init_from = plan.init_from.as_ref().map(|p| resolve_checkpoint(p)).transpose()?;
    if plan.encoder_weights.is_some() && policy_config.kind() != "virt" {
        return Err(TrainError::Usage(format!(
            "--encoder-weights loads ViT weights: a {} policy has a ResNet backbone (only virt has a ViT)",
            policy_config.kind()
        )));
    }
    let mut encoder_weights =
        plan.encoder_weights.as_deref().map(EncoderWeights::hash).transpose()?;
    if let (Some(w), Some(f)) = (&mut encoder_weights, plan.encoder_format) {
        w.format = f.to_string();
    }
    let mut meta = RunMeta {
        format: RUN_FORMAT,
        stage: plan.train.stage,
        datasets: plan.datasets.clone(),
        policy: policy_config,
        train: plan.train.clone(),
        init_prefixes: if init_from.is_some() { strings(load) } else { vec![] },
        init_fresh: if init_from.is_some() { strings(keep_fresh) } else { vec![] },
        init_from,
        encoder_weights,
        started_from: Default::default(),
    };
    // Build the model (and check the pre-trained weights) before creating anything.
    let (from, record) = fresh_start(&meta)?;
    (meta.encoder_weights, meta.started_from) = record;
    let run = RunDir::create(&plan.out, &meta)?;
    run_loop(&run, &meta, Arc::new(data), from, stop_after, on_event)
}

/// What [`fresh_start`] loaded: the encoder weights with their detected layout, and where each
/// top-level module started ([`RunMeta::started_from`]).
type StartRecord = (Option<EncoderWeights>, BTreeMap<String, String>);

/// Step 0 of a run: the policy initialised from the run's seed, its encoder loaded from
/// `encoder_weights` and then its pre-trained prefixes from `init_from`, and a new optimiser.
fn fresh_start(meta: &RunMeta) -> Result<(LoopStart, StartRecord)> {
    let device = devices(&meta.train)?.remove(0);
    device.seed(meta.train.seed);
    let mut policy = meta.policy.init(&device)?;
    let mut sources: BTreeMap<String, &str> =
        module_tensor_shapes(&policy).into_keys().map(|k| (k, FRESH)).collect();
    let mut encoder_weights = meta.encoder_weights.clone();
    if let Some(w) = &mut encoder_weights {
        w.check_unchanged()?;
        let given = (!w.format.is_empty()).then(|| w.format.parse::<VitFormat>()).transpose()?;
        let (loaded, format) = policy.load_encoder(&w.path, given).map_err(|e| {
            TrainError::Usage(format!("--encoder-weights {}: {e}", w.path.display()))
        })?;
        policy = loaded;
        w.format = format.to_string();
        for (key, from) in sources.iter_mut() {
            if key.starts_with("encoder.") {
                *from = FROM_ENCODER_WEIGHTS;
            }
        }
    }
    if let Some(path) = &meta.init_from {
        let prefixes: Vec<&str> = meta.init_prefixes.iter().map(String::as_str).collect();
        let keep_fresh: Vec<&str> = meta.init_fresh.iter().map(String::as_str).collect();
        policy = checkpoint::load_partial(policy, path, &prefixes, &keep_fresh).map_err(|e| {
            TrainError::Usage(format!(
                "initialising from {}: {e} (was it trained with the same preset?)",
                path.display()
            ))
        })?;
        for (key, from) in sources.iter_mut() {
            if checkpoint::is_transferred(key, &prefixes, &keep_fresh) {
                *from = FROM_CHECKPOINT;
            }
        }
    }
    let start = LoopStart { policy, optim: adamw(&meta.train), step: 0, elapsed_s: 0.0 };
    Ok((start, (encoder_weights, by_module(&sources))))
}

/// Where each parameter started, said per module: each top-level module once when all of its
/// parameters share a source, else its sub-modules (recursively, down to single tensors).
fn by_module(sources: &BTreeMap<String, &str>) -> BTreeMap<String, String> {
    fn split(prefix: &str, keys: &[(&str, &str)], out: &mut BTreeMap<String, String>) {
        let source = keys[0].1;
        let leaf = keys.iter().all(|(k, _)| k.is_empty());
        if !prefix.is_empty() && (leaf || keys.iter().all(|(_, s)| *s == source)) {
            out.insert(prefix.to_string(), source.to_string());
            return;
        }
        let mut groups: BTreeMap<&str, Vec<(&str, &str)>> = BTreeMap::new();
        for &(key, source) in keys {
            let (head, rest) = key.split_once('.').unwrap_or((key, ""));
            groups.entry(head).or_default().push((rest, source));
        }
        for (head, keys) in groups {
            let name =
                if prefix.is_empty() { head.to_string() } else { format!("{prefix}.{head}") };
            split(&name, &keys, out);
        }
    }
    let keys: Vec<(&str, &str)> = sources.iter().map(|(k, s)| (k.as_str(), *s)).collect();
    let mut out = BTreeMap::new();
    if !keys.is_empty() {
        split("", &keys, &mut out);
    }
    out
}

/// Continues a run from its `last` checkpoint with the settings in its `run.json`; a run killed
/// before its first checkpoint starts again from step 0 (every step is a function of the seed,
/// so the result is the uninterrupted run's).
pub fn resume(
    root: &Path,
    cache_dir: Option<&Path>,
    on_devices: Option<&[DeviceSpec]>,
    stop_after: Option<usize>,
    on_event: &mut dyn FnMut(&TrainEvent),
) -> Result<TrainSummary> {
    let (run, mut meta) = RunDir::open(root)?;
    run.clean_partial();
    let last = match run.last() {
        Some(dir) => Some((RunDir::training_state(&dir)?, dir)),
        None => None,
    };
    if let Some((state, dir)) = &last {
        if state.step >= meta.train.steps {
            // Finished already (killed after its last checkpoint, or run twice): nothing to do.
            return Ok(finished_summary(&run, &meta, dir));
        }
    }
    let in_run = |e: TrainError| TrainError::Usage(format!("{}: run.json: {e}", root.display()));
    let moved = on_devices.filter(|d| *d != meta.train.devices.as_slice());
    if let Some(devices) = moved {
        // Checkpoints do not depend on the device: the run continues where it is told to.
        meta.train.devices = devices.to_vec();
    }
    meta.train.validate().map_err(in_run)?;
    if moved.is_some() {
        run.save_meta(&meta)?; // run.json says where the run trains now
    }
    meta.policy.validate().map_err(|e| in_run(e.into()))?;
    let data = TrainData::open(
        &meta.datasets,
        &meta.train,
        meta.policy.io(),
        meta.policy.stages(),
        cache_dir,
    )?;
    if &data.io != meta.policy.io() {
        return Err(TrainError::Usage(format!(
            "{}: the datasets no longer match the run's shapes",
            root.display()
        )));
    }
    let from = match last {
        None => fresh_start(&meta)?.0,
        Some((state, last)) => {
            let device = devices(&meta.train)?.remove(0);
            let loaded = checkpoint::load(&last.join(MODEL_FILE), &device)?;
            if let (Some(spec), Some(enc)) = (&loaded.spec, &data.text) {
                // The encoder at hand must be the one the run was trained with.
                vip_nn::runner::check_text_encoder(spec, meta.policy.text_dim(), enc)
                    .map_err(|e| TrainError::Usage(format!("{}: {e}", root.display())))?;
            }
            let policy = with_param_ids(loaded.policy, &state.param_ids)?;
            let opt_path = last.join("training_state/optimizer.bpk");
            let optim = adamw(&meta.train)
                .load(&opt_path)
                .map_err(|e| TrainError::Usage(format!("{}: {e:?}", opt_path.display())))?;
            LoopStart { policy, optim, step: state.step, elapsed_s: state.elapsed_s }
        }
    };
    run_loop(&run, &meta, Arc::new(data), from, stop_after, on_event)
}

/// The summary of a run that has done all its steps, from its `metrics.jsonl`.
fn finished_summary(run: &RunDir, meta: &RunMeta, last: &Path) -> TrainSummary {
    let losses: Vec<f32> = std::fs::read_to_string(run.metrics_path())
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["loss"].as_f64())
        .map(|x| x as f32)
        .collect();
    let (first, last_tenth) = tenths(&losses);
    TrainSummary {
        run: run.root.clone(),
        stage: meta.train.stage,
        steps: meta.train.steps,
        steps_this_call: 0,
        final_loss: losses.last().copied().unwrap_or(f32::NAN),
        loss_first_tenth: first,
        loss_last_tenth: last_tenth,
        samples_per_s: 0.0,
        data_wait_fraction: 0.0,
        seconds: 0.0,
        checkpoint: last.join(MODEL_FILE),
    }
}

/// Mean loss of the first and of the last tenth of `losses` (NaN when empty).
fn tenths(losses: &[f32]) -> (f32, f32) {
    let tenth = (losses.len() / 10).max(1).min(losses.len());
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    (mean(&losses[..tenth]), mean(&losses[losses.len() - tenth..]))
}

/// The run's autodiff devices, the first the policy's own.
fn devices(cfg: &TrainConfig) -> Result<Vec<Device>> {
    cfg.devices.iter().map(|d| Ok(d.device()?.autodiff())).collect()
}

fn step_seed(seed: u64, step: usize) -> u64 {
    seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ (step as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// Where [`run_loop`] starts: the model and its optimiser, and how far an earlier call got.
struct LoopStart {
    policy: AnyPolicy,
    optim: burn::optim::ModuleOptimizer,
    step: usize,
    elapsed_s: f64,
}

fn run_loop(
    run: &RunDir,
    meta: &RunMeta,
    data: Arc<TrainData>,
    from: LoopStart,
    stop_after: Option<usize>,
    on_event: &mut dyn FnMut(&TrainEvent),
) -> Result<TrainSummary> {
    let LoopStart { mut policy, mut optim, step: start, elapsed_s: elapsed_before } = from;
    let cfg = &meta.train;
    let total = cfg.steps;
    let end = stop_after.map_or(total, |s| s.min(total));
    if start >= total {
        return Err(TrainError::Usage(format!(
            "{} already finished all {total} steps",
            run.root.display()
        )));
    }
    on_event(&TrainEvent::Started {
        start,
        total,
        samples: data.len(),
        parameters: policy.num_params(),
    });
    let devices = devices(cfg)?;
    let mut metrics = run.metrics_writer(start)?;
    let mut loader =
        Loader::new(data.clone(), cfg.batch_size, cfg.seed, start, cfg.workers, cfg.prefetch);
    let t0 = Instant::now();
    let mut losses = Vec::new();
    let mut last_ckpt = run.last().map(|d| d.join(MODEL_FILE));
    for n in start..end {
        let host = loader.next_batch()?;
        let batch = host.into_batch(&devices[0])?;
        let lr = cfg.lr_at(n);
        // Replica k > 0 draws its masks from its own stream (one device: the old single stream).
        let seed = |k: usize| step_seed(cfg.seed, n).wrapping_add(k as u64);
        let (next, StepOutput { loss: out, grad_norm }) =
            step_parallel(policy, &mut optim, &batch, &devices, seed, lr, cfg.clip_grad_norm);
        policy = next;
        let loss = scalar(&out.total);
        if !loss.is_finite() {
            return Err(TrainError::Usage(format!(
                "loss became {loss} at step {}; lower the learning rate (now {lr:e}) or check the data",
                n + 1
            )));
        }
        losses.push(loss);
        let done = n + 1;
        let elapsed = t0.elapsed().as_secs_f64();
        let m = StepMetrics {
            step: done,
            loss,
            parts: out.parts.iter().map(|(k, t)| (k.to_string(), scalar(t))).collect(),
            lr,
            grad_norm,
            flow_mask: if cfg.stage == Stage::Pretrain && cfg.use_flows {
                cfg.flow_mask_at(n)
            } else {
                0.0
            },
            samples_per_s: ((done - start) * cfg.batch_size) as f64 / elapsed.max(1e-9),
            data_wait_fraction: loader.waited.as_secs_f64() / elapsed.max(1e-9),
            elapsed_s: elapsed,
        };
        if done % cfg.log_every == 0 || done == end {
            writeln!(metrics, "{}", metrics_line(&m))
                .map_err(|e| TrainError::io(run.metrics_path(), e))?;
        }
        on_event(&TrainEvent::Step(m));
        if done % cfg.checkpoint_every == 0 || done == total || done == end {
            let state = TrainingState {
                format: RUN_FORMAT,
                step: done,
                param_ids: param_ids(&policy),
                elapsed_s: elapsed_before + t0.elapsed().as_secs_f64(),
            };
            let content = CheckpointContent {
                policy: &policy,
                config: &meta.policy,
                train: cfg,
                stats: &data.stats,
                spec: &data.spec,
            };
            let dir = run.save_checkpoint(done, &content, &optim, &state)?;
            last_ckpt = Some(dir.join(MODEL_FILE));
            on_event(&TrainEvent::Checkpoint(dir));
        }
    }
    metrics.flush().map_err(|e| TrainError::io(run.metrics_path(), e))?;
    let seconds = t0.elapsed().as_secs_f64();
    let (loss_first_tenth, loss_last_tenth) = tenths(&losses);
    Ok(TrainSummary {
        run: run.root.clone(),
        stage: cfg.stage,
        steps: end,
        steps_this_call: end - start,
        final_loss: *losses.last().unwrap_or(&f32::NAN),
        loss_first_tenth,
        loss_last_tenth,
        samples_per_s: ((end - start) * cfg.batch_size) as f64 / seconds.max(1e-9),
        data_wait_fraction: loader.waited.as_secs_f64() / seconds.max(1e-9),
        seconds,
        checkpoint: last_ckpt
            .ok_or_else(|| TrainError::Usage("no checkpoint was written".into()))?,
    })
}

fn metrics_line(m: &StepMetrics) -> String {
    let mut v = serde_json::json!({
        "step": m.step,
        "loss": m.loss,
        "lr": m.lr,
        "grad_norm": m.grad_norm,
        "flow_mask": m.flow_mask,
        "samples_per_s": m.samples_per_s,
        "data_wait_fraction": m.data_wait_fraction,
        "elapsed_s": m.elapsed_s,
    });
    for (k, x) in &m.parts {
        v[format!("loss.{k}")] = serde_json::json!(x);
    }
    v.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sources_are_said_per_module_and_split_only_where_they_differ() {
        let sources: BTreeMap<String, &str> = [
            ("encoder.blocks.0.weight", FROM_ENCODER_WEIGHTS),
            ("encoder.pos_embed", FROM_ENCODER_WEIGHTS),
            ("net.unet.down.0.weight", FROM_CHECKPOINT),
            ("net.unet.final_conv.weight", FRESH),
            ("net.unet.final_conv.bias", FRESH),
            ("action_head.weight", FRESH),
        ]
        .into_iter()
        .map(|(k, s)| (k.to_string(), s))
        .collect();
        let got = by_module(&sources);
        let want: BTreeMap<String, String> = [
            ("action_head", FRESH),
            ("encoder", FROM_ENCODER_WEIGHTS),
            ("net.unet.down", FROM_CHECKPOINT),
            ("net.unet.final_conv", FRESH),
        ]
        .into_iter()
        .map(|(k, s)| (k.to_string(), s.to_string()))
        .collect();
        assert_eq!(got, want);
    }
}
