//! The host batch of one step: current frames, instruction (future frame and masked flows,
//! target crop or none), proprioception, normalised action chunk and stage of each sample.

use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vip_data::window::WindowSampler;
use vip_nn::checkpoint::InstructionMode;
use vip_nn::policy::Batch;
use vip_nn::preprocess::{choose_crop, ImageRef, InputBatch, InstructionInput};

use super::{HostBatch, SourceDataset, TrainData};
use crate::config::Stage;
use crate::error::{Result, TrainError};

impl TrainData {
    /// Assembles the batch of step `step` from the given sample indices.
    pub fn assemble(&self, step: usize, samples: &[usize]) -> Result<HostBatch> {
        let io = &self.io;
        let cfg = &self.config;
        let mut inputs = InputBatch::new(io);
        let mut actions = Vec::with_capacity(samples.len() * io.chunk * io.action_dim);
        let mut action_valid = Vec::with_capacity(samples.len() * io.chunk);
        let mut stage = (self.stages > 0).then(Vec::new);
        let mut flows_kept = (0, 0);
        let drop = self.config.flow_mask_at(step);
        // One sampler per dataset for the whole batch (features and normalisers looked up once).
        let samplers = self
            .sets
            .iter()
            .map(|s| WindowSampler::new(&s.ds, self.window.clone()))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        for (k, &item) in samples.iter().enumerate() {
            let (set, row) = self.items[item];
            let src = &self.sets[set];
            let w = samplers[set].window(row);
            let mut rng = ChaCha8Rng::seed_from_u64(
                self.config.seed
                    ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    ^ (k as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9),
            );
            let frame = |cam: usize, r: usize| ImageRef {
                rgb: src.frames.frame(cam, r),
                width: src.frames.width,
                height: src.frames.height,
            };
            let cameras: Vec<ImageRef> = (0..io.cameras).map(|c| frame(c, row)).collect();
            let mut proprio = w.proprio.clone();
            let ee: Option<[f32; 3]> = self.spec.relative_position_offset.map(|off| {
                let last = &w.proprio[(io.history - 1) * io.proprio_dim..];
                [last[off], last[off + 1], last[off + 2]]
            });
            self.stats.normalize_proprio(&mut proprio)?;
            if cfg.proprio_noise > 0.0 {
                let normal =
                    rand_distr::Normal::new(0.0f32, cfg.proprio_noise).expect("positive std");
                for v in proprio.iter_mut() {
                    *v += rand_distr::Distribution::sample(&normal, &mut rng);
                }
            }
            match self.spec.instruction {
                InstructionMode::Future => {
                    // Pre-training shows a random camera's future (with its flows); fine-tuning
                    // the crop camera's, the one evaluation and world models show.
                    let cam = match cfg.stage {
                        Stage::Pretrain => self.instruction_camera(src, row, &mut rng),
                        Stage::Finetune => self.spec.crop_camera,
                    };
                    inputs.push(
                        &cameras,
                        &proprio,
                        InstructionInput::Image {
                            image: frame(cam, w.future_row),
                            bbox: [0.0, 0.0, 1.0, 1.0],
                        },
                    )?;
                    if let Some(f) = &src.flows {
                        let budget = f.meta.config.budget;
                        let clip = src.flow_camera[cam].and_then(|c| f.clips.get(&(row, c)));
                        let (points, mut valid) = match clip {
                            Some(c) if c.usable => (
                                c.points.clone(),
                                c.valid.iter().map(|&v| v as u8 as f32).collect::<Vec<_>>(),
                            ),
                            _ => (vec![0.0; budget * io.flow_frames * 3], vec![0.0; budget]),
                        };
                        let (kept, live) = drop_flows(&mut valid, drop, &mut rng);
                        flows_kept.0 += kept;
                        flows_kept.1 += live;
                        inputs.push_flows(&points, &valid)?;
                    }
                }
                InstructionMode::Crop => {
                    let boxes = self.boxes(src, row)?;
                    match choose_crop(&boxes, self.spec.crop_camera) {
                        Some((cam, bbox)) => inputs.push(
                            &cameras,
                            &proprio,
                            InstructionInput::Crop {
                                image: cameras[cam],
                                bbox,
                                expand: self.spec.crop_expand,
                            },
                        )?,
                        None => inputs.push(
                            &cameras,
                            &proprio,
                            InstructionInput::Image {
                                image: cameras[self.spec.crop_camera],
                                bbox: [0.0, 0.0, 1.0, 1.0],
                            },
                        )?,
                    };
                }
                InstructionMode::None => {
                    inputs.push(&cameras, &proprio, InstructionInput::Blank)?;
                }
                InstructionMode::Text => {
                    let enc = self.text.as_ref().expect("TrainData::open opens it for text");
                    let embedding = enc.embed(&[self.sentence(set, row)?])?.remove(0);
                    inputs.push(&cameras, &proprio, InstructionInput::Text(&embedding))?;
                }
            }
            for (t, pad) in w.action_pad.iter().enumerate() {
                let mut a = w.actions[t * io.action_dim..(t + 1) * io.action_dim].to_vec();
                if let Some(ee) = ee {
                    for d in 0..3 {
                        a[d] -= ee[d];
                    }
                }
                normalize(&mut a, &self.stats.action_mean, &self.stats.action_std);
                actions.extend(a);
                action_valid.push(if *pad { 0.0 } else { 1.0 });
            }
            if let Some(stages) = stage.as_mut() {
                stages.push(self.stage_of(set, row).clamp(0, self.stages as i64 - 1));
            }
        }
        Ok(HostBatch { inputs, actions, action_valid, stage, flows_kept })
    }

