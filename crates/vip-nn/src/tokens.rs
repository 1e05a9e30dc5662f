//! Conditioning pieces every policy shares: point-flow tokens, crop-box embedding, pixel
//! masking of training images.

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;
use burn::tensor::Distribution;

use crate::policy::{Instruction, Observation};

/// Point-flow encoder: an MLP over each flattened `(x, y, visibility)` trajectory.
#[derive(Config, Debug, PartialEq)]
pub struct FlowEncoderConfig {
    /// Frames per trajectory (K).
    pub frames: usize,
    /// Output token width.
    pub d_model: usize,
    /// Hidden width.
    #[config(default = 128)]
    pub hidden: usize,
}

impl FlowEncoderConfig {
    /// Builds the encoder.
    pub fn init(&self, device: &Device) -> FlowEncoder {
        FlowEncoder {
            fc1: LinearConfig::new(self.frames * 3, self.hidden).init(device),
            fc2: LinearConfig::new(self.hidden, self.d_model).init(device),
            frames: self.frames,
        }
    }
}

/// See [`FlowEncoderConfig`].
#[derive(Module, Debug)]
pub struct FlowEncoder {
    /// First layer.
    pub fc1: Linear,
    /// Second layer.
    pub fc2: Linear,
    /// Frames per trajectory.
    pub frames: usize,
}

impl FlowEncoder {
    /// One token per flow.
    ///
    /// # Shapes
    /// - `flows`: `[batch, points, frames, 3]` → `[batch, points, d_model]`.
    pub fn forward(&self, flows: Tensor<4>) -> Tensor<3> {
        let [b, n, k, c] = flows.dims();
        assert_eq!((k, c), (self.frames, 3), "flows must be [batch, points, {}, 3]", self.frames);
        let x = flows.reshape([b, n, k * c]);
        self.fc2.forward(relu(self.fc1.forward(x)))
    }

    /// Flow tokens and their padding mask (true = ignore), or empty tensors without flows.
    ///
    /// # Shapes
    /// - `flows`: `[batch, points, frames, 3]`, `valid`: `[batch, points]`
    /// - returns `[batch, points, d_model]` and `[batch, points]`
    pub fn tokens(
        &self,
        flows: &Option<Tensor<4>>,
        valid: &Option<Tensor<2>>,
    ) -> Option<(Tensor<3>, Tensor<2, Bool>)> {
        match (flows, valid) {
            (Some(f), Some(v)) if f.dims()[1] > 0 => {
                Some((self.forward(f.clone()), v.clone().lower_equal_elem(0.5)))
            }
            _ => None,
        }
    }
}

/// Mean of the flow tokens that are not padding (zeros when there are none).
///
/// # Shapes
/// - `tokens`: `[batch, points, d]`, `pad`: `[batch, points]` true = padding → `[batch, d]`.
pub fn masked_mean_tokens(tokens: Tensor<3>, pad: Tensor<2, Bool>) -> Tensor<2> {
    let [b, n, d] = tokens.dims();
    let keep = pad.bool_not().float().reshape([b, n, 1]);
    let sum = (tokens * keep.clone()).sum_dim(1).reshape([b, d]);
    sum / keep.sum_dim(1).reshape([b, 1]).clamp_min(1.0)
}

/// Pooled flow feature `[batch, d]`: masked mean of the flow tokens, zeros without flows.
pub fn pooled_flows(
    encoder: &FlowEncoder,
    flows: &Option<Tensor<4>>,
    valid: &Option<Tensor<2>>,
    batch: usize,
    d: usize,
    device: &Device,
) -> Tensor<2> {
    match encoder.tokens(flows, valid) {
        Some((tokens, pad)) => masked_mean_tokens(tokens, pad),
        None => Tensor::zeros([batch, d], device),
    }
}

/// The flat feature vector of the two CNN baselines (ConvMLP, Diffusion Policy): `encode` of
/// every camera image, then of the instruction image, the box features (`relu` of
/// `box_embed`), the pooled flow feature and the proprio history, concatenated.
///
/// # Shapes
/// - `encode`: `[n, channels, h, w]` → `[n, f]`; returns
///   `[batch, (cameras + 1) * f + 2 * cond_dim + history * proprio_dim]`.
pub fn baseline_features(
    obs: &Observation,
    ins: &Instruction,
    encode: impl Fn(Tensor<4>) -> Tensor<2>,
    box_embed: &Linear,
    flow_encoder: &FlowEncoder,
    cond_dim: usize,
) -> Tensor<2> {
    let [b, c, ch, h, w] = obs.images.dims();
    let cams = encode(obs.images.clone().reshape([b * c, ch, h, w]));
    let f = cams.dims()[1];
    let cams = cams.reshape([b, c * f]);
    let instr = encode(ins.image.clone());
    let boxes = relu(box_embed.forward(ins.boxes.clone()));
    let flows =
        pooled_flows(flow_encoder, &ins.flows, &ins.flow_valid, b, cond_dim, &obs.images.device());
    let [_, hist, pd] = obs.proprio.dims();
    let proprio = obs.proprio.clone().reshape([b, hist * pd]);
    Tensor::cat(vec![cams, instr, boxes, flows, proprio], 1)
}

