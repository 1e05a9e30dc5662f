//! The one interface between policies and the code that trains or runs them.
//!
//! A data loader fills a [`Batch`]; a trainer (`vip_train::optim::step`) calls
//! [`Policy::loss`], steps its optimiser and calls [`Policy::after_step`]; an evaluator calls [`Policy::predict_chunk`]. Neither looks at
//! which policy it holds ([`crate::policies::AnyPolicy`] dispatches).

use burn::module::Module;
use burn::prelude::*;

use crate::error::NnError;

/// What the robot sees now.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Camera images, ImageNet-normalised (`(x/255 − mean) / std`), `[batch, cameras, 3, height, width]`.
    pub images: Tensor<5>,
    /// Proprioception history (recent joint and end-effector states, normalised), oldest
    /// first, `[batch, history, proprio_dim]`.
    pub proprio: Tensor<3>,
}

/// The vision instruction: the future frame (pre-training) or the target crop (fine-tuning
/// and inference), with the sparse point flows when they exist.
#[derive(Debug, Clone)]
pub struct Instruction {
    /// Instruction image through the same normalisation, `[batch, 3, height, width]`.
    pub image: Tensor<4>,
    /// Box of the crop in its source image, normalised `x1, y1, x2, y2` in [0, 1];
    /// `0, 0, 1, 1` for a whole future frame. `[batch, 4]`.
    pub boxes: Tensor<2>,
    /// Point flows: per point, per tracked frame, `(x, y, visibility)` with x, y normalised
    /// to [0, 1]. `[batch, points, frames, 3]`; `None` when there are no flows.
    pub flows: Option<Tensor<4>>,
    /// 1 for a real flow, 0 for padding or a flow dropped by the masking schedule, `[batch, points]`.
    pub flow_valid: Option<Tensor<2>>,
    /// Sentence embedding of a text instruction (`crate::text`), `[batch, dim]`; text-instructed
    /// policies read it instead of the image and box, which are then blank.
    pub text: Option<Tensor<2>>,
}

/// One training batch.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Current observation.
    pub observation: Observation,
    /// Vision instruction.
    pub instruction: Instruction,
    /// Target action chunk a_{t+1..t+T}, normalised, `[batch, chunk, action_dim]`.
    pub actions: Tensor<3>,
    /// 1 for a real step, 0 past the end of the episode, `[batch, chunk]`.
    pub action_valid: Tensor<2>,
    /// Index of the sub-task being executed, `[batch]`, for policies with a stage head.
    pub stage: Option<Tensor<1, Int>>,
}

/// Rows `start..start + len` of a tensor's first dimension, on `device`.
fn rows<const D: usize, K: burn::tensor::kind::Basic>(
    t: &Tensor<D, K>,
    start: usize,
    len: usize,
    device: &Device,
) -> Tensor<D, K> {
    t.clone().narrow(0, start, len).to_device(device)
}

impl Batch {
    /// Samples `start..start + len` of the batch, on `device` (one replica's share of a
    /// data-parallel step).
    pub fn rows(&self, start: usize, len: usize, device: &Device) -> Batch {
        let (o, i) = (&self.observation, &self.instruction);
        let opt2 = |t: &Option<Tensor<2>>| t.as_ref().map(|t| rows(t, start, len, device));
        Batch {
            observation: Observation {
                images: rows(&o.images, start, len, device),
                proprio: rows(&o.proprio, start, len, device),
            },
            instruction: Instruction {
                image: rows(&i.image, start, len, device),
                boxes: rows(&i.boxes, start, len, device),
                flows: i.flows.as_ref().map(|t| rows(t, start, len, device)),
                flow_valid: opt2(&i.flow_valid),
                text: opt2(&i.text),
            },
            actions: rows(&self.actions, start, len, device),
            action_valid: rows(&self.action_valid, start, len, device),
            stage: self.stage.as_ref().map(|t| rows(t, start, len, device)),
        }
    }
}

