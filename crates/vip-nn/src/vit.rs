//! DINOv2 Vision Transformer (Oquab et al., "DINOv2: Learning Robust Visual Features without
//! Supervision", 2023), the image encoder of VIRT.
//!
//! Parameter paths mirror the official torch-hub / timm checkpoint names
//! (`patch_embed.proj`, `blocks.N.attn.qkv`, `blocks.N.ls1.gamma`, `norm`, ...), so that
//! [`crate::import`] only renames keys for the other layouts (Hugging Face, block chunks).
//!
//! The position embedding is stored at its pre-training grid (37x37 for 518 px) and resized
//! bicubically to whatever grid the input gives, non-square included (154x112 px → 11x8
//! patches), reproducing PyTorch's `F.interpolate(mode="bicubic", align_corners=False)`:
//! with `interpolate_offset > 0` like the torch-hub code (scale factor `(n + offset) / M`),
//! with `interpolate_offset = 0` like Hugging Face `Dinov2Model` (target size).

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{gelu, softmax};

use crate::error::NnError;

/// Configuration of a DINOv2 ViT; presets [`VitConfig::vit_s14`], [`VitConfig::vit_b14`],
/// [`VitConfig::tiny`].
#[derive(Config, Debug, PartialEq)]
pub struct VitConfig {
    /// Token width (384 for ViT-S, 768 for ViT-B).
    pub embed_dim: usize,
    /// Number of transformer blocks.
    pub depth: usize,
    /// Number of attention heads.
    pub num_heads: usize,
    /// Hidden width of the MLP as a multiple of `embed_dim`.
    #[config(default = 4.0)]
    pub mlp_ratio: f64,
    /// Side of a square patch in pixels.
    #[config(default = 14)]
    pub patch_size: usize,
    /// Image side the position embedding was trained at (518 → 37x37 patches).
    #[config(default = 518)]
    pub pretrain_image_size: usize,
    /// Input channels.
    #[config(default = 3)]
    pub in_channels: usize,
    /// LayerNorm epsilon.
    #[config(default = 1e-6)]
    pub layer_norm_eps: f64,
    /// Initial LayerScale value (checkpoints overwrite it).
    #[config(default = 1.0)]
    pub layer_scale_init: f64,
    /// torch-hub's bicubic resize offset (0.1); 0 resizes to the target size as Hugging Face does.
    #[config(default = 0.1)]
    pub interpolate_offset: f64,
}

impl VitConfig {
    /// DINOv2 ViT-S/14: 384 wide, 12 blocks, 6 heads (22 M parameters).
    pub fn vit_s14() -> Self {
        Self::new(384, 12, 6)
    }

    /// DINOv2 ViT-B/14: 768 wide, 12 blocks, 12 heads (86 M parameters).
    pub fn vit_b14() -> Self {
        Self::new(768, 12, 12)
    }

    /// A CPU-sized ViT for tests: 32 wide, 2 blocks, 2 heads, position grid 4x4 (56 px).
    pub fn tiny() -> Self {
        Self::new(32, 2, 2).with_pretrain_image_size(56)
    }

    /// Side of the position-embedding grid the weights were trained with.
    pub fn pos_grid(&self) -> usize {
        self.pretrain_image_size / self.patch_size
    }

    /// Patch grid `(rows, cols)` for an input of `height` x `width` pixels.
    pub fn grid_for(&self, height: usize, width: usize) -> (usize, usize) {
        (height / self.patch_size, width / self.patch_size)
    }

    /// Checks the configuration is consistent.
    pub fn validate(&self) -> crate::Result<()> {
        self.validate_at("vit")
    }

    /// [`VitConfig::validate`], naming fields under `prefix` (e.g. `model.encoder`).
    pub fn validate_at(&self, prefix: &str) -> crate::Result<()> {
        use crate::limits::{at_least, count, heads, real, MAX_IMAGE_SIDE, MAX_LAYERS, MAX_WIDTH};
        let f = |name: &str| format!("{prefix}.{name}");
        count(&f("embed_dim"), self.embed_dim, 1..=MAX_WIDTH)?;
        count(&f("depth"), self.depth, 1..=MAX_LAYERS)?;
        heads(&f("num_heads"), self.num_heads, &f("embed_dim"), self.embed_dim)?;
        real(&f("mlp_ratio"), self.mlp_ratio, 0.0, MAX_WIDTH as f64, false)?;
        let hidden = (self.embed_dim as f64 * self.mlp_ratio) as usize;
        if !(1..=MAX_WIDTH).contains(&hidden) {
            return Err(NnError::Config(format!(
                "{} = {}: embed_dim x mlp_ratio = {hidden} must be in 1..={MAX_WIDTH}",
                f("mlp_ratio"),
                self.mlp_ratio
            )));
        }
        count(&f("patch_size"), self.patch_size, 1..=MAX_IMAGE_SIDE)?;
        count(&f("pretrain_image_size"), self.pretrain_image_size, 1..=MAX_IMAGE_SIDE)?;
        if self.pos_grid() == 0 {
            return Err(NnError::Config(format!(
                "{} = {}: gives an empty position grid with patch_size {}",
                f("pretrain_image_size"),
                self.pretrain_image_size,
                self.patch_size
            )));
        }
        count(&f("in_channels"), self.in_channels, 1..=MAX_WIDTH)?;
        real(&f("layer_norm_eps"), self.layer_norm_eps, f64::MIN_POSITIVE, 1.0, false)?;
        real(&f("layer_scale_init"), self.layer_scale_init, -1e6, 1e6, false)?;
        at_least(&f("interpolate_offset"), self.interpolate_offset, 0.0)?;
        Ok(())
    }

