//! The world model of the paper's Table 2 "Future" row: from one camera's current frame and
//! the robot state, the frame K steps ahead. No action goes in: the action is what the policy
//! is to choose from the prediction (the paper, "Vision Instruction after Pre-train").
//!
//! The paper uses a one-step diffusion image translator (Parmar et al. 2024). This is a smaller
//! conditional U-Net that trains in minutes on two cores: three resolutions (1, 1/2, 1/4) of two
//! 3x3 convolutions with GroupNorm and SiLU each, the state entering at the bottleneck as a
//! FiLM scale and shift, nearest-neighbour upsampling with skip connections, and a
//! zero-initialised output convolution whose result is added to the input frame. An untrained
//! model so predicts "the future equals the present", and training learns only the change.
//!
//! A world model file is one safetensors file: the weights under PyTorch-style names and
//! [`WorldModelInfo`] (config, camera, horizon, state normalisation) as JSON metadata.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Initializer, Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::silu;
use serde::{Deserialize, Serialize};

use crate::error::NnError;
use crate::import::{apply_tensors, module_tensors, read_weight_file, write_safetensors};
use crate::preprocess::ImageRef;

/// File name of a world model inside its run folder.
pub const WORLD_MODEL_FILE: &str = "world_model.safetensors";

const INFO_KEY: &str = "vip.world_model";

/// Shapes of the U-Net.
#[derive(Config, Debug, PartialEq)]
pub struct WorldModelConfig {
    /// Image width the model works at (a multiple of 4; frames are resized to it).
    pub width: usize,
    /// Image height (a multiple of 4).
    pub height: usize,
    /// Values of the robot-state vector.
    pub state_dim: usize,
    /// Channels at full, half and quarter resolution (multiples of 8: GroupNorm puts 8 channels
    /// in a group).
    #[config(default = "[16, 32, 64]")]
    pub widths: [usize; 3],
}

impl WorldModelConfig {
    /// Checks every size.
    pub fn validate(&self) -> crate::Result<()> {
        let side = 4..=crate::limits::MAX_IMAGE_SIDE;
        crate::limits::count("world_model.width", self.width, side.clone())?;
        crate::limits::count("world_model.height", self.height, side)?;
        if self.width % 4 != 0 || self.height % 4 != 0 {
            return Err(NnError::Config(format!(
                "world model size {}x{}: both sides must be multiples of 4 (two halvings)",
                self.width, self.height
            )));
        }
        crate::limits::count("world_model.state_dim", self.state_dim, 1..=4096)?;
        for (i, &w) in self.widths.iter().enumerate() {
            crate::limits::count(&format!("world_model.widths[{i}]"), w, 8..=4096)?;
            if w % 8 != 0 {
                return Err(NnError::Config(format!(
                    "world_model.widths[{i}] = {w}: must be a multiple of 8"
                )));
            }
        }
        Ok(())
    }

    /// Builds the model (the output convolution starts at zero: prediction = input).
    pub fn init(&self, device: &Device) -> WorldModel {
        let [c1, c2, c3] = self.widths;
        WorldModel {
            enc1: ConvBlock::new(3, c1, 1, device),
            enc2: ConvBlock::new(c1, c2, 2, device),
            enc3: ConvBlock::new(c2, c3, 2, device),
            film: LinearConfig::new(self.state_dim, 2 * c3)
                .with_initializer(Initializer::Zeros)
                .init(device),
            dec2: ConvBlock::new(c3 + c2, c2, 1, device),
            dec1: ConvBlock::new(c2 + c1, c1, 1, device),
            out: Conv2dConfig::new([c1, 3], [1, 1])
                .with_initializer(Initializer::Zeros)
                .init(device),
        }
    }
}

/// Two 3x3 convolutions (the first with `stride`), each followed by GroupNorm and SiLU.
#[derive(Module, Debug)]
pub struct ConvBlock {
    /// First convolution.
    pub conv1: Conv2d,
    /// Its norm.
    pub norm1: GroupNorm,
    /// Second convolution.
    pub conv2: Conv2d,
    /// Its norm.
    pub norm2: GroupNorm,
}

