//! ResNet18 (He et al. 2016) image backbone of the baselines, with BatchNorm (ACT, ConvMLP)
//! or GroupNorm (Diffusion Policy, which replaces every BatchNorm by GroupNorm with 16
//! channels per group). Names follow torchvision (`conv1`, `bn1`, `layer1.0.conv1`, ...)
//! except the projection shortcut (`downsample_conv`, `downsample_norm`). Widths are
//! configurable so tests can use the same structure at a fraction of the size.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, GroupNorm, GroupNormConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::relu;

/// Which normalisation the backbone uses.
#[derive(Config, Debug, PartialEq, Copy)]
pub enum NormKind {
    /// BatchNorm (torchvision's ResNet18).
    Batch,
    /// GroupNorm with 16 channels per group (Diffusion Policy).
    Group,
}

/// ResNet18 configuration.
#[derive(Config, Debug, PartialEq)]
pub struct ResNetConfig {
    /// Channels of the four stages (torchvision: 64, 128, 256, 512).
    #[config(default = "[64, 128, 256, 512]")]
    pub widths: [usize; 4],
    /// Normalisation.
    #[config(default = "NormKind::Batch")]
    pub norm: NormKind,
}

impl ResNetConfig {
    /// The tiny variant for tests: widths 8, 16, 16, 32.
    pub fn tiny(norm: NormKind) -> Self {
        Self::new().with_widths([8, 16, 16, 32]).with_norm(norm)
    }

    /// Checks the widths (`prefix` names the table, e.g. `model.backbone`): each in
    /// 1..=[`crate::limits::MAX_WIDTH`] and, with GroupNorm, divisible into its groups.
    pub fn validate_at(&self, prefix: &str) -> crate::Result<()> {
        for (i, &w) in self.widths.iter().enumerate() {
            let field = format!("{prefix}.widths[{i}]");
            crate::limits::count(&field, w, 1..=crate::limits::MAX_WIDTH)?;
            let groups = (w / 16).max(1);
            if self.norm == NormKind::Group && w % groups != 0 {
                return Err(crate::NnError::Config(format!(
                    "{field} = {w}: GroupNorm puts 16 channels in a group, so it must be a \
                     multiple of {groups} (e.g. a multiple of 16)"
                )));
            }
        }
        Ok(())
    }

    /// Channels of the output feature map.
    pub fn out_channels(&self) -> usize {
        self.widths[3]
    }

    /// Size `(h, w)` of the output feature map for a `height` x `width` image: the 7x7 stride-2
    /// stem, the stride-2 max-pool and three stride-2 stages, each `⌊(n − 1) / 2⌋ + 1` with
    /// their padding.
    pub fn feature_size(&self, height: usize, width: usize) -> (usize, usize) {
        feature_size(height, width)
    }

    /// Builds the backbone.
    pub fn init(&self, device: &Device) -> ResNet {
        let w = self.widths;
        let stage = |cin: usize, cout: usize, stride: usize| {
            vec![
                BasicBlockConfig::new(cin, cout, stride, self.norm).init(device),
                BasicBlockConfig::new(cout, cout, 1, self.norm).init(device),
            ]
        };
        ResNet {
            conv1: Conv2dConfig::new([3, w[0]], [7, 7])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(3, 3, 3, 3))
                .with_bias(false)
                .init(device),
            bn1: norm2d(self.norm, w[0], device),
            maxpool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            layer1: stage(w[0], w[0], 1),
            layer2: stage(w[0], w[1], 2),
            layer3: stage(w[1], w[2], 2),
            layer4: stage(w[2], w[3], 2),
        }
    }
}

/// BatchNorm or GroupNorm over `[batch, channels, h, w]`.
#[derive(Module, Debug)]
pub enum Norm2d {
    /// BatchNorm.
    Batch(BatchNorm),
    /// GroupNorm.
    Group(GroupNorm),
}

impl Norm2d {
    /// # Shapes
    /// - `x`: `[batch, channels, h, w]` → same.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Norm2d::Batch(n) => n.forward(x),
            Norm2d::Group(n) => n.forward(x),
        }
    }
}

fn norm2d(kind: NormKind, channels: usize, device: &Device) -> Norm2d {
    match kind {
        NormKind::Batch => Norm2d::Batch(BatchNormConfig::new(channels).init(device)),
        NormKind::Group => {
            Norm2d::Group(GroupNormConfig::new((channels / 16).max(1), channels).init(device))
        }
    }
}

/// One residual block: two 3x3 convolutions, projection shortcut when the shape changes.
#[derive(Config, Debug)]
pub struct BasicBlockConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Stride of the first convolution.
    pub stride: usize,
    /// Normalisation.
    pub norm: NormKind,
}

impl BasicBlockConfig {
    /// Builds the block.
    pub fn init(&self, device: &Device) -> BasicBlock {
        let conv3 = |cin: usize, cout: usize, stride: usize| {
            Conv2dConfig::new([cin, cout], [3, 3])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(false)
                .init(device)
        };
        let project = self.stride != 1 || self.in_channels != self.out_channels;
        BasicBlock {
            conv1: conv3(self.in_channels, self.out_channels, self.stride),
            bn1: norm2d(self.norm, self.out_channels, device),
            conv2: conv3(self.out_channels, self.out_channels, 1),
            bn2: norm2d(self.norm, self.out_channels, device),
            downsample_conv: project.then(|| {
                Conv2dConfig::new([self.in_channels, self.out_channels], [1, 1])
                    .with_stride([self.stride, self.stride])
                    .with_bias(false)
                    .init(device)
            }),
            downsample_norm: project.then(|| norm2d(self.norm, self.out_channels, device)),
        }
    }
}

