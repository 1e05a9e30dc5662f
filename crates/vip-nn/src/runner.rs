//! A loaded policy that takes raw inputs (8-bit images of any size, proprioception in robot
//! units, an instruction) and gives action chunks in robot units: what evaluators and the
//! policy server call, batch by batch.

use std::path::Path;

use burn::prelude::*;

use crate::checkpoint::{self, Checkpoint, DataSpec, InstructionMode, NormStats};
use crate::error::{NnError, Result};
use crate::policy::{Instruction, Observation, Policy, PolicyIo};
use crate::preprocess::{ImageRef, InputBatch, InstructionInput};
use crate::text::SentenceEncoder;

/// One request: what the robot sees and what it should do.
#[derive(Debug, Clone)]
pub struct RunnerInput<'a> {
    /// Camera images in the policy's camera order (any size; resized).
    pub cameras: Vec<ImageRef<'a>>,
    /// Proprioception history in robot units, oldest first, `history * proprio_dim`.
    pub proprio: Vec<f32>,
    /// The instruction.
    pub instruction: InstructionInput<'a>,
}

/// An owned interleaved-RGB image: what an [`ImageRef`] borrows.
#[derive(Debug, Clone, PartialEq)]
pub struct OwnedImage {
    /// `height * width * 3` bytes, row-major.
    pub rgb: Vec<u8>,
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
}

impl OwnedImage {
    /// The image, borrowed.
    pub fn image_ref(&self) -> ImageRef<'_> {
        ImageRef { rgb: &self.rgb, width: self.width, height: self.height }
    }
}

/// The owned form of an [`InstructionInput`].
#[derive(Debug, Clone, PartialEq)]
pub enum OwnedInstruction {
    /// Crop this box (before expansion) out of camera `camera`'s image.
    Crop {
        /// Index into the cameras of the request.
        camera: usize,
        /// Normalised target box.
        bbox: [f32; 4],
        /// Enlargement about the centre.
        expand: f32,
    },
    /// This image, with its box in the source frame.
    Image {
        /// The instruction image.
        image: OwnedImage,
        /// Its box.
        bbox: [f32; 4],
    },
    /// No instruction.
    Blank,
    /// A text instruction (text-instructed policies): the runner embeds it.
    Prompt(String),
}

/// A [`RunnerInput`] that owns its data, so it can cross threads or wait in a batch queue
/// (the evaluator's workers and the policy server both send these).
#[derive(Debug, Clone, PartialEq)]
pub struct OwnedRunnerInput {
    /// Camera images in the policy's camera order.
    pub cameras: Vec<OwnedImage>,
    /// Proprioception history in robot units, oldest first, `history * proprio_dim`.
    pub proprio: Vec<f32>,
    /// The instruction.
    pub instruction: OwnedInstruction,
}

impl OwnedRunnerInput {
    /// The request as the runner takes it, borrowing the images.
    pub fn input(&self) -> RunnerInput<'_> {
        let instruction = match &self.instruction {
            OwnedInstruction::Crop { camera, bbox, expand } => InstructionInput::Crop {
                image: self.cameras[*camera].image_ref(),
                bbox: *bbox,
                expand: *expand,
            },
            OwnedInstruction::Image { image, bbox } => {
                InstructionInput::Image { image: image.image_ref(), bbox: *bbox }
            }
            OwnedInstruction::Blank => InstructionInput::Blank,
            OwnedInstruction::Prompt(p) => InstructionInput::Prompt(p),
        };
        RunnerInput {
            cameras: self.cameras.iter().map(OwnedImage::image_ref).collect(),
            proprio: self.proprio.clone(),
            instruction,
        }
    }
}

/// One answer.
#[derive(Debug, Clone, PartialEq)]
pub struct RunnerOutput {
    /// Action chunk in robot units, `chunk * action_dim`, row-major.
    pub actions: Vec<f32>,
    /// Per-step σ (normalised action units) when the policy models it, `chunk`.
    pub sigma: Option<Vec<f32>>,
    /// Predicted sub-task stage when the policy has a stage head.
    pub stage: Option<usize>,
    /// The instruction box the policy saw (after expansion), normalised.
    pub instruction_box: [f32; 4],
}

/// Anything that answers batches of raw requests: a local [`PolicyRunner`], or a client of a
/// remote policy server. Evaluators drive the simulator through this trait.
pub trait PolicyBackend: Send + Sync {
    /// Shapes of the policy's inputs and outputs.
    fn io(&self) -> &PolicyIo;
    /// What the policy was trained on (cameras, state features, instruction, rate).
    fn spec(&self) -> &DataSpec;
    /// Kind of policy (`virt`, `act`, `diffusion`, `convmlp`).
    fn kind(&self) -> &str;
    /// Number of sub-task stages the policy's stage head predicts (0: no stage head), so a
    /// caller can tell whether [`RunnerOutput::stage`] will be set without looking at the kind.
    fn stages(&self) -> usize;
    /// Answers a batch of requests, in order.
    fn infer(&self, inputs: &[RunnerInput]) -> Result<Vec<RunnerOutput>>;
}