    /// Camera whose future frame (and flows) instruct a pre-training sample: a random one of
    /// the policy cameras with a usable clip at `row` (any camera without flows).
    fn instruction_camera(&self, src: &SourceDataset, row: usize, rng: &mut ChaCha8Rng) -> usize {
        let n = self.io.cameras;
        let usable: Vec<usize> = match &src.flows {
            Some(f) => (0..n)
                .filter(|&c| {
                    src.flow_camera[c]
                        .and_then(|fc| f.clips.get(&(row, fc)))
                        .is_some_and(|clip| clip.usable)
                })
                .collect(),
            None => (0..n).collect(),
        };
        if usable.is_empty() {
            rng.gen_range(0..n)
        } else {
            usable[rng.gen_range(0..usable.len())]
        }
    }

    /// Target boxes of the policy cameras at `row`.
    fn boxes(&self, src: &SourceDataset, row: usize) -> Result<Vec<[f32; 4]>> {
        if let Some(table) = &src.box_table {
            return Ok(table.row(row).to_vec());
        }
        let key = &self.config.box_key;
        let (values, dim) = src.ds.vector(key).ok_or_else(|| {
            TrainError::Usage(format!(
                "{}: no `{key}` feature with target boxes for the crop instruction (use --instruction future|none, or a dataset from `vip collect`)",
                src.ds.root.display()
            ))
        })?;
        let row_boxes = &values[row * dim..(row + 1) * dim];
        Ok(src
            .box_camera
            .iter()
            .map(|&c| {
                if (c + 1) * 4 <= dim {
                    [
                        row_boxes[4 * c],
                        row_boxes[4 * c + 1],
                        row_boxes[4 * c + 2],
                        row_boxes[4 * c + 3],
                    ]
                } else {
                    [-1.0; 4]
                }
            })
            .collect())
    }
}

impl HostBatch {
    /// The batch as tensors on `device` (host buffers move into the tensors, no copy).
    pub fn into_batch(self, device: &Device) -> Result<Batch> {
        let b = self.inputs.len();
        let (observation, instruction) = self.inputs.into_tensors(device)?;
        let chunk = self.action_valid.len() / b.max(1);
        let action_dim = self.actions.len() / (b * chunk).max(1);
        Ok(Batch {
            observation,
            instruction,
            actions: Tensor::from_data(
                TensorData::new(self.actions, [b, chunk, action_dim]),
                device,
            ),
            action_valid: Tensor::from_data(TensorData::new(self.action_valid, [b, chunk]), device),
            stage: self.stage.map(|s| Tensor::from_data(TensorData::new(s, [b]), device)),
        })
    }
}

/// Masks a fraction `ratio` of one sample's live flows (validity > 0.5) by setting their
/// validity to 0 (the pre-training schedule, [`TrainConfig::flow_mask_at`]); padding stays 0.
/// Returns (flows kept, flows live before masking).
fn drop_flows(valid: &mut [f32], ratio: f64, rng: &mut impl Rng) -> (usize, usize) {
    let live: Vec<usize> = (0..valid.len()).filter(|&i| valid[i] > 0.5).collect();
    let n_drop = (((live.len() as f64) * ratio).round() as usize).min(live.len());
    for i in rand::seq::index::sample(rng, live.len(), n_drop) {
        valid[live[i]] = 0.0;
    }
    (live.len() - n_drop, live.len())
}

fn normalize(v: &mut [f32], mean: &[f32], std: &[f32]) {
    for (i, x) in v.iter_mut().enumerate() {
        *x = (*x - mean[i]) / std[i];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drop_flows_keeps_padding_and_drops_the_ratio() {
        let mut valid = [1.0f32, 1.0, 1.0, 1.0, 0.0, 0.0];
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert_eq!(drop_flows(&mut valid, 0.5, &mut rng), (2, 4));
        assert_eq!(valid.iter().sum::<f32>(), 2.0);
        assert_eq!(&valid[4..], &[0.0, 0.0]);
        assert_eq!(drop_flows(&mut valid, 1.0, &mut rng), (0, 2));
        assert_eq!(valid.iter().sum::<f32>(), 0.0);
    }
}