/// See [`BasicBlockConfig`].
#[derive(Module, Debug)]
pub struct BasicBlock {
    /// First 3x3 convolution.
    pub conv1: Conv2d,
    /// Its norm.
    pub bn1: Norm2d,
    /// Second 3x3 convolution.
    pub conv2: Conv2d,
    /// Its norm.
    pub bn2: Norm2d,
    /// 1x1 projection of the shortcut.
    pub downsample_conv: Option<Conv2d>,
    /// Its norm.
    pub downsample_norm: Option<Norm2d>,
}

impl BasicBlock {
    /// # Shapes
    /// - `x`: `[batch, in, h, w]` → `[batch, out, h/stride, w/stride]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = relu(self.bn1.forward(self.conv1.forward(x.clone())));
        let y = self.bn2.forward(self.conv2.forward(y));
        let shortcut = match (&self.downsample_conv, &self.downsample_norm) {
            (Some(c), Some(n)) => n.forward(c.forward(x)),
            _ => x,
        };
        relu(y + shortcut)
    }
}

/// ResNet18 without its classifier: images to a stride-32 feature map.
#[derive(Module, Debug)]
pub struct ResNet {
    /// 7x7 stride-2 stem.
    pub conv1: Conv2d,
    /// Stem norm.
    pub bn1: Norm2d,
    /// 3x3 stride-2 max-pool.
    pub maxpool: MaxPool2d,
    /// Stage 1.
    pub layer1: Vec<BasicBlock>,
    /// Stage 2.
    pub layer2: Vec<BasicBlock>,
    /// Stage 3.
    pub layer3: Vec<BasicBlock>,
    /// Stage 4.
    pub layer4: Vec<BasicBlock>,
}

impl ResNet {
    /// # Shapes
    /// - `images`: `[batch, 3, H, W]` → `[batch, widths[3], ~H/32, ~W/32]`.
    pub fn forward(&self, images: Tensor<4>) -> Tensor<4> {
        let mut x = self.maxpool.forward(relu(self.bn1.forward(self.conv1.forward(images))));
        for block in self.layer1.iter().chain(&self.layer2).chain(&self.layer3).chain(&self.layer4)
        {
            x = block.forward(x);
        }
        x
    }

    /// Global average pool of the feature map.
    ///
    /// # Shapes
    /// - `images`: `[batch, 3, H, W]` → `[batch, widths[3]]`.
    pub fn pooled(&self, images: Tensor<4>) -> Tensor<2> {
        let f = self.forward(images);
        let [b, c, h, w] = f.dims();
        f.reshape([b, c, h * w]).mean_dim(2).reshape([b, c])
    }
}

/// Spatial soft-argmax (Levine et al. 2016; Diffusion Policy's `SpatialSoftmax`): a 1x1
/// convolution to `keypoints` maps, softmax over positions, expected (x, y) in [-1, 1].
#[derive(Module, Debug)]
pub struct SpatialSoftmax {
    /// Feature map → keypoint logits.
    pub keypoint_conv: Conv2d,
}

impl SpatialSoftmax {
    /// Builds the layer.
    pub fn new(channels: usize, keypoints: usize, device: &Device) -> Self {
        Self { keypoint_conv: Conv2dConfig::new([channels, keypoints], [1, 1]).init(device) }
    }

    /// # Shapes
    /// - `features`: `[batch, channels, h, w]` → `[batch, 2 * keypoints]` (x, y per keypoint).
    pub fn forward(&self, features: Tensor<4>) -> Tensor<2> {
        let f = self.keypoint_conv.forward(features);
        let [b, k, h, w] = f.dims();
        let device = f.device();
        let attn = burn::tensor::activation::softmax(f.reshape([b, k, h * w]), 2);
        let lin = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|i| if n == 1 { 0.0 } else { -1.0 + 2.0 * i as f32 / (n - 1) as f32 })
                .collect()
        };
        let (xs, ys) = (lin(w), lin(h));
        let mut grid = Vec::with_capacity(h * w * 2);
        for &y in &ys {
            for &x in &xs {
                grid.push(x);
                grid.push(y);
            }
        }
        let grid = Tensor::<2>::from_data(TensorData::new(grid, [h * w, 2]), &device);
        attn.matmul(grid.unsqueeze_dim::<3>(0)).reshape([b, 2 * k])
    }
}

/// Height and width of ResNet18's last feature map for an image of `height` x `width`
/// (five stride-2 stages, each `(n - 1) / 2 + 1`).
pub fn feature_size(height: usize, width: usize) -> (usize, usize) {
    let down = |n: usize| (0..5).fold(n, |n, _| n.saturating_sub(1) / 2 + 1);
    (down(height), down(width))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resnet18_feature_map_shapes() {
        let d = Device::flex();
        let net = ResNetConfig::tiny(NormKind::Group).init(&d);
        let x = Tensor::<4>::zeros([2, 3, 112, 154], &d);
        assert_eq!(net.forward(x.clone()).dims(), [2, 32, 4, 5]);
        assert_eq!(net.pooled(x).dims(), [2, 32]);
        let kp = SpatialSoftmax::new(32, 6, &d).forward(Tensor::zeros([2, 32, 4, 5], &d));
        assert_eq!(kp.dims(), [2, 12]);
        // uniform attention: expected position is the centre
        assert!(kp.abs().max().into_scalar::<f32>() < 1e-6);
    }
}