/// A scalar loss and its named parts (for logging).
#[derive(Debug, Clone)]
pub struct LossOutput {
    /// What the optimiser minimises, `[1]`.
    pub total: Tensor<1>,
    /// Named components, each `[1]` (e.g. `l1`, `nll`, `kl`, `stage`).
    pub parts: Vec<(&'static str, Tensor<1>)>,
}

impl LossOutput {
    /// Value of a named part, if present.
    pub fn part(&self, name: &str) -> Option<f32> {
        self.parts.iter().find(|(n, _)| *n == name).map(|(_, t)| scalar(t))
    }
}

/// Reads a one-element tensor.
pub fn scalar(t: &Tensor<1>) -> f32 {
    t.clone().into_scalar::<f32>()
}

/// Everything a policy predicts for one observation + instruction, from one forward pass.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// Action chunk, normalised, `[batch, chunk, action_dim]`.
    pub actions: Tensor<3>,
    /// Per-step σ when the policy models uncertainty, `[batch, chunk]`.
    pub sigma: Option<Tensor<2>>,
    /// Sub-task stage logits when the policy has a stage head, `[batch, stages]`.
    pub stage_logits: Option<Tensor<2>>,
}

/// A visuomotor policy (VIRT or a baseline).
pub trait Policy: Module + Clone + Sized {
    /// Training loss on a batch (pixel masking, CVAE sampling, diffusion noise happen here).
    fn loss(&self, batch: &Batch) -> LossOutput;

    /// The action chunk for an observation and instruction, normalised,
    /// `[batch, chunk, action_dim]`.
    fn predict_chunk(&self, observation: &Observation, instruction: &Instruction) -> Tensor<3>;

    /// Per-step uncertainty of the last prediction when the policy models one (VIRT's σ),
    /// `[batch, chunk]`. Default: none.
    fn predict_sigma(
        &self,
        _observation: &Observation,
        _instruction: &Instruction,
    ) -> Option<Tensor<2>> {
        None
    }

    /// Actions, σ and stage in one forward pass (what evaluators and servers call).
    /// Default: [`Policy::predict_chunk`] only.
    fn predict(&self, observation: &Observation, instruction: &Instruction) -> Prediction {
        Prediction {
            actions: self.predict_chunk(observation, instruction),
            sigma: None,
            stage_logits: None,
        }
    }

    /// Called by the trainer after every optimiser step (Diffusion Policy's EMA lives here).
    fn after_step(self) -> Self {
        self
    }
}

/// What goes in and out of a policy: cameras, image sizes, proprioception, action chunk,
/// flows. Every policy config holds one (`[model.io]` in a preset TOML), so a data loader
/// can fill a [`Batch`] without knowing the policy.
#[derive(Config, Debug, PartialEq)]
pub struct PolicyIo {
    /// Number of cameras.
    #[config(default = 4)]
    pub cameras: usize,
    /// Camera image height in pixels.
    #[config(default = 112)]
    pub image_height: usize,
    /// Camera image width in pixels.
    #[config(default = 154)]
    pub image_width: usize,
    /// Instruction image height (crops are resized to it).
    #[config(default = 112)]
    pub instruction_height: usize,
    /// Instruction image width.
    #[config(default = 112)]
    pub instruction_width: usize,
    /// Action chunk length T.
    #[config(default = 20)]
    pub chunk: usize,
    /// Action width.
    #[config(default = 8)]
    pub action_dim: usize,
    /// Proprioception width.
    #[config(default = 16)]
    pub proprio_dim: usize,
    /// Proprioception history length.
    #[config(default = 2)]
    pub history: usize,
    /// Frames per point-flow trajectory (K).
    #[config(default = 8)]
    pub flow_frames: usize,
}

impl PolicyIo {
    /// The CPU-sized shapes of the tiny presets: 2 cameras at 42x28, 28x28 instruction,
    /// chunk 4, 4-d actions, 6-d proprio, 4-frame flows.
    pub fn tiny() -> Self {
        Self::new()
            .with_cameras(2)
            .with_image_height(28)
            .with_image_width(42)
            .with_instruction_height(28)
            .with_instruction_width(28)
            .with_chunk(4)
            .with_action_dim(4)
            .with_proprio_dim(6)
            .with_flow_frames(4)
    }
}

