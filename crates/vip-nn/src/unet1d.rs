//! Diffusion Policy's `ConditionalUnet1D` (Chi et al., RSS 2023): a 1-D convolutional U-Net
//! over the action sequence, every residual block conditioned by FiLM on the diffusion-step
//! embedding concatenated with the observation features.

use burn::nn::conv::{Conv1d, Conv1dConfig, ConvTranspose1d, ConvTranspose1dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig, PaddingConfig1d};
use burn::prelude::*;
use burn::tensor::activation::mish;

/// U-Net configuration.
#[derive(Config, Debug, PartialEq)]
pub struct Unet1dConfig {
    /// Action width (input and output channels).
    pub action_dim: usize,
    /// Width of the global condition (observation features).
    pub global_cond_dim: usize,
    /// Channels of each resolution (Diffusion Policy: 256, 512, 1024).
    #[config(default = "vec![256, 512, 1024]")]
    pub down_dims: Vec<usize>,
    /// Width of the sinusoidal diffusion-step embedding.
    #[config(default = 128)]
    pub step_embed_dim: usize,
    /// Convolution kernel.
    #[config(default = 5)]
    pub kernel_size: usize,
    /// GroupNorm groups.
    #[config(default = 8)]
    pub n_groups: usize,
}

impl Unet1dConfig {
    /// Factor by which the sequence length must be divisible.
    pub fn length_multiple(&self) -> usize {
        1 << (self.down_dims.len() - 1)
    }

    /// Builds the U-Net.
    pub fn init(&self, device: &Device) -> Unet1d {
        let cond = self.step_embed_dim + self.global_cond_dim;
        let res = |cin: usize, cout: usize| {
            ResidualBlock1dConfig::new(cin, cout, cond, self.kernel_size, self.n_groups)
                .init(device)
        };
        let dims: Vec<usize> =
            std::iter::once(self.action_dim).chain(self.down_dims.iter().copied()).collect();
        let pairs: Vec<(usize, usize)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
        let n = pairs.len();
        let down = pairs
            .iter()
            .enumerate()
            .map(|(i, &(din, dout))| DownStage {
                res1: res(din, dout),
                res2: res(dout, dout),
                downsample: (i + 1 < n).then(|| {
                    Conv1dConfig::new(dout, dout, 3)
                        .with_stride(2)
                        .with_padding(PaddingConfig1d::Explicit(1, 1))
                        .init(device)
                }),
            })
            .collect();
        let mid = *self.down_dims.last().expect("at least one resolution");
        let up = pairs[1..]
            .iter()
            .rev()
            .map(|&(din, dout)| UpStage {
                res1: res(2 * dout, din),
                res2: res(din, din),
                upsample: ConvTranspose1dConfig::new([din, din], 4)
                    .with_stride(2)
                    .with_padding(1)
                    .init(device),
            })
            .collect();
        let d0 = self.down_dims[0];
        let e = self.step_embed_dim;
        Unet1d {
            step_fc1: LinearConfig::new(e, 4 * e).init(device),
            step_fc2: LinearConfig::new(4 * e, e).init(device),
            down,
            mid1: res(mid, mid),
            mid2: res(mid, mid),
            up,
            final_block: Conv1dBlockConfig::new(d0, d0, self.kernel_size, self.n_groups)
                .init(device),
            final_conv: Conv1dConfig::new(d0, self.action_dim, 1).init(device),
            step_embed_dim: e,
        }
    }
}

/// Conv1d → GroupNorm → Mish.
#[derive(Config, Debug)]
pub struct Conv1dBlockConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Kernel.
    pub kernel_size: usize,
    /// GroupNorm groups.
    pub n_groups: usize,
}

impl Conv1dBlockConfig {
    /// Builds the block.
    pub fn init(&self, device: &Device) -> Conv1dBlock {
        let p = self.kernel_size / 2;
        Conv1dBlock {
            conv: Conv1dConfig::new(self.in_channels, self.out_channels, self.kernel_size)
                .with_padding(PaddingConfig1d::Explicit(p, p))
                .init(device),
            norm: GroupNormConfig::new(self.n_groups, self.out_channels).init(device),
        }
    }
}

/// See [`Conv1dBlockConfig`].
#[derive(Module, Debug)]
pub struct Conv1dBlock {
    /// Convolution.
    pub conv: Conv1d,
    /// Norm.
    pub norm: GroupNorm,
}

impl Conv1dBlock {
    /// # Shapes
    /// - `x`: `[batch, in, length]` → `[batch, out, length]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        mish(self.norm.forward(self.conv.forward(x)))
    }
}

/// FiLM-conditioned residual block (`ConditionalResidualBlock1D`).
#[derive(Config, Debug)]
pub struct ResidualBlock1dConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Condition width.
    pub cond_dim: usize,
    /// Kernel.
    pub kernel_size: usize,
    /// GroupNorm groups.
    pub n_groups: usize,
}

impl ResidualBlock1dConfig {
    /// Builds the block.
    pub fn init(&self, device: &Device) -> ResidualBlock1d {
        let block = |cin| {
            Conv1dBlockConfig::new(cin, self.out_channels, self.kernel_size, self.n_groups)
                .init(device)
        };
        ResidualBlock1d {
            block1: block(self.in_channels),
            block2: block(self.out_channels),
            cond_encoder: LinearConfig::new(self.cond_dim, 2 * self.out_channels).init(device),
            residual_conv: (self.in_channels != self.out_channels)
                .then(|| Conv1dConfig::new(self.in_channels, self.out_channels, 1).init(device)),
        }
    }
}