    /// Builds the encoder with freshly initialised weights.
    pub fn init(&self, device: &Device) -> Vit {
        let d = self.embed_dim;
        let grid = self.pos_grid();
        let mlp_hidden = (d as f64 * self.mlp_ratio) as usize;
        Vit {
            cls_token: Initializer::Normal { mean: 0.0, std: 1e-6 }.init([1, 1, d], device),
            pos_embed: Initializer::Normal { mean: 0.0, std: 0.02 }
                .init([1, 1 + grid * grid, d], device),
            patch_embed: PatchEmbed {
                proj: Conv2dConfig::new([self.in_channels, d], [self.patch_size, self.patch_size])
                    .with_stride([self.patch_size, self.patch_size])
                    .init(device),
            },
            blocks: (0..self.depth)
                .map(|_| {
                    BlockConfig::new(d, self.num_heads, mlp_hidden)
                        .with_layer_norm_eps(self.layer_norm_eps)
                        .with_layer_scale_init(self.layer_scale_init)
                        .init(device)
                })
                .collect(),
            norm: LayerNormConfig::new(d).with_epsilon(self.layer_norm_eps).init(device),
            embed_dim: d,
            patch_size: self.patch_size,
            pos_grid: grid,
            interpolate_offset: self.interpolate_offset,
        }
    }
}

/// Patch embedding: a strided convolution (`patch_embed.proj`).
#[derive(Module, Debug)]
pub struct PatchEmbed {
    /// `[embed_dim, in_channels, patch, patch]` convolution with stride = patch.
    pub proj: Conv2d,
}

/// LayerScale: a learned per-channel scale of a residual branch (`ls1.gamma`).
#[derive(Module, Debug)]
pub struct LayerScale {
    /// Per-channel scale, `[embed_dim]`.
    pub gamma: Param<Tensor<1>>,
}

impl LayerScale {
    /// # Shapes
    /// - `x`: `[batch, tokens, dim]` → same.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        x * self.gamma.val().unsqueeze_dims::<3>(&[0, 1])
    }
}

/// Multi-head self-attention with a fused `qkv` projection.
#[derive(Module, Debug)]
pub struct Attention {
    /// Fused query/key/value projection, PyTorch weight `[3 * dim, dim]` (q, k, v stacked).
    pub qkv: Linear,
    /// Output projection.
    pub proj: Linear,
    /// Number of heads.
    pub num_heads: usize,
}

impl Attention {
    /// # Shapes
    /// - `x`: `[batch, tokens, dim]` → `[batch, tokens, dim]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, n, d] = x.dims();
        let h = self.num_heads;
        let hd = d / h;
        // [b, n, 3, h, hd] -> [3, b, h, n, hd]
        let qkv = self.qkv.forward(x).reshape([b, n, 3, h, hd]).permute([2, 0, 3, 1, 4]);
        let q = qkv.clone().narrow(0, 0, 1).squeeze_dim::<4>(0);
        let k = qkv.clone().narrow(0, 1, 1).squeeze_dim::<4>(0);
        let v = qkv.narrow(0, 2, 1).squeeze_dim::<4>(0);
        let attn = q.mul_scalar((hd as f64).powf(-0.5)).matmul(k.swap_dims(2, 3));
        let attn = softmax(attn, 3);
        let out = attn.matmul(v).swap_dims(1, 2).reshape([b, n, d]);
        self.proj.forward(out)
    }
}

/// Two-layer MLP with exact (erf) GELU.
#[derive(Module, Debug)]
pub struct Mlp {
    /// Expansion layer.
    pub fc1: Linear,
    /// Projection back to the token width.
    pub fc2: Linear,
}

impl Mlp {
    /// # Shapes
    /// - `x`: `[batch, tokens, dim]` → same.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.fc2.forward(gelu(self.fc1.forward(x)))
    }
}