impl PolicyIo {
    /// Checks the shapes are usable (`prefix` names the table, e.g. `model.io`): every count
    /// at least 1 and within [`crate::limits`].
    pub fn validate_at(&self, prefix: &str) -> crate::Result<()> {
        use crate::limits::{count, MAX_CAMERAS, MAX_IMAGE_SIDE, MAX_SEQUENCE, MAX_WIDTH};
        let f = |name: &str| format!("{prefix}.{name}");
        count(&f("cameras"), self.cameras, 1..=MAX_CAMERAS)?;
        count(&f("image_height"), self.image_height, 1..=MAX_IMAGE_SIDE)?;
        count(&f("image_width"), self.image_width, 1..=MAX_IMAGE_SIDE)?;
        count(&f("instruction_height"), self.instruction_height, 1..=MAX_IMAGE_SIDE)?;
        count(&f("instruction_width"), self.instruction_width, 1..=MAX_IMAGE_SIDE)?;
        count(&f("chunk"), self.chunk, 1..=MAX_SEQUENCE)?;
        count(&f("action_dim"), self.action_dim, 1..=MAX_WIDTH)?;
        count(&f("proprio_dim"), self.proprio_dim, 1..=MAX_WIDTH)?;
        count(&f("history"), self.history, 1..=MAX_SEQUENCE)?;
        count(&f("flow_frames"), self.flow_frames, 1..=MAX_SEQUENCE)?;
        Ok(())
    }

    /// Checks an observation + instruction against these shapes (one error naming the tensor).
    pub fn check_inputs(
        &self,
        observation: &Observation,
        instruction: &Instruction,
    ) -> crate::Result<()> {
        let [b, c, ch, h, w] = observation.images.dims();
        let want = [b, self.cameras, 3, self.image_height, self.image_width];
        if [b, c, ch, h, w] != want {
            return Err(NnError::Shape(format!(
                "observation.images is {:?}, expected {:?}",
                [b, c, ch, h, w],
                want
            )));
        }
        let p = observation.proprio.dims();
        if p != [b, self.history, self.proprio_dim] {
            return Err(NnError::Shape(format!(
                "observation.proprio is {p:?}, expected {:?}",
                [b, self.history, self.proprio_dim]
            )));
        }
        let i = instruction.image.dims();
        if i != [b, 3, self.instruction_height, self.instruction_width] {
            return Err(NnError::Shape(format!(
                "instruction.image is {i:?}, expected {:?}",
                [b, 3, self.instruction_height, self.instruction_width]
            )));
        }
        if instruction.boxes.dims() != [b, 4] {
            return Err(NnError::Shape(format!(
                "instruction.boxes is {:?}, expected [{b}, 4]",
                instruction.boxes.dims()
            )));
        }
        if let Some(t) = &instruction.text {
            if t.dims()[0] != b {
                return Err(NnError::Shape(format!(
                    "instruction.text is {:?}, expected [{b}, dim]",
                    t.dims()
                )));
            }
        }
        match (&instruction.flows, &instruction.flow_valid) {
            (None, None) => {}
            (Some(f), Some(m)) => {
                let [fb, n, k, three] = f.dims();
                if fb != b || k != self.flow_frames || three != 3 || m.dims() != [b, n] {
                    return Err(NnError::Shape(format!(
                        "instruction.flows {:?} / flow_valid {:?}: expected [{b}, N, {}, 3] and [{b}, N]",
                        f.dims(),
                        m.dims(),
                        self.flow_frames
                    )));
                }
            }
            _ => {
                return Err(NnError::Shape(
                    "instruction.flows and flow_valid must be given together".into(),
                ))
            }
        }
        Ok(())
    }

    /// Checks a whole training batch.
    pub fn check_batch(&self, batch: &Batch) -> crate::Result<()> {
        self.check_inputs(&batch.observation, &batch.instruction)?;
        let b = batch.actions.dims()[0];
        let want = [b, self.chunk, self.action_dim];
        if batch.actions.dims() != want {
            return Err(NnError::Shape(format!(
                "actions is {:?}, expected {want:?}",
                batch.actions.dims()
            )));
        }
        if batch.action_valid.dims() != [b, self.chunk] {
            return Err(NnError::Shape(format!(
                "action_valid is {:?}, expected [{b}, {}]",
                batch.action_valid.dims(),
                self.chunk
            )));
        }
        Ok(())
    }
}

