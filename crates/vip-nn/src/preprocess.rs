//! Host-side input assembly: 8-bit camera images of any size, proprioception and an
//! instruction (a target box to crop, a whole image, or nothing) become the normalised tensors
//! of [`Observation`] and [`Instruction`]. Trainers, evaluators and the policy server all go
//! through here, so a policy sees the same pixels wherever it runs.

use burn::prelude::*;

use crate::error::{NnError, Result};
use crate::policy::{normalize_rgb, resize_bilinear_rgb, Instruction, Observation, PolicyIo};

/// A borrowed interleaved-RGB image.
#[derive(Debug, Clone, Copy)]
pub struct ImageRef<'a> {
    /// `height * width * 3` bytes, row-major.
    pub rgb: &'a [u8],
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
}

impl<'a> ImageRef<'a> {
    /// Wraps bytes, checking their length.
    pub fn new(rgb: &'a [u8], width: usize, height: usize) -> Result<Self> {
        if width == 0 || height == 0 || rgb.len() != width * height * 3 {
            return Err(NnError::Shape(format!(
                "image of {} bytes is not {width}x{height} RGB",
                rgb.len()
            )));
        }
        Ok(Self { rgb, width, height })
    }
}

/// Default factor by which a target box is enlarged about its centre before cropping.
pub const DEFAULT_CROP_EXPAND: f32 = 1.5;
/// A crop is at least this fraction of the image on each side (tiny or far objects still
/// give the encoder some context).
pub const MIN_CROP_FRACTION: f32 = 0.15;

/// Scales a normalised box `x1, y1, x2, y2` by `factor` about its centre, makes each side at
/// least [`MIN_CROP_FRACTION`], and clamps it into the unit square (shifting rather than
/// shrinking where possible).
pub fn expand_box(bbox: [f32; 4], factor: f32) -> [f32; 4] {
    let mut out = [0f32; 4];
    for axis in 0..2 {
        let (lo, hi) = (bbox[axis].min(bbox[axis + 2]), bbox[axis].max(bbox[axis + 2]));
        let centre = 0.5 * (lo + hi);
        // Not `clamp`: max/min send a NaN factor to the bounds instead of passing it on.
        #[allow(clippy::manual_clamp)]
        let half = (0.5 * (hi - lo) * factor).max(0.5 * MIN_CROP_FRACTION).min(0.5);
        let (mut a, mut b) = (centre - half, centre + half);
        if a < 0.0 {
            b -= a;
            a = 0.0;
        }
        if b > 1.0 {
            a -= b - 1.0;
            b = 1.0;
        }
        out[axis] = a.clamp(0.0, 1.0);
        out[axis + 2] = b.clamp(0.0, 1.0);
    }
    out
}

/// Whether a box from the dataset or a client marks a visible object (`-1` entries or an
/// empty box mean "not visible").
pub fn box_is_visible(bbox: &[f32]) -> bool {
    bbox.len() == 4
        && bbox.iter().all(|v| v.is_finite() && *v >= 0.0)
        && bbox[2] > bbox[0]
        && bbox[3] > bbox[1]
}

/// Which camera to crop the target from: `preferred` when the target is visible there,
/// else the first camera where it is; `None` when no camera sees it. `boxes` holds one
/// normalised box per camera (`-1` entries for "not visible").
pub fn choose_crop(boxes: &[[f32; 4]], preferred: usize) -> Option<(usize, [f32; 4])> {
    if boxes.get(preferred).is_some_and(|b| box_is_visible(b)) {
        return Some((preferred, boxes[preferred]));
    }
    boxes.iter().enumerate().find(|(_, b)| box_is_visible(*b)).map(|(i, b)| (i, *b))
}

/// The pixels of normalised box `bbox` of `image`, resized to `out_width x out_height`.
pub fn crop_resize(
    image: ImageRef,
    bbox: [f32; 4],
    out_width: usize,
    out_height: usize,
) -> Vec<u8> {
    let px = |v: f32, n: usize| ((v * n as f32).clamp(0.0, n as f32)) as usize;
    let x1 = px(bbox[0], image.width).min(image.width - 1);
    let y1 = px(bbox[1], image.height).min(image.height - 1);
    let x2 = ((bbox[2] * image.width as f32).ceil() as usize).clamp(x1 + 1, image.width);
    let y2 = ((bbox[3] * image.height as f32).ceil() as usize).clamp(y1 + 1, image.height);
    let (cw, ch) = (x2 - x1, y2 - y1);
    let mut crop = Vec::with_capacity(cw * ch * 3);
    for y in y1..y2 {
        let row = (y * image.width + x1) * 3;
        crop.extend_from_slice(&image.rgb[row..row + cw * 3]);
    }
    resize_bilinear_rgb(&crop, cw, ch, out_width, out_height)
}

