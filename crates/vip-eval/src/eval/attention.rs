//! Attention maps (the paper's Fig. 1): where a VIRT's action queries look in each camera at
//! the first step of a seeded episode, drawn over the camera images.

use vip_data::media::RgbImage;
use vip_nn::checkpoint::InstructionMode;
use vip_nn::runner::{OwnedInstruction, PolicyRunner};
use vip_nn::text::stage_text;

use super::config::EvalConfig;
use super::plumbing::plumbing;
use super::workers::simulator;
use crate::error::{EvalError, Result};

/// One policy's attention at the first step of episode `cfg.seed`.
#[derive(Debug, Clone)]
pub struct AttentionMap {
    /// The policy cameras side by side, each over its heat map (brighter = more attention,
    /// scaled to the largest share over all cameras): `cameras * width` x `2 * height`, the
    /// plain frames above, the overlays below.
    pub image: RgbImage,
    /// What the policy was told: `crop`, or `text: "<the words>"`.
    pub instruction: String,
    /// Share of the queries' attention that lands on camera tokens (the rest goes to the
    /// instruction, flow and proprioception tokens).
    pub camera_share: f32,
}

/// The attention of `runner`'s VIRT at the first step of the episode of seed `cfg.seed` of
/// `cfg.task`, with the instruction it was trained with (crop or text).
pub fn attention_map(runner: &PolicyRunner, cfg: &EvalConfig) -> Result<AttentionMap> {
    let p = plumbing(runner, cfg)?;
    let (mut env, mut rig) = simulator(cfg, p.size)?;
    let layout = env.reset(cfg.seed);
    let mut frames = Vec::with_capacity(p.cameras.len());
    for &c in &p.cameras {
        frames.push(rig.render_camera(&mut env, c)?);
    }
    let target = layout.instruction.object_at_stage(0);
    let (instruction, told) = match p.instruction {
        InstructionMode::Crop => (p.crop_instruction(&env, &frames, target), "crop".to_string()),
        InstructionMode::Text => {
            let words = stage_text(&layout.instruction.text(), 0).to_string();
            (OwnedInstruction::Prompt(words.clone()), format!("text: \"{words}\""))
        }
        other => {
            return Err(EvalError::Usage(format!(
            "attention maps are drawn for crop- or text-instructed policies; this one is `{other}`"
        )))
        }
    };
    let state = p.state_vector(&env);
    let request = p.request(&frames, &vec![state; p.history], instruction);
    let (values, [cameras, gh, gw]) = runner.camera_attention(&request.input())?;
    let (width, height) = p.size;
    let peak = values.iter().copied().fold(f32::MIN_POSITIVE, f32::max);
    let mut image = RgbImage::new(width * cameras, 2 * height);
    for (k, frame) in frames.iter().enumerate() {
        let heat = &values[k * gh * gw..(k + 1) * gh * gw];
        image.blit(&frame.rgb, width, height, k * width, 0);
        let overlay = overlay(&frame.rgb, width, height, heat, gh, gw, peak);
        image.blit(&overlay, width, height, k * width, height);
    }
    Ok(AttentionMap { image, instruction: told, camera_share: values.iter().sum() })
}

/// `rgb` darkened and tinted by a heat map of `gh` x `gw` cells (nearest cell per pixel):
/// black-red-yellow-white as the cell's value goes from 0 to `peak`.
fn overlay(
    rgb: &[u8],
    width: usize,
    height: usize,
    heat: &[f32],
    gh: usize,
    gw: usize,
    peak: f32,
) -> Vec<u8> {
    let mut out = Vec::with_capacity(rgb.len());
    for y in 0..height {
        for x in 0..width {
            let cell = (y * gh / height).min(gh - 1) * gw + (x * gw / width).min(gw - 1);
            let v = (heat[cell] / peak).clamp(0.0, 1.0);
            let hot =
                [(3.0 * v).min(1.0), (3.0 * v - 1.0).clamp(0.0, 1.0), (3.0 * v - 2.0).max(0.0)];
            let i = (y * width + x) * 3;
            for c in 0..3 {
                let base = rgb[i + c] as f32 / 255.0;
                out.push((255.0 * (0.35 * base + 0.65 * hot[c])).round() as u8);
            }
        }
    }
    out
}