/// Configuration of one pre-norm transformer block with LayerScale.
#[derive(Config, Debug)]
pub struct BlockConfig {
    /// Token width.
    pub dim: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// MLP hidden width.
    pub mlp_hidden: usize,
    /// LayerNorm epsilon.
    #[config(default = 1e-6)]
    pub layer_norm_eps: f64,
    /// Initial LayerScale value.
    #[config(default = 1.0)]
    pub layer_scale_init: f64,
}

impl BlockConfig {
    /// Builds the block.
    pub fn init(&self, device: &Device) -> Block {
        let d = self.dim;
        let ls = || LayerScale {
            gamma: Initializer::Constant { value: self.layer_scale_init }.init([d], device),
        };
        Block {
            norm1: LayerNormConfig::new(d).with_epsilon(self.layer_norm_eps).init(device),
            attn: Attention {
                qkv: LinearConfig::new(d, 3 * d).init(device),
                proj: LinearConfig::new(d, d).init(device),
                num_heads: self.num_heads,
            },
            ls1: ls(),
            norm2: LayerNormConfig::new(d).with_epsilon(self.layer_norm_eps).init(device),
            mlp: Mlp {
                fc1: LinearConfig::new(d, self.mlp_hidden).init(device),
                fc2: LinearConfig::new(self.mlp_hidden, d).init(device),
            },
            ls2: ls(),
        }
    }
}

/// One DINOv2 block: `x + ls1(attn(norm1(x)))`, then `x + ls2(mlp(norm2(x)))`.
#[derive(Module, Debug)]
pub struct Block {
    /// Norm before attention.
    pub norm1: LayerNorm,
    /// Self-attention.
    pub attn: Attention,
    /// LayerScale of the attention branch.
    pub ls1: LayerScale,
    /// Norm before the MLP.
    pub norm2: LayerNorm,
    /// Feed-forward branch.
    pub mlp: Mlp,
    /// LayerScale of the MLP branch.
    pub ls2: LayerScale,
}

impl Block {
    /// # Shapes
    /// - `x`: `[batch, tokens, dim]` → same.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let x = x.clone() + self.ls1.forward(self.attn.forward(self.norm1.forward(x)));
        x.clone() + self.ls2.forward(self.mlp.forward(self.norm2.forward(x)))
    }
}

/// The DINOv2 encoder. Build it with [`VitConfig::init`], load weights with
/// [`crate::import::load_vit`].
#[derive(Module, Debug)]
pub struct Vit {
    /// Class token, `[1, 1, dim]`.
    pub cls_token: Param<Tensor<3>>,
    /// Position embedding at the pre-training grid, `[1, 1 + M*M, dim]`.
    pub pos_embed: Param<Tensor<3>>,
    /// Patch embedding.
    pub patch_embed: PatchEmbed,
    /// Transformer blocks.
    pub blocks: Vec<Block>,
    /// Final LayerNorm.
    pub norm: LayerNorm,
    /// Token width.
    pub embed_dim: usize,
    /// Patch side in pixels.
    pub patch_size: usize,
    /// Side M of the stored position grid.
    pub pos_grid: usize,
    /// Bicubic resize offset (see [`VitConfig::interpolate_offset`]).
    pub interpolate_offset: f64,
}

impl Vit {
    /// Checks that an image batch can be encoded: 4-D, 3 channels, at least one patch.
    pub fn check_input(&self, dims: &[usize]) -> crate::Result<()> {
        let channels = self.patch_embed.proj.weight.dims()[1];
        if dims.len() != 4 || dims[1] != channels {
            return Err(NnError::Shape(format!(
                "encoder input must be [batch, {channels}, height, width], got {dims:?}"
            )));
        }
        if dims[2] < self.patch_size || dims[3] < self.patch_size {
            return Err(NnError::Shape(format!(
                "image {}x{} (HxW) is smaller than one {p}x{p} patch",
                dims[2],
                dims[3],
                p = self.patch_size
            )));
        }
        Ok(())
    }

    /// Encodes images into final-norm tokens (cls first, then patches row-major).
    ///
    /// # Shapes
    /// - `images`: `[batch, 3, height, width]`, ImageNet-normalised.
    /// - returns `[batch, 1 + (height/14) * (width/14), dim]`.
    pub fn forward(&self, images: Tensor<4>) -> Tensor<3> {
        self.norm.forward(self.forward_features(images))
    }

    /// Tokens after the last block, before the final norm.
    ///
    /// # Shapes
    /// - `images`: `[batch, 3, height, width]` → `[batch, 1 + patches, dim]`.
    pub fn forward_features(&self, images: Tensor<4>) -> Tensor<3> {
        let mut x = self.embed(images);
        for block in &self.blocks {
            x = block.forward(x);
        }
        x
    }

