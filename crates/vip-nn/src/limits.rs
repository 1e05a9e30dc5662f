//! What a policy config may ask for: every config (a preset TOML, a checkpoint's `vip.config`,
//! a run's `run.json`) is checked against these bounds before anything is built, so a zero,
//! a NaN or a hostile size is a one-line error naming the field, never a panic or an
//! allocation of the size it claims.

use std::ops::RangeInclusive;

use crate::error::{NnError, Result};

/// Largest width of any layer (token width, FFN, hidden, channels, action or proprio width).
pub const MAX_WIDTH: usize = 1 << 16;
/// Most layers (or blocks, or resolutions) of any stack.
pub const MAX_LAYERS: usize = 256;
/// Largest side of an image in pixels (camera, instruction, ViT pre-training size).
pub const MAX_IMAGE_SIDE: usize = 4096;
/// Most cameras a policy sees.
pub const MAX_CAMERAS: usize = 16;
/// Longest sequence along time (action chunk, proprio history, flow frames).
pub const MAX_SEQUENCE: usize = 4096;
/// Most sub-task stages of a stage head.
pub const MAX_STAGES: usize = 1024;
/// Most diffusion steps.
pub const MAX_DIFFUSION_STEPS: usize = 100_000;
/// Most parameters a policy may have (8 GiB of f32).
pub const MAX_PARAMETERS: u64 = 1 << 31;

/// `field = value` must lie in `range`.
pub(crate) fn count(field: &str, value: usize, range: RangeInclusive<usize>) -> Result<()> {
    if range.contains(&value) {
        Ok(())
    } else {
        Err(NnError::Config(format!(
            "{field} = {value}: must be in {}..={}",
            range.start(),
            range.end()
        )))
    }
}

/// `field = value` must be a finite number within `[min, max]` (`[min, max)` with `open_max`).
pub(crate) fn real(field: &str, value: f64, min: f64, max: f64, open_max: bool) -> Result<()> {
    let ok = value.is_finite() && value >= min && if open_max { value < max } else { value <= max };
    if ok {
        Ok(())
    } else {
        let close = if open_max { ")" } else { "]" };
        Err(NnError::Config(format!(
            "{field} = {value:?}: must be a finite number in [{min}, {max}{close}"
        )))
    }
}

/// `field = value` must be finite and at least `min`.
pub(crate) fn at_least(field: &str, value: f64, min: f64) -> Result<()> {
    if value.is_finite() && value >= min {
        Ok(())
    } else {
        Err(NnError::Config(format!("{field} = {value:?}: must be a finite number >= {min}")))
    }
}

/// `heads` attention heads over `width` channels: at least one, dividing the width.
pub(crate) fn heads(field: &str, heads: usize, width_field: &str, width: usize) -> Result<()> {
    if heads == 0 || width % heads != 0 {
        return Err(NnError::Config(format!(
            "{field} = {heads}: must be at least 1 and divide {width_field} = {width}"
        )));
    }
    Ok(())
}

/// A model of these tensors must have at most [`MAX_PARAMETERS`] parameters.
pub(crate) fn check_parameters(
    shapes: &std::collections::BTreeMap<String, Vec<usize>>,
) -> Result<()> {
    let total = shapes.values().try_fold(0u64, |acc, s| {
        let n = s.iter().try_fold(1u64, |a, &d| a.checked_mul(d as u64))?;
        acc.checked_add(n)
    });
    match total {
        Some(n) if n <= MAX_PARAMETERS => Ok(()),
        _ => Err(NnError::Config(format!(
            "the model would have {} parameters; at most {MAX_PARAMETERS} are allowed",
            total.map_or("more than 2^64".to_string(), |n| n.to_string())
        ))),
    }
}

/// A TOML parse error on one line: where, then what (toml's own text spans several lines).
pub fn toml_error(e: &toml::de::Error) -> String {
    let text = e.to_string();
    let first = text.lines().next().unwrap_or_default();
    format!("{first}: {}", e.message().trim().replace('\n', " "))
}