impl PolicyBackend for PolicyRunner {
    fn io(&self) -> &PolicyIo {
        self.checkpoint.config.io()
    }
    fn spec(&self) -> &DataSpec {
        self.checkpoint.spec.as_ref().expect("PolicyRunner::load checks the spec")
    }
    fn kind(&self) -> &str {
        self.checkpoint.config.kind()
    }
    fn stages(&self) -> usize {
        self.checkpoint.config.stages()
    }
    fn infer(&self, inputs: &[RunnerInput]) -> Result<Vec<RunnerOutput>> {
        PolicyRunner::infer(self, inputs)
    }
}

impl<T: PolicyBackend + ?Sized> PolicyBackend for std::sync::Arc<T> {
    fn io(&self) -> &PolicyIo {
        (**self).io()
    }
    fn spec(&self) -> &DataSpec {
        (**self).spec()
    }
    fn kind(&self) -> &str {
        (**self).kind()
    }
    fn stages(&self) -> usize {
        (**self).stages()
    }
    fn infer(&self, inputs: &[RunnerInput]) -> Result<Vec<RunnerOutput>> {
        (**self).infer(inputs)
    }
}

/// A backend that answers through `inner` and hands every batch to `call` on the way, with
/// `state` to keep what it watches (latencies, batch sizes): the one wrapper for whoever times,
/// records or delays a backend's calls. Shapes, spec, kind and stages are `inner`'s.
pub struct Intercept<B, S> {
    /// The backend that answers.
    pub inner: B,
    /// What `call` keeps.
    pub state: S,
    /// Answers a batch, normally by passing it on to `inner`.
    pub call: fn(&B, &S, &[RunnerInput]) -> Result<Vec<RunnerOutput>>,
}

impl<B: PolicyBackend, S: Send + Sync> PolicyBackend for Intercept<B, S> {
    fn io(&self) -> &PolicyIo {
        self.inner.io()
    }
    fn spec(&self) -> &DataSpec {
        self.inner.spec()
    }
    fn kind(&self) -> &str {
        self.inner.kind()
    }
    fn stages(&self) -> usize {
        self.inner.stages()
    }
    fn infer(&self, inputs: &[RunnerInput]) -> Result<Vec<RunnerOutput>> {
        (self.call)(&self.inner, &self.state, inputs)
    }
}

/// A policy with its normalisation, ready for inference.
#[derive(Debug)]
pub struct PolicyRunner {
    /// The checkpoint (config, stats, spec, weights).
    pub checkpoint: Checkpoint,
    /// The sentence encoder of a text-instructed policy.
    text: Option<SentenceEncoder>,
    device: Device,
}