impl ConvBlock {
    fn new(cin: usize, cout: usize, stride: usize, device: &Device) -> Self {
        let conv = |cin: usize, stride: usize| {
            Conv2dConfig::new([cin, cout], [3, 3])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device)
        };
        let norm = || GroupNormConfig::new(cout / 8, cout).init(device);
        Self { conv1: conv(cin, stride), norm1: norm(), conv2: conv(cout, 1), norm2: norm() }
    }

    /// # Shapes
    /// - `x`: `[batch, in, h, w]` → `[batch, out, h / stride, w / stride]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = silu(self.norm1.forward(self.conv1.forward(x)));
        silu(self.norm2.forward(self.conv2.forward(x)))
    }
}

/// See [`WorldModelConfig`].
#[derive(Module, Debug)]
pub struct WorldModel {
    /// Full resolution.
    pub enc1: ConvBlock,
    /// Half resolution.
    pub enc2: ConvBlock,
    /// Quarter resolution (the bottleneck).
    pub enc3: ConvBlock,
    /// State → FiLM scale and shift of the bottleneck.
    pub film: Linear,
    /// Half resolution, after the skip connection.
    pub dec2: ConvBlock,
    /// Full resolution, after the skip connection.
    pub dec1: ConvBlock,
    /// 1x1 convolution to the RGB change.
    pub out: Conv2d,
}

impl WorldModel {
    /// The predicted future frame, unclamped (training compares it with the truth as is).
    ///
    /// # Shapes
    /// - `image`: `[batch, 3, height, width]`, RGB in `[0, 1]`;
    /// - `state`: `[batch, state_dim]`, normalised;
    /// - returns `[batch, 3, height, width]`.
    pub fn forward(&self, image: Tensor<4>, state: Tensor<2>) -> Tensor<4> {
        let s1 = self.enc1.forward(image.clone() * 2.0 - 1.0);
        let s2 = self.enc2.forward(s1.clone());
        let mid = self.enc3.forward(s2.clone());
        let [b, c, h, w] = mid.dims();
        let film = self.film.forward(state);
        let scale = film.clone().slice([0..b, 0..c]).reshape([b, c, 1, 1]).expand([b, c, h, w]);
        let shift = film.slice([0..b, c..2 * c]).reshape([b, c, 1, 1]).expand([b, c, h, w]);
        let mid = mid.clone() + mid * scale + shift;
        let x = self.dec2.forward(Tensor::cat(vec![upsample2(mid), s2], 1));
        let x = self.dec1.forward(Tensor::cat(vec![upsample2(x), s1], 1));
        image + self.out.forward(x)
    }

    /// Mean squared error of the prediction against `future` (same shapes as `image`).
    pub fn loss(&self, image: Tensor<4>, state: Tensor<2>, future: Tensor<4>) -> Tensor<1> {
        (self.forward(image, state) - future).square().mean()
    }
}

/// Nearest-neighbour upsampling by 2: `[b, c, h, w]` → `[b, c, 2h, 2w]`.
fn upsample2(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    x.reshape([b, c, h, 1, w, 1]).expand([b, c, h, 2, w, 2]).reshape([b, c, 2 * h, 2 * w])
}

/// What a world model file says about its model besides the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldModelInfo {
    /// Shapes.
    pub config: WorldModelConfig,
    /// Camera feature it sees and predicts (e.g. `observation.images.front`).
    pub camera: String,
    /// State feature it is conditioned on (e.g. `observation.state`).
    pub state_key: String,
    /// Steps between the input frame and the predicted one (K).
    pub horizon: usize,
    /// Per-value mean of the state (normalisation).
    pub state_mean: Vec<f32>,
    /// Per-value standard deviation of the state.
    pub state_std: Vec<f32>,
}