/// See [`ResidualBlock1dConfig`].
#[derive(Module, Debug)]
pub struct ResidualBlock1d {
    /// First conv block.
    pub block1: Conv1dBlock,
    /// Second conv block.
    pub block2: Conv1dBlock,
    /// Mish → Linear to per-channel (scale, bias).
    pub cond_encoder: Linear,
    /// 1x1 projection of the residual when widths differ.
    pub residual_conv: Option<Conv1d>,
}

impl ResidualBlock1d {
    /// # Shapes
    /// - `x`: `[batch, in, length]`, `cond`: `[batch, cond_dim]` → `[batch, out, length]`.
    pub fn forward(&self, x: Tensor<3>, cond: Tensor<2>) -> Tensor<3> {
        let out = self.block1.forward(x.clone());
        let [b, c, _] = out.dims();
        let film = self.cond_encoder.forward(mish(cond)).reshape([b, 2, c, 1]);
        let scale = film.clone().narrow(1, 0, 1).reshape([b, c, 1]);
        let bias = film.narrow(1, 1, 1).reshape([b, c, 1]);
        let out = self.block2.forward(out * scale + bias);
        let residual = match &self.residual_conv {
            Some(conv) => conv.forward(x),
            None => x,
        };
        out + residual
    }
}

/// One down-sampling resolution.
#[derive(Module, Debug)]
pub struct DownStage {
    /// First residual block.
    pub res1: ResidualBlock1d,
    /// Second residual block.
    pub res2: ResidualBlock1d,
    /// Stride-2 convolution (absent at the lowest resolution).
    pub downsample: Option<Conv1d>,
}

/// One up-sampling resolution.
#[derive(Module, Debug)]
pub struct UpStage {
    /// First residual block (input: features + skip).
    pub res1: ResidualBlock1d,
    /// Second residual block.
    pub res2: ResidualBlock1d,
    /// Stride-2 transposed convolution.
    pub upsample: ConvTranspose1d,
}

/// See [`Unet1dConfig`].
#[derive(Module, Debug)]
pub struct Unet1d {
    /// Step embedding MLP, first layer.
    pub step_fc1: Linear,
    /// Step embedding MLP, second layer.
    pub step_fc2: Linear,
    /// Down path.
    pub down: Vec<DownStage>,
    /// Middle blocks.
    pub mid1: ResidualBlock1d,
    /// Middle blocks.
    pub mid2: ResidualBlock1d,
    /// Up path.
    pub up: Vec<UpStage>,
    /// Last conv block.
    pub final_block: Conv1dBlock,
    /// 1x1 conv to the action width.
    pub final_conv: Conv1d,
    /// Step embedding width.
    pub step_embed_dim: usize,
}

/// Sinusoidal embedding of diffusion steps (`SinusoidalPosEmb`).
///
/// # Shapes
/// - returns `[steps.len(), dim]`.
pub fn sinusoidal_embedding(steps: &[f32], dim: usize, device: &Device) -> Tensor<2> {
    let half = dim / 2;
    let scale = (10000f32).ln() / (half.max(2) - 1) as f32;
    let mut out = Vec::with_capacity(steps.len() * dim);
    for &t in steps {
        let args: Vec<f32> = (0..half).map(|i| t * (-(i as f32) * scale).exp()).collect();
        out.extend(args.iter().map(|a| a.sin()));
        out.extend(args.iter().map(|a| a.cos()));
    }
    Tensor::from_data(TensorData::new(out, [steps.len(), 2 * half]), device)
}

impl Unet1d {
    /// Predicts the noise of `sample` at diffusion steps `steps`.
    ///
    /// # Shapes
    /// - `sample`: `[batch, length, action_dim]` (length a multiple of [`Unet1dConfig::length_multiple`])
    /// - `steps`: one step per batch element; `global_cond`: `[batch, global_cond_dim]`
    /// - returns `[batch, length, action_dim]`
    pub fn forward(&self, sample: Tensor<3>, steps: &[f32], global_cond: Tensor<2>) -> Tensor<3> {
        let device = sample.device();
        let step = sinusoidal_embedding(steps, self.step_embed_dim, &device).cast(sample.dtype());
        let step = self.step_fc2.forward(mish(self.step_fc1.forward(step)));
        let cond = Tensor::cat(vec![step, global_cond], 1);
        let mut x = sample.swap_dims(1, 2);
        let mut skips = Vec::new();
        for stage in &self.down {
            x = stage.res2.forward(stage.res1.forward(x, cond.clone()), cond.clone());
            skips.push(x.clone());
            if let Some(down) = &stage.downsample {
                x = down.forward(x);
            }
        }
        x = self.mid2.forward(self.mid1.forward(x, cond.clone()), cond.clone());
        for stage in &self.up {
            let skip = skips.pop().expect("one skip per stage");
            x = Tensor::cat(vec![x, skip], 1);
            x = stage.res2.forward(stage.res1.forward(x, cond.clone()), cond.clone());
            x = stage.upsample.forward(x);
        }
        self.final_conv.forward(self.final_block.forward(x)).swap_dims(1, 2)
    }
}