/// Sine/cosine frequencies of [`BoxEmbed`]: `2^k · π` for k = 0..6, so the finest one
/// resolves about 1/64 of the image.
pub const BOX_FREQUENCIES: usize = 6;

/// Embeds a normalised crop box `x1, y1, x2, y2` as one token: the coordinates and their
/// sines and cosines at [`BOX_FREQUENCIES`] octaves (the positional encoding DETR and NeRF
/// use), then a linear map. Where the target is changes only a few hundredths of the image
/// between episodes; the octaves make that a large change of the token.
#[derive(Module, Debug)]
pub struct BoxEmbed {
    /// `4 · (1 + 2 · BOX_FREQUENCIES) → d_model`.
    pub proj: Linear,
}

impl BoxEmbed {
    /// Builds the embedding.
    pub fn new(d_model: usize, device: &Device) -> Self {
        Self { proj: LinearConfig::new(4 * (1 + 2 * BOX_FREQUENCIES), d_model).init(device) }
    }

    /// # Shapes
    /// - `boxes`: `[batch, 4]` → `[batch, 1, d_model]`.
    pub fn forward(&self, boxes: Tensor<2>) -> Tensor<3> {
        let [b, _] = boxes.dims();
        let freqs: Vec<f32> =
            (0..BOX_FREQUENCIES).map(|k| (1u32 << k) as f32 * std::f32::consts::PI).collect();
        let freqs =
            Tensor::<1>::from_data(TensorData::new(freqs, [BOX_FREQUENCIES]), &boxes.device())
                .reshape([1, 1, BOX_FREQUENCIES]);
        let angles = boxes.clone().unsqueeze_dim::<3>(2) * freqs; // [b, 4, F]
        let features = Tensor::cat(
            vec![
                boxes,
                angles.clone().sin().reshape([b, 4 * BOX_FREQUENCIES]),
                angles.cos().reshape([b, 4 * BOX_FREQUENCIES]),
            ],
            1,
        );
        self.proj.forward(features).unsqueeze_dim(1)
    }
}

/// How training images are masked (docs/architecture.md, *Models*: the reference used a grid mask).
#[derive(Config, Debug, PartialEq, Copy)]
pub enum PixelMaskKind {
    /// No masking.
    None,
    /// GridMask: in every `cell`-pixel square, a square of side `cell·√ratio` at a random
    /// offset (one offset per image).
    Grid,
    /// Independent pixels.
    Random,
    /// Whole 14x14 patches.
    Patch,
}

/// A `[n, 1, height, width]` 0/1 keep-mask that hides about `ratio` of the pixels.
pub fn pixel_keep_mask(
    kind: PixelMaskKind,
    ratio: f64,
    cell: usize,
    n: usize,
    height: usize,
    width: usize,
    device: &Device,
) -> Option<Tensor<4>> {
    if ratio <= 0.0 || kind == PixelMaskKind::None {
        return None;
    }
    let ratio = ratio.min(1.0);
    Some(match kind {
        PixelMaskKind::None => unreachable!(),
        PixelMaskKind::Random => {
            Tensor::<4>::random([n, 1, height, width], Distribution::Bernoulli(1.0 - ratio), device)
        }
        PixelMaskKind::Patch => {
            let (gh, gw) = (height.div_ceil(14), width.div_ceil(14));
            let patches =
                Tensor::<4>::random([n, 1, gh, gw], Distribution::Bernoulli(1.0 - ratio), device);
            let up = patches
                .reshape([n, 1, gh, 1, gw, 1])
                .expand([n, 1, gh, 14, gw, 14])
                .reshape([n, 1, gh * 14, gw * 14]);
            up.slice([0..n, 0..1, 0..height, 0..width])
        }
        PixelMaskKind::Grid => {
            let cell = cell.max(2);
            let side = ((cell as f64) * ratio.sqrt()).round() as usize;
            let offsets =
                Tensor::<2>::random([n, 2], Distribution::Uniform(0.0, cell as f64), device)
                    .into_data()
                    .convert::<f32>()
                    .try_to_vec::<f32>()
                    .unwrap_or_default();
            let mut keep = vec![1f32; n * height * width];
            for i in 0..n {
                let (oy, ox) = (offsets[2 * i] as usize, offsets[2 * i + 1] as usize);
                for y in 0..height {
                    let in_y = (y + cell - oy % cell) % cell < side;
                    if !in_y {
                        continue;
                    }
                    for x in 0..width {
                        if (x + cell - ox % cell) % cell < side {
                            keep[(i * height + y) * width + x] = 0.0;
                        }
                    }
                }
            }
            Tensor::from_data(TensorData::new(keep, [n, 1, height, width]), device)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masks_hide_about_the_ratio() {
        let d = Device::flex();
        d.seed(3);
        for kind in [PixelMaskKind::Grid, PixelMaskKind::Random, PixelMaskKind::Patch] {
            let m = pixel_keep_mask(kind, 0.5, 16, 4, 112, 154, &d).unwrap();
            assert_eq!(m.dims(), [4, 1, 112, 154]);
            let hidden = 1.0 - m.mean().into_scalar::<f32>();
            assert!((hidden - 0.5).abs() < 0.15, "{kind:?}: {hidden}");
        }
        assert!(pixel_keep_mask(PixelMaskKind::Grid, 0.0, 16, 1, 8, 8, &d).is_none());
    }
}