impl WorldModelInfo {
    /// Checks the config and that the statistics fit it.
    pub fn validate(&self) -> crate::Result<()> {
        self.config.validate()?;
        let d = self.config.state_dim;
        if self.state_mean.len() != d || self.state_std.len() != d {
            return Err(NnError::Config(format!(
                "world model statistics have {} / {} values for a {d}-value state",
                self.state_mean.len(),
                self.state_std.len()
            )));
        }
        if self.state_mean.iter().chain(&self.state_std).any(|v| !v.is_finite())
            || self.state_std.iter().any(|&s| s <= 0.0)
        {
            return Err(NnError::Config(
                "world model statistics must be finite with positive deviations".into(),
            ));
        }
        Ok(())
    }
}

/// A world model with its description, ready to predict from raw frames.
#[derive(Debug)]
pub struct WorldModelRunner {
    /// The model.
    pub model: WorldModel,
    /// Its description.
    pub info: WorldModelInfo,
    device: Device,
}

/// The world model file of `path`: `path` itself, or [`WORLD_MODEL_FILE`] in a run folder.
pub fn world_model_file(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join(WORLD_MODEL_FILE)
    } else {
        path.to_path_buf()
    }
}

/// Saves `model` and `info` to `path` (written beside and renamed into place).
pub fn save(path: &Path, model: &WorldModel, info: &WorldModelInfo) -> crate::Result<()> {
    let tensors = module_tensors(model)?;
    let json = serde_json::to_string(info).map_err(|e| NnError::Config(e.to_string()))?;
    write_safetensors(path, &tensors, HashMap::from([(INFO_KEY.to_string(), json)]))
}

impl WorldModelRunner {
    /// Loads a world model file (or a run folder holding [`WORLD_MODEL_FILE`]) onto `device`.
    pub fn load(path: &Path, device: &Device) -> crate::Result<Self> {
        let path = world_model_file(path);
        let bytes = read_weight_file(&path)?;
        let in_file = |msg: String| NnError::Format(format!("{}: {msg}", path.display()));
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| in_file(format!("not a safetensors file: {e}")))?;
        let json = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(INFO_KEY))
            .ok_or_else(|| in_file("not a world model (no `vip.world_model` metadata; `vip worldmodel train` writes one)".into()))?;
        let info: WorldModelInfo = serde_json::from_str(json)
            .map_err(|e| in_file(format!("world model metadata: {e}")))?;
        info.validate().map_err(|e| in_file(e.to_string()))?;
        let tensors =
            crate::import::read_safetensors_bytes(&bytes).map_err(|e| in_file(e.to_string()))?;
        let model = apply_tensors(info.config.init(device), &tensors, "vip world model", true)
            .map_err(|e| in_file(e.to_string()))?;
        Ok(Self { model, info, device: device.clone() })
    }

    /// Wraps a model held in memory.
    pub fn new(model: WorldModel, info: WorldModelInfo, device: &Device) -> Self {
        Self { model, info, device: device.clone() }
    }

    /// The predicted future frames (RGB at the model's size) of `frames` (any size: resized)
    /// in the raw robot `states`, one per frame.
    pub fn predict(&self, frames: &[ImageRef], states: &[&[f32]]) -> crate::Result<Vec<Vec<u8>>> {
        if frames.len() != states.len() {
            return Err(NnError::Shape(format!(
                "{} frames with {} states",
                frames.len(),
                states.len()
            )));
        }
        let (image, state) = inputs(&self.info, frames, states, &self.device)?;
        let (w, h) = (self.info.config.width, self.info.config.height);
        let out = self.model.forward(image, state).clamp(0.0, 1.0);
        let values = out
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| NnError::Format(format!("reading a prediction: {e:?}")))?;
        Ok(values.chunks(3 * h * w).map(|chw| chw_to_rgb(chw, w, h)).collect())
    }
}

/// `frames` resized to the model's size as `[batch, 3, h, w]` in `[0, 1]`, and the raw
/// `states` normalised with the model's statistics as `[batch, state_dim]`.
pub fn inputs(
    info: &WorldModelInfo,
    frames: &[ImageRef],
    states: &[&[f32]],
    device: &Device,
) -> crate::Result<(Tensor<4>, Tensor<2>)> {
    Ok((images(info, frames, device), normalized_states(info, states, device)?))
}