impl Batch {
    /// A random batch of the given shapes (for tests and benchmarks): normal images,
    /// proprio and actions, `flows` random flows of which the last one is padding, all steps
    /// valid but the last of the second sample, stages when `stages > 0`.
    pub fn random(
        shapes: &PolicyIo,
        batch: usize,
        flows: usize,
        stages: usize,
        device: &Device,
    ) -> Batch {
        use burn::tensor::Distribution::{Normal, Uniform};
        let s = shapes;
        let mut valid = vec![1f32; batch * s.chunk];
        if batch > 1 && s.chunk > 1 {
            valid[2 * s.chunk - 1] = 0.0;
        }
        let mut flow_valid = vec![1f32; batch * flows];
        for b in 0..batch {
            if flows > 1 {
                flow_valid[b * flows + flows - 1] = 0.0;
            }
        }
        Batch {
            observation: Observation {
                images: Tensor::random(
                    [batch, s.cameras, 3, s.image_height, s.image_width],
                    Normal(0.0, 1.0),
                    device,
                ),
                proprio: Tensor::random(
                    [batch, s.history, s.proprio_dim],
                    Normal(0.0, 1.0),
                    device,
                ),
            },
            instruction: Instruction {
                image: Tensor::random(
                    [batch, 3, s.instruction_height, s.instruction_width],
                    Normal(0.0, 1.0),
                    device,
                ),
                boxes: Tensor::random([batch, 4], Uniform(0.0, 1.0), device),
                flows: (flows > 0).then(|| {
                    Tensor::random([batch, flows, s.flow_frames, 3], Uniform(0.0, 1.0), device)
                }),
                flow_valid: (flows > 0).then(|| {
                    Tensor::from_data(TensorData::new(flow_valid, [batch, flows]), device)
                }),
                text: None,
            },
            actions: Tensor::random([batch, s.chunk, s.action_dim], Normal(0.0, 1.0), device),
            action_valid: Tensor::from_data(TensorData::new(valid, [batch, s.chunk]), device),
            stage: (stages > 0).then(|| {
                let v: Vec<i64> = (0..batch as i64).map(|i| i % stages as i64).collect();
                Tensor::from_data(TensorData::new(v, [batch]), device)
            }),
        }
    }
}

/// ImageNet mean and std of the RGB channels (what DINOv2 and ResNet18 were trained with).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// See [`IMAGENET_MEAN`].
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Normalises interleaved RGB bytes (`height * width * 3`) into a `[3, height, width]`
/// channel-first f32 buffer with ImageNet statistics.
pub fn normalize_rgb(rgb: &[u8], height: usize, width: usize) -> Vec<f32> {
    let mut out = vec![0f32; 3 * height * width];
    for (i, px) in rgb.chunks_exact(3).take(height * width).enumerate() {
        for c in 0..3 {
            out[c * height * width + i] =
                (px[c] as f32 / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        }
    }
    out
}

/// Bilinear resize of interleaved RGB bytes (half-pixel centres, edge clamped, no
/// antialiasing: PyTorch's `interpolate(mode="bilinear", align_corners=False)`).
pub fn resize_bilinear_rgb(
    rgb: &[u8],
    width: usize,
    height: usize,
    out_width: usize,
    out_height: usize,
) -> Vec<u8> {
    let mut out = vec![0u8; out_width * out_height * 3];
    let src = |x: usize, y: usize, c: usize| rgb[(y * width + x) * 3 + c] as f32;
    let coord = |o: usize, inp: usize, outp: usize| {
        let r = ((o as f32 + 0.5) * inp as f32 / outp as f32 - 0.5).max(0.0);
        let i0 = (r.floor() as usize).min(inp - 1);
        (i0, (i0 + 1).min(inp - 1), r - i0 as f32)
    };
    for oy in 0..out_height {
        let (y0, y1, fy) = coord(oy, height, out_height);
        for ox in 0..out_width {
            let (x0, x1, fx) = coord(ox, width, out_width);
            for c in 0..3 {
                let top = src(x0, y0, c) * (1.0 - fx) + src(x1, y0, c) * fx;
                let bottom = src(x0, y1, c) * (1.0 - fx) + src(x1, y1, c) * fx;
                out[(oy * out_width + ox) * 3 + c] =
                    (top * (1.0 - fy) + bottom * fy).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_keeps_constant_images_and_identity() {
        let rgb: Vec<u8> = (0..4 * 3 * 3).map(|i| (i * 7 % 256) as u8).collect();
        assert_eq!(resize_bilinear_rgb(&rgb, 4, 3, 4, 3), rgb);
        let flat = vec![200u8; 5 * 4 * 3];
        assert_eq!(resize_bilinear_rgb(&flat, 5, 4, 9, 7), vec![200u8; 9 * 7 * 3]);
    }
}