impl PolicyRunner {
    /// Loads a checkpoint file on `device`; it must carry a [`DataSpec`].
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        Self::new(checkpoint::load(path, device)?, device.clone())
            .map_err(|e| NnError::Format(format!("{}: {e}", path.display())))
    }

    /// Wraps an already loaded checkpoint; it must carry a [`DataSpec`].
    pub fn new(checkpoint: Checkpoint, device: Device) -> Result<Self> {
        if checkpoint.spec.is_none() {
            return Err(NnError::Format(
                "checkpoint has no data spec (cameras, state features); write it with `vip pretrain` or `vip finetune`".into(),
            ));
        }
        let spec = checkpoint.spec.as_ref().expect("checked above");
        let text = match spec.instruction {
            InstructionMode::Text => {
                let enc = SentenceEncoder::open(&SentenceEncoder::default_dir(), &device)?;
                check_text_encoder(spec, checkpoint.config.text_dim(), &enc)?;
                Some(enc)
            }
            _ => None,
        };
        Ok(Self { checkpoint, text, device })
    }

    /// Normalisation statistics.
    pub fn stats(&self) -> &NormStats {
        &self.checkpoint.stats
    }

    /// Runs the policy on a batch of requests (one forward pass for all of them).
    pub fn infer(&self, inputs: &[RunnerInput]) -> Result<Vec<RunnerOutput>> {
        if inputs.is_empty() {
            return Ok(Vec::new());
        }
        let io = self.checkpoint.config.io().clone();
        let stats = &self.checkpoint.stats;
        let (observation, instruction, boxes) = self.tensors(inputs)?;
        let pred = self.checkpoint.policy.predict(&observation, &instruction);
        let actions = stats.denormalize_actions(pred.actions);
        let actions = host_vec(actions.into_data())?;
        let sigma = pred.sigma.map(|s| host_vec(s.into_data())).transpose()?;
        let stage: Option<Vec<i64>> =
            pred.stage_logits.map(|l| host_vec(l.argmax(1).into_data())).transpose()?;
        let per = io.chunk * io.action_dim;
        let mut actions = actions;
        if let Some(off) = self.checkpoint.spec.as_ref().and_then(|s| s.relative_position_offset) {
            // Relative positions: add the current end-effector position (last proprio step).
            for (i, input) in inputs.iter().enumerate() {
                let last = &input.proprio[(io.history - 1) * io.proprio_dim..];
                for t in 0..io.chunk {
                    for d in 0..3 {
                        actions[i * per + t * io.action_dim + d] += last[off + d];
                    }
                }
            }
        }
        Ok((0..inputs.len())
            .map(|i| RunnerOutput {
                actions: actions[i * per..(i + 1) * per].to_vec(),
                sigma: sigma.as_ref().map(|s| s[i * io.chunk..(i + 1) * io.chunk].to_vec()),
                stage: stage.as_ref().map(|s| s[i].max(0) as usize),
                instruction_box: boxes[i],
            })
            .collect())
    }

    /// Where a VIRT's action queries look for one request ([`crate::policies::Virt::camera_attention`]):
    /// per policy camera, its grid of attention shares, `(values, [cameras, grid_h, grid_w])`;
    /// an error for the baselines, which have no such attention.
    pub fn camera_attention(&self, input: &RunnerInput) -> Result<(Vec<f32>, [usize; 3])> {
        let crate::policies::AnyPolicy::Virt(virt) = &self.checkpoint.policy else {
            return Err(NnError::Config(format!(
                "attention maps are VIRT's decoder cross-attention; this is a {} policy",
                self.checkpoint.config.kind()
            )));
        };
        let (observation, instruction, _) = self.tensors(std::slice::from_ref(input))?;
        let map = virt.camera_attention(&observation, &instruction);
        let [_, c, h, w] = map.dims();
        Ok((host_vec(map.into_data())?, [c, h, w]))
    }

    /// The requests as normalised input tensors, with the instruction box of each.
    fn tensors(&self, inputs: &[RunnerInput]) -> Result<(Observation, Instruction, Vec<[f32; 4]>)> {
        let io = self.checkpoint.config.io().clone();
        let stats = &self.checkpoint.stats;
        let mut batch = InputBatch::new(&io);
        let mut boxes = Vec::with_capacity(inputs.len());
        for input in inputs {
            let mut proprio = input.proprio.clone();
            stats.normalize_proprio(&mut proprio)?;
            let embedding;
            let instruction = match (input.instruction, &self.text) {
                (InstructionInput::Prompt(p), Some(enc)) => {
                    embedding = enc.embed(&[p])?.remove(0);
                    InstructionInput::Text(&embedding)
                }
                (InstructionInput::Prompt(_), None) => {
                    return Err(NnError::Shape(
                        "a text prompt was given to a vision-instructed policy".into(),
                    ))
                }
                (_, Some(_)) => {
                    return Err(NnError::Shape(
                        "this policy is text-instructed: send the task's words (a prompt)".into(),
                    ))
                }
                (other, None) => other,
            };
            boxes.push(batch.push(&input.cameras, &proprio, instruction)?);
        }
        let (observation, instruction) = batch.into_tensors(&self.device)?;
        Ok((observation, instruction, boxes))
    }
}

/// The encoder a text-instructed policy was trained with, and the width it takes: an error
/// naming both checksums when another encoder is at hand.
pub fn check_text_encoder(spec: &DataSpec, text_dim: usize, enc: &SentenceEncoder) -> Result<()> {
    if let Some(want) = &spec.text_encoder {
        if want != enc.sha256() {
            return Err(NnError::Config(format!(
                "the policy was trained with the sentence encoder of sha256 {want}; this one has {} \
                 (set VIP_TEXT_ENCODER to the folder of the one it was trained with)",
                enc.sha256()
            )));
        }
    }
    if text_dim != enc.dim() {
        return Err(NnError::Config(format!(
            "the policy takes {text_dim}-value sentence embeddings; the encoder gives {}",
            enc.dim()
        )));
    }
    Ok(())
}

fn host_vec<T: burn::tensor::Element>(data: TensorData) -> Result<Vec<T>> {
    data.convert::<T>()
        .try_into_vec::<T>()
        .map_err(|e| NnError::Format(format!("reading a prediction: {e:?}")))
}