/// `frames` resized to the model's size as `[batch, 3, h, w]` in `[0, 1]` (inputs or targets).
pub fn images(info: &WorldModelInfo, frames: &[ImageRef], device: &Device) -> Tensor<4> {
    let (w, h) = (info.config.width, info.config.height);
    let mut pixels = Vec::with_capacity(frames.len() * 3 * h * w);
    for f in frames {
        pixels.extend(rgb_to_chw(f, w, h));
    }
    Tensor::from_data(TensorData::new(pixels, [frames.len(), 3, h, w]), device)
}

/// The raw `states` normalised with the model's statistics as `[batch, state_dim]`.
fn normalized_states(
    info: &WorldModelInfo,
    states: &[&[f32]],
    device: &Device,
) -> crate::Result<Tensor<2>> {
    let d = info.config.state_dim;
    let mut state = Vec::with_capacity(states.len() * d);
    for s in states {
        if s.len() != d {
            return Err(NnError::Shape(format!(
                "a {}-value state for a world model of {d}-value states",
                s.len()
            )));
        }
        state.extend(
            s.iter().enumerate().map(|(i, v)| (v - info.state_mean[i]) / info.state_std[i]),
        );
    }
    Ok(Tensor::from_data(TensorData::new(state, [states.len(), d]), device))
}

/// An RGB image resized to `w` x `h` as channel-first values in `[0, 1]`.
pub fn rgb_to_chw(image: &ImageRef, w: usize, h: usize) -> Vec<f32> {
    let resized;
    let rgb = if image.width == w && image.height == h {
        image.rgb
    } else {
        resized = crate::policy::resize_bilinear_rgb(image.rgb, image.width, image.height, w, h);
        &resized
    };
    let mut out = vec![0f32; 3 * h * w];
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * h * w + i] = px[c] as f32 / 255.0;
        }
    }
    out
}

/// Channel-first values in `[0, 1]` back to interleaved RGB bytes.
pub fn chw_to_rgb(chw: &[f32], w: usize, h: usize) -> Vec<u8> {
    let n = h * w;
    let mut out = vec![0u8; 3 * n];
    for i in 0..n {
        for c in 0..3 {
            out[3 * i + c] = (chw[c * n + i].clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info() -> WorldModelInfo {
        WorldModelInfo {
            config: WorldModelConfig::new(16, 12, 3).with_widths([8, 8, 16]),
            camera: "observation.images.front".into(),
            state_key: "observation.state".into(),
            horizon: 5,
            state_mean: vec![0.0, 1.0, 2.0],
            state_std: vec![1.0, 0.5, 2.0],
        }
    }

    #[test]
    fn an_untrained_model_predicts_the_present() {
        let device = Device::flex();
        let runner = WorldModelRunner::new(info().config.init(&device), info(), &device);
        let rgb: Vec<u8> = (0..16 * 12 * 3).map(|i| (i * 7 % 256) as u8).collect();
        let frame = ImageRef { rgb: &rgb, width: 16, height: 12 };
        let pred = runner.predict(&[frame, frame], &[&[0.1, 0.2, 0.3], &[5.0, -1.0, 0.0]]).unwrap();
        assert_eq!(pred, vec![rgb.clone(), rgb.clone()]);
        let e = runner.predict(&[frame], &[&[0.1]]).unwrap_err().to_string();
        assert!(e.contains("1-value state"), "{e}");
    }

    #[test]
    fn a_saved_model_loads_with_the_same_weights_and_info() {
        let device = Device::flex();
        device.seed(3);
        let model = info().config.init(&device);
        let dir = tempfile::tempdir().unwrap();
        save(&dir.path().join(WORLD_MODEL_FILE), &model, &info()).unwrap();
        let back = WorldModelRunner::load(dir.path(), &device).unwrap();
        assert_eq!(back.info, info());
        assert_eq!(module_tensors(&back.model).unwrap(), module_tensors(&model).unwrap());
        let mut bad = info();
        bad.state_std[1] = 0.0;
        save(&dir.path().join("bad.safetensors"), &model, &bad).unwrap();
        let e = WorldModelRunner::load(&dir.path().join("bad.safetensors"), &device).unwrap_err();
        assert!(e.to_string().contains("positive deviations"), "{e}");
    }
}