    /// Patch embedding + class token + resized position embedding.
    ///
    /// # Shapes
    /// - `images`: `[batch, 3, height, width]` → `[batch, 1 + patches, dim]`.
    pub fn embed(&self, images: Tensor<4>) -> Tensor<3> {
        let [b, _, _, _] = images.dims();
        let patches = self.patch_embed.proj.forward(images);
        let [_, d, gh, gw] = patches.dims();
        let patches = patches.reshape([b, d, gh * gw]).swap_dims(1, 2);
        let cls = self.cls_token.val().expand([b, 1, d]);
        let x = Tensor::cat(vec![cls, patches], 1);
        x + self.pos_embed_for_grid(gh, gw)
    }

    /// The position embedding resized to a `rows` x `cols` patch grid.
    ///
    /// # Shapes
    /// - returns `[1, 1 + rows * cols, dim]`.
    pub fn pos_embed_for_grid(&self, rows: usize, cols: usize) -> Tensor<3> {
        let m = self.pos_grid;
        let pos = self.pos_embed.val();
        // Both reference implementations skip the resize for the square trained grid.
        if rows == m && cols == m {
            return pos;
        }
        let d = self.embed_dim;
        let device = pos.device();
        let cls_pos = pos.clone().narrow(1, 0, 1);
        let patch_pos = pos.narrow(1, 1, m * m).reshape([m * m, d]);
        let scale = |n: usize| {
            (self.interpolate_offset > 0.0).then(|| (n as f64 + self.interpolate_offset) / m as f64)
        };
        let wr = bicubic_weights(m, rows, scale(rows));
        let wc = bicubic_weights(m, cols, scale(cols));
        // Separable bicubic as one [rows*cols, M*M] matrix (Kronecker product of the two).
        let mut kron = vec![0f32; rows * cols * m * m];
        for r in 0..rows {
            for c in 0..cols {
                let row = (r * cols + c) * m * m;
                for i in 0..m {
                    let a = wr[r * m + i];
                    if a == 0.0 {
                        continue;
                    }
                    for j in 0..m {
                        kron[row + i * m + j] = a * wc[c * m + j];
                    }
                }
            }
        }
        let kron = Tensor::<2>::from_data(TensorData::new(kron, [rows * cols, m * m]), &device);
        let resized = kron.matmul(patch_pos).reshape([1, rows * cols, d]);
        Tensor::cat(vec![cls_pos, resized], 1)
    }
}

/// Row-stochastic-ish `[out, in]` matrix of PyTorch's bicubic resize along one axis
/// (`align_corners=False`, A = -0.75, border indices clamped). `scale` is the user scale
/// factor when one was given (torch-hub's offset trick), else the ratio of sizes is used.
pub fn bicubic_weights(input: usize, output: usize, scale: Option<f64>) -> Vec<f32> {
    const A: f32 = -0.75;
    let cc1 = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let cc2 = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    // PyTorch: area_pixel_compute_scale → 1/scale if given, else in/out (computed in float).
    let step = match scale {
        Some(s) if s > 0.0 => (1.0 / s) as f32,
        _ => input as f32 / output as f32,
    };
    let mut w = vec![0f32; output * input];
    for o in 0..output {
        let real = step * (o as f32 + 0.5) - 0.5;
        let base = real.floor();
        let t = real - base;
        let coeffs = [cc2(t + 1.0), cc1(t), cc1(1.0 - t), cc2(2.0 - t)];
        for (k, coeff) in coeffs.iter().enumerate() {
            let idx = (base as i64 - 1 + k as i64).clamp(0, input as i64 - 1) as usize;
            w[o * input + idx] += coeff;
        }
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bicubic_identity_when_sizes_match() {
        let w = bicubic_weights(5, 5, None);
        for o in 0..5 {
            for i in 0..5 {
                let expect = if o == i { 1.0 } else { 0.0 };
                assert!((w[o * 5 + i] - expect).abs() < 1e-6, "{o},{i}: {}", w[o * 5 + i]);
            }
        }
    }

    #[test]
    fn bicubic_rows_sum_to_one() {
        for (i, o) in [(37, 11), (37, 8), (4, 7), (3, 2)] {
            let w = bicubic_weights(i, o, Some((o as f64 + 0.1) / i as f64));
            for r in 0..o {
                let s: f32 = w[r * i..(r + 1) * i].iter().sum();
                assert!((s - 1.0).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn token_count_for_non_square_input() {
        let device = Device::flex();
        let vit = VitConfig::tiny().init(&device);
        let x = Tensor::<4>::zeros([2, 3, 154, 112], &device);
        assert_eq!(vit.forward(x).dims(), [2, 1 + 11 * 8, 32]);
    }
}