/// What the instruction of one sample is made from.
#[derive(Debug, Clone, Copy)]
pub enum InstructionInput<'a> {
    /// Crop `bbox` (the target's box, normalised) out of `image`, after [`expand_box`] by `expand`.
    Crop {
        /// The camera image the box refers to.
        image: ImageRef<'a>,
        /// Target box, normalised `x1, y1, x2, y2`.
        bbox: [f32; 4],
        /// Enlargement about the centre.
        expand: f32,
    },
    /// Use `image` whole (a future frame, or a crop the client made), with its box in the
    /// source image (`0, 0, 1, 1` for a whole frame).
    Image {
        /// The instruction image (any size; resized).
        image: ImageRef<'a>,
        /// Its box in the source image.
        bbox: [f32; 4],
    },
    /// No instruction: a mid-grey image (zero after normalisation) and a zero box.
    Blank,
    /// A text instruction: its sentence embedding ([`crate::text::SentenceEncoder::embed`]),
    /// with a blank image and a zero box. Every sample of a batch has one, or none has.
    Text(&'a [f32]),
    /// A text instruction as words; [`crate::runner::PolicyRunner`] embeds it into [`Self::Text`]
    /// with the policy's sentence encoder (an [`InputBatch`] cannot: it has none).
    Prompt(&'a str),
}

/// Samples being gathered into one batch of policy inputs (host memory, normalised f32).
#[derive(Debug, Clone)]
pub struct InputBatch {
    io: PolicyIo,
    len: usize,
    images: Vec<f32>,
    proprio: Vec<f32>,
    instruction: Vec<f32>,
    boxes: Vec<f32>,
    flows: Vec<f32>,
    flow_valid: Vec<f32>,
    flow_points: Option<usize>,
    text: Vec<f32>,
    text_dim: Option<usize>,
}

impl InputBatch {
    /// An empty batch for a policy with these shapes.
    pub fn new(io: &PolicyIo) -> Self {
        Self {
            io: io.clone(),
            len: 0,
            images: Vec::new(),
            proprio: Vec::new(),
            instruction: Vec::new(),
            boxes: Vec::new(),
            flows: Vec::new(),
            flow_valid: Vec::new(),
            flow_points: None,
            text: Vec::new(),
            text_dim: None,
        }
    }

    /// Samples pushed so far.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether no sample was pushed.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Adds one sample: its camera images (policy camera order, any size) and its already
    /// normalised proprioception history (`history * proprio_dim`, oldest first), and its
    /// instruction. Returns the box the instruction carries.
    pub fn push(
        &mut self,
        cameras: &[ImageRef],
        proprio: &[f32],
        instruction: InstructionInput,
    ) -> Result<[f32; 4]> {
        let io = &self.io;
        if cameras.len() != io.cameras {
            return Err(NnError::Shape(format!(
                "{} camera images given, the policy takes {}",
                cameras.len(),
                io.cameras
            )));
        }
        if proprio.len() != io.history * io.proprio_dim {
            return Err(NnError::Shape(format!(
                "proprioception has {} values, the policy takes {} ({} steps x {})",
                proprio.len(),
                io.history * io.proprio_dim,
                io.history,
                io.proprio_dim
            )));
        }
        if let InstructionInput::Prompt(p) = instruction {
            return Err(NnError::Shape(format!(
                "the prompt {p:?} must be embedded first (PolicyRunner does it for text policies)"
            )));
        }
        if let InstructionInput::Text(t) = instruction {
            match self.text_dim {
                Some(d) if d != t.len() => {
                    return Err(NnError::Shape(format!(
                        "a {}-value text embedding in a batch of {d}-value ones",
                        t.len()
                    )))
                }
                Some(_) => {}
                None if self.len > 0 => {
                    return Err(NnError::Shape(
                        "a text instruction in a batch of samples without one".into(),
                    ))
                }
                None => self.text_dim = Some(t.len()),
            }
        } else if self.text_dim.is_some() {
            return Err(NnError::Shape("a sample without text in a text-instructed batch".into()));
        }
        for cam in cameras {
            push_image(&mut self.images, *cam, io.image_width, io.image_height);
        }
        self.proprio.extend_from_slice(proprio);
        let (iw, ih) = (io.instruction_width, io.instruction_height);
        let bbox = match instruction {
            InstructionInput::Crop { image, bbox, expand } => {
                let b = expand_box(bbox, expand);
                let crop = crop_resize(image, b, iw, ih);
                self.instruction.extend(normalize_rgb(&crop, ih, iw));
                b
            }
            InstructionInput::Image { image, bbox } => {
                push_image(&mut self.instruction, image, iw, ih);
                bbox
            }
            InstructionInput::Blank => {
                self.instruction.extend(std::iter::repeat_n(0.0, 3 * iw * ih));
                [0.0; 4]
            }
            InstructionInput::Text(t) => {
                self.instruction.extend(std::iter::repeat_n(0.0, 3 * iw * ih));
                self.text.extend_from_slice(t);
                [0.0; 4]
            }
            InstructionInput::Prompt(_) => unreachable!("refused above"),
        };
        self.boxes.extend_from_slice(&bbox);
        self.len += 1;
        Ok(bbox)
    }

    /// Adds the point flows of the last pushed sample: `points * flow_frames * 3` values
    /// (`x, y, visibility`, normalised) and `points` validity flags. Either every sample of a
    /// batch has flows (same point count) or none has.
    pub fn push_flows(&mut self, flows: &[f32], valid: &[f32]) -> Result<()> {
        let n = valid.len();
        if flows.len() != n * self.io.flow_frames * 3 {
            return Err(NnError::Shape(format!(
                "flows have {} values, expected {n} points x {} frames x 3",
                flows.len(),
                self.io.flow_frames
            )));
        }
        match self.flow_points {
            Some(m) if m != n => {
                return Err(NnError::Shape(format!(
                    "flows of {n} points in a batch of {m}-point flows"
                )))
            }
            _ => self.flow_points = Some(n),
        }
        if self.flow_valid.len() / n.max(1) + 1 != self.len {
            return Err(NnError::Shape(
                "push_flows must follow the push of its sample, once".into(),
            ));
        }
        self.flows.extend_from_slice(flows);
        self.flow_valid.extend_from_slice(valid);
        Ok(())
    }

    /// The batch as tensors on `device` (copies the host buffers; see [`InputBatch::into_tensors`]).
    pub fn to_tensors(&self, device: &Device) -> Result<(Observation, Instruction)> {
        self.clone().into_tensors(device)
    }

    /// The batch as tensors on `device`, moving the host buffers into them.
    pub fn into_tensors(self, device: &Device) -> Result<(Observation, Instruction)> {
        let io = &self.io;
        let b = self.len;
        let flows = match self.flow_points {
            Some(n) if self.flow_valid.len() == b * n => Some(n),
            Some(_) => {
                return Err(NnError::Shape(
                    "some samples of the batch have flows and some do not".into(),
                ))
            }
            None => None,
        };
        let observation = Observation {
            images: Tensor::from_data(
                TensorData::new(self.images, [b, io.cameras, 3, io.image_height, io.image_width]),
                device,
            ),
            proprio: Tensor::from_data(
                TensorData::new(self.proprio, [b, io.history, io.proprio_dim]),
                device,
            ),
        };
        let instruction = Instruction {
            image: Tensor::from_data(
                TensorData::new(
                    self.instruction,
                    [b, 3, io.instruction_height, io.instruction_width],
                ),
                device,
            ),
            boxes: Tensor::from_data(TensorData::new(self.boxes, [b, 4]), device),
            flows: flows.map(|n| {
                Tensor::from_data(TensorData::new(self.flows, [b, n, io.flow_frames, 3]), device)
            }),
            flow_valid: flows
                .map(|n| Tensor::from_data(TensorData::new(self.flow_valid, [b, n]), device)),
            text: self
                .text_dim
                .map(|d| Tensor::from_data(TensorData::new(self.text, [b, d]), device)),
        };
        Ok((observation, instruction))
    }
}

fn push_image(out: &mut Vec<f32>, image: ImageRef, width: usize, height: usize) {
    if image.width == width && image.height == height {
        out.extend(normalize_rgb(image.rgb, height, width));
    } else {
        let resized = resize_bilinear_rgb(image.rgb, image.width, image.height, width, height);
        out.extend(normalize_rgb(&resized, height, width));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expanded_boxes_stay_inside_and_keep_their_centre() {
        let b = expand_box([0.4, 0.4, 0.6, 0.5], 1.5);
        assert!((b[0] - 0.35).abs() < 1e-6 && (b[2] - 0.65).abs() < 1e-6);
        assert!((0.5 * (b[1] + b[3]) - 0.45).abs() < 1e-6);
        // At the border the box shifts inside instead of shrinking.
        let e = expand_box([0.9, 0.0, 1.0, 0.1], 2.0);
        assert!(e.iter().all(|v| (0.0..=1.0).contains(v)));
        assert!((e[2] - e[0] - 0.2).abs() < 1e-6 && e[2] == 1.0 && e[1] == 0.0);
        // A tiny box grows to the minimum size.
        let t = expand_box([0.5, 0.5, 0.5, 0.5], 1.5);
        assert!((t[2] - t[0] - MIN_CROP_FRACTION).abs() < 1e-6);
    }

    #[test]
    fn crops_take_the_boxed_pixels() {
        // 4x2 image whose right half is white.
        let mut rgb = vec![0u8; 4 * 2 * 3];
        for y in 0..2 {
            for x in 2..4 {
                rgb[(y * 4 + x) * 3..(y * 4 + x) * 3 + 3].copy_from_slice(&[255, 255, 255]);
            }
        }
        let img = ImageRef::new(&rgb, 4, 2).unwrap();
        assert_eq!(crop_resize(img, [0.5, 0.0, 1.0, 1.0], 3, 3), vec![255u8; 27]);
        assert_eq!(crop_resize(img, [0.0, 0.0, 0.5, 1.0], 2, 2), vec![0u8; 12]);
        assert!(
            box_is_visible(&[0.1, 0.1, 0.2, 0.3]) && !box_is_visible(&[-1.0, -1.0, -1.0, -1.0])
        );
    }

    #[test]
    fn batches_check_shapes_and_build_tensors() {
        let io = PolicyIo::tiny();
        let frame = vec![128u8; 60 * 40 * 3];
        let img = ImageRef::new(&frame, 60, 40).unwrap();
        let mut batch = InputBatch::new(&io);
        let proprio = vec![0.0; io.history * io.proprio_dim];
        assert!(batch.push(&[img], &proprio, InstructionInput::Blank).is_err());
        batch
            .push(
                &[img, img],
                &proprio,
                InstructionInput::Crop { image: img, bbox: [0.2, 0.2, 0.4, 0.4], expand: 1.5 },
            )
            .unwrap();
        batch.push(&[img, img], &proprio, InstructionInput::Blank).unwrap();
        let (obs, ins) = batch.to_tensors(&Device::flex()).unwrap();
        assert_eq!(obs.images.dims(), [2, 2, 3, 28, 42]);
        assert_eq!(ins.image.dims(), [2, 3, 28, 28]);
        assert!(ins.flows.is_none());
        io.check_inputs(&obs, &ins).unwrap();
    }

    #[test]
    fn text_batches_are_all_text_of_one_width() {
        let io = PolicyIo::tiny();
        let frame = vec![128u8; 42 * 28 * 3];
        let img = ImageRef::new(&frame, 42, 28).unwrap();
        let proprio = vec![0.0; io.history * io.proprio_dim];
        let mut batch = InputBatch::new(&io);
        batch.push(&[img, img], &proprio, InstructionInput::Text(&[0.5; 6])).unwrap();
        let err = |b: &mut InputBatch, i| b.push(&[img, img], &proprio, i).unwrap_err().to_string();
        assert!(err(&mut batch, InstructionInput::Text(&[0.5; 5])).contains("5-value"));
        assert!(err(&mut batch, InstructionInput::Blank).contains("without text"));
        assert!(err(&mut batch, InstructionInput::Prompt("red")).contains("embedded first"));
        batch.push(&[img, img], &proprio, InstructionInput::Text(&[0.25; 6])).unwrap();
        let (_, ins) = batch.to_tensors(&Device::flex()).unwrap();
        assert_eq!(ins.text.map(|t| t.dims()), Some([2, 6]));
        let mut vision = InputBatch::new(&io);
        vision.push(&[img, img], &proprio, InstructionInput::Blank).unwrap();
        assert!(err(&mut vision, InstructionInput::Text(&[0.5; 6])).contains("without one"));
    }
}
