//! Reading and writing weights: checkpoint files, format detection and key renaming, all in
//! one place.
//!
//! Every module of this crate names its parameters like the PyTorch reference
//! (`blocks.0.attn.qkv.weight`), so a file in that layout loads with no renaming; Linear
//! weights are stored `[out, in]` as PyTorch does and LayerNorm as `weight`/`bias` (burn's
//! own `[in, out]` / `gamma`/`beta` are translated by burn-store's PyTorch adapters).
//!
//! DINOv2 checkpoints come in three layouts, detected from their key names:
//! - **torch-hub** (`facebookresearch/dinov2`): `cls_token`, `pos_embed`, `patch_embed.proj`,
//!   `blocks.N.{norm1,attn.qkv,attn.proj,ls1.gamma,norm2,mlp.fc1,mlp.fc2,ls2.gamma}`, `norm`;
//!   saved with block chunks the blocks are `blocks.C.N.*`.
//! - **timm**: the same names (un-chunked).
//! - **Hugging Face `Dinov2Model`**: `embeddings.*`, `encoder.layer.N.attention.attention.
//!   {query,key,value}` (transformers 5: `attention.{q,k,v}_proj`), `layer_scale1.lambda1`,
//!   `layernorm`, optionally under `dinov2.`; q/k/v are concatenated into `qkv`.

use std::fmt;
use std::path::Path;
use std::str::FromStr;

use burn::prelude::*;

use crate::error::{NnError, Result};
use crate::vit::{Vit, VitConfig};

mod files;
mod module;
pub use files::*;
pub use module::*;

/// Layout of a DINOv2 checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum VitFormat {
    /// Official torch-hub names (block chunks allowed).
    #[value(name = "torchhub", alias = "hub")]
    TorchHub,
    /// timm names (same as torch-hub).
    Timm,
    /// Hugging Face `Dinov2Model` names.
    #[value(name = "hf", alias = "huggingface")]
    HuggingFace,
}

impl fmt::Display for VitFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            VitFormat::TorchHub => "torchhub",
            VitFormat::Timm => "timm",
            VitFormat::HuggingFace => "hf",
        })
    }
}

impl FromStr for VitFormat {
    type Err = NnError;
    fn from_str(s: &str) -> Result<Self> {
        <Self as clap::ValueEnum>::from_str(s, false).map_err(|_| {
            NnError::Config(format!("unknown weight format `{s}` (torchhub, timm, hf)"))
        })
    }
}

/// Strips a prefix shared by every key (`dinov2.`, `module.`, `backbone.`, `model.`).
fn strip_common_prefix(map: TensorMap) -> TensorMap {
    for prefix in ["dinov2.", "module.", "backbone.", "model."] {
        if !map.is_empty() && map.keys().all(|k| k.starts_with(prefix)) {
            let stripped =
                map.into_iter().map(|(k, v)| (k[prefix.len()..].to_string(), v)).collect();
            return strip_common_prefix(stripped);
        }
    }
    map
}

/// Tells the layout of a DINOv2 checkpoint from its key names.
pub fn detect_vit_format(map: &TensorMap) -> Result<VitFormat> {
    let has = |needle: &str| map.keys().any(|k| k.contains(needle));
    if has("embeddings.patch_embeddings") || has("encoder.layer.") {
        Ok(VitFormat::HuggingFace)
    } else if has("patch_embed.proj.") {
        // timm and torch-hub share names; chunked blocks only come from the hub code.
        Ok(if map.keys().any(|k| is_chunked_block_key(k)) || has("mask_token") {
            VitFormat::TorchHub
        } else {
            VitFormat::Timm
        })
    } else {
        let sample: Vec<&String> = map.keys().take(5).collect();
        Err(NnError::Format(format!(
            "not a DINOv2 checkpoint I know (no `patch_embed.proj` or `embeddings.patch_embeddings` keys; first keys: {sample:?})"
        )))
    }
}

/// `blocks.C.N.rest` (hub block chunks).
fn is_chunked_block_key(k: &str) -> bool {
    let mut parts = k.split('.');
    parts.next() == Some("blocks")
        && parts.next().is_some_and(|p| p.parse::<usize>().is_ok())
        && parts.next().is_some_and(|p| p.parse::<usize>().is_ok())
}

/// Renames a DINOv2 checkpoint to torch-hub names, un-chunked, q/k/v fused; drops the
/// tensors the encoder does not use (`mask_token`, a classifier `head`).
pub fn canonical_vit_tensors(map: TensorMap, format: VitFormat) -> Result<TensorMap> {
    let map = strip_common_prefix(map);
    let mut out = match format {
        VitFormat::TorchHub | VitFormat::Timm => {
            let mut out = TensorMap::new();
            for (k, v) in map {
                let k = if is_chunked_block_key(&k) {
                    // blocks.C.N.rest -> blocks.N.rest (N is already the global index)
                    let rest: Vec<&str> = k.splitn(3, '.').collect();
                    format!("blocks.{}", rest[2])
                } else {
                    k
                };
                out.insert(k, v);
            }
            out
        }
        VitFormat::HuggingFace => hf_to_hub(map)?,
    };
    if out
        .keys()
        .any(|k| k.starts_with("register_tokens") || k.contains("embeddings.register_tokens"))
    {
        return Err(NnError::Format(
            "DINOv2 with registers (`register_tokens`) is not supported by this encoder".into(),
        ));
    }
    out.retain(|k, _| k != "mask_token" && !k.starts_with("head."));
    Ok(out)
}

fn take(map: &mut TensorMap, key: &str) -> Result<RawTensor> {
    map.remove(key).ok_or_else(|| NnError::MissingKey { key: key.to_string(), format: "hf".into() })
}

/// Hugging Face names → torch-hub names.
fn hf_to_hub(mut map: TensorMap) -> Result<TensorMap> {
    let mut out = TensorMap::new();
    for (src, dst) in [
        ("embeddings.cls_token", "cls_token"),
        ("embeddings.position_embeddings", "pos_embed"),
        ("embeddings.patch_embeddings.projection.weight", "patch_embed.proj.weight"),
        ("embeddings.patch_embeddings.projection.bias", "patch_embed.proj.bias"),
        ("layernorm.weight", "norm.weight"),
        ("layernorm.bias", "norm.bias"),
    ] {
        out.insert(dst.to_string(), take(&mut map, src)?);
    }
    map.remove("embeddings.mask_token");
    let depth = map
        .keys()
        .filter_map(|k| k.strip_prefix("encoder.layer.")?.split('.').next()?.parse::<usize>().ok())
        .max()
        .map_or(0, |n| n + 1);
    // transformers < 5 (and the Hub's files) vs transformers 5 names of the attention.
    let legacy = map.keys().any(|k| k.contains("attention.attention.query"));
    for n in 0..depth {
        let p = format!("encoder.layer.{n}.");
        let b = format!("blocks.{n}.");
        for kind in ["weight", "bias"] {
            let (q, k, v, o) = if legacy {
                (
                    "attention.attention.query",
                    "attention.attention.key",
                    "attention.attention.value",
                    "attention.output.dense",
                )
            } else {
                ("attention.q_proj", "attention.k_proj", "attention.v_proj", "attention.o_proj")
            };
            let parts = [q, k, v]
                .iter()
                .map(|name| take(&mut map, &format!("{p}{name}.{kind}")))
                .collect::<Result<Vec<_>>>()?;
            out.insert(
                format!("{b}attn.qkv.{kind}"),
                concat_rows(&parts, &format!("{p}{q}.{kind}"))?,
            );
            out.insert(format!("{b}attn.proj.{kind}"), take(&mut map, &format!("{p}{o}.{kind}"))?);
            for name in ["norm1", "norm2", "mlp.fc1", "mlp.fc2"] {
                out.insert(
                    format!("{b}{name}.{kind}"),
                    take(&mut map, &format!("{p}{name}.{kind}"))?,
                );
            }
        }
        out.insert(format!("{b}ls1.gamma"), take(&mut map, &format!("{p}layer_scale1.lambda1"))?);
        out.insert(format!("{b}ls2.gamma"), take(&mut map, &format!("{p}layer_scale2.lambda1"))?);
    }
    if let Some(extra) = map.keys().find(|k| !k.starts_with("pooler")) {
        return Err(NnError::Format(format!(
            "unexpected tensor `{extra}` in a Hugging Face DINOv2 checkpoint (SwiGLU FFN and registers are not supported)"
        )));
    }
    Ok(out)
}

/// Concatenates tensors along their first axis (q, k, v → qkv).
fn concat_rows(parts: &[RawTensor], key: &str) -> Result<RawTensor> {
    if parts.iter().any(|p| p.shape.is_empty()) {
        return Err(NnError::Format(format!("`{key}`: q/k/v must have at least one dimension")));
    }
    let tail = &parts[0].shape[1..];
    if parts.iter().any(|p| &p.shape[1..] != tail) {
        return Err(NnError::Format(format!("`{key}`: q/k/v shapes differ")));
    }
    let mut shape = parts[0].shape.clone();
    shape[0] = parts.iter().map(|p| p.shape[0]).sum();
    let data = parts.iter().flat_map(|p| p.data.iter().copied()).collect();
    Ok(RawTensor { shape, data })
}

/// Infers a ViT config from canonical (torch-hub-named) tensors; the head count cannot be
/// read from shapes, so it is `num_heads` or, by DINOv2's convention, `embed_dim / 64`.
pub fn infer_vit_config(map: &TensorMap, num_heads: Option<usize>) -> Result<VitConfig> {
    let get = |k: &str| {
        map.get(k)
            .ok_or_else(|| NnError::MissingKey { key: k.to_string(), format: "torchhub".into() })
    };
    let proj = get("patch_embed.proj.weight")?;
    let pos = get("pos_embed")?;
    if proj.shape.len() != 4 || pos.shape.len() != 3 {
        return Err(NnError::Format(
            "patch_embed.proj.weight must be 4-D and pos_embed 3-D".into(),
        ));
    }
    let (dim, channels, patch) = (proj.shape[0], proj.shape[1], proj.shape[2]);
    if dim == 0 || channels == 0 || patch == 0 || proj.shape[3] != patch {
        return Err(NnError::Format(format!(
            "patch_embed.proj.weight has shape {:?}; expected [dim, channels, patch, patch], all > 0",
            proj.shape
        )));
    }
    let n = pos.shape[1].saturating_sub(1);
    let grid = (n as f64).sqrt().round() as usize;
    if grid * grid != n {
        return Err(NnError::Format(format!(
            "pos_embed has {n} patch positions, not a square grid"
        )));
    }
    let blocks: std::collections::BTreeSet<usize> = map
        .keys()
        .filter_map(|k| k.strip_prefix("blocks.")?.split('.').next()?.parse::<usize>().ok())
        .collect();
    // Block indices must run 0..depth: a stray `blocks.4000000000.x` must not build that many.
    let depth = blocks.len();
    if let Some(missing) = (0..depth).find(|n| !blocks.contains(n)) {
        return Err(NnError::MissingKey {
            key: format!("blocks.{missing}.norm1.weight"),
            format: "torchhub".into(),
        });
    }
    let fc1 = get("blocks.0.mlp.fc1.weight")?;
    if fc1.shape.len() != 2 || fc1.shape[0] == 0 {
        return Err(NnError::Format(format!(
            "blocks.0.mlp.fc1.weight has shape {:?}; expected [hidden, dim] with hidden > 0",
            fc1.shape
        )));
    }
    let heads = num_heads.unwrap_or((dim / 64).max(1));
    let config = VitConfig::new(dim, depth, heads)
        .with_patch_size(patch)
        .with_in_channels(channels)
        .with_pretrain_image_size(grid * patch)
        .with_mlp_ratio(fc1.shape[0] as f64 / dim as f64);
    config.validate()?;
    Ok(config)
}

/// Loads DINOv2 weights into `vit` and returns the file's layout. `format = None` detects the
/// layout from the keys; a given format that disagrees with the keys is an error. A position
/// embedding stored at another grid than `vit`'s is resized to it once, here, as the file's
/// reference code would resize it ([`resize_pos_embed`]); every other tensor must match.
pub fn load_vit(vit: Vit, path: &Path, format: Option<VitFormat>) -> Result<(Vit, VitFormat)> {
    let map = strip_common_prefix(read_tensors(path)?);
    let format = resolve_format(detect_vit_format(&map)?, format, path)?;
    let mut map = canonical_vit_tensors(map, format)?;
    if let Some(pos) = map.get_mut("pos_embed") {
        let offset = if format == VitFormat::HuggingFace { 0.0 } else { 0.1 };
        *pos = resize_pos_embed(pos, vit.pos_grid, offset)?;
    }
    Ok((apply_tensors(vit, &map, &format.to_string(), true)?, format))
}

/// A `[1, 1 + M*M, dim]` position embedding resized to a `grid` x `grid` patch grid: the class
/// token's row kept, the patch rows by PyTorch's bicubic resize (`offset > 0`: torch-hub's scale
/// factor `(grid + offset) / M`; `0`: Hugging Face's target size). The same shape is returned as
/// is; a non-square or malformed embedding is an error naming its shape.
pub fn resize_pos_embed(pos: &RawTensor, grid: usize, offset: f64) -> Result<RawTensor> {
    let bad =
        || NnError::Format(format!("pos_embed of shape {:?} is not [1, 1 + M*M, dim]", pos.shape));
    let [1, tokens, dim] = pos.shape[..] else { return Err(bad()) };
    let m = (tokens.saturating_sub(1) as f64).sqrt().round() as usize;
    if m == 0 || m * m + 1 != tokens || pos.data.len() != tokens * dim {
        return Err(bad());
    }
    if m == grid {
        return Ok(pos.clone());
    }
    let scale = (offset > 0.0).then(|| (grid as f64 + offset) / m as f64);
    let w = crate::vit::bicubic_weights(m, grid, scale);
    // Separable: along rows, then along columns, each output row a weighted sum of input rows.
    let patch = &pos.data[dim..];
    let mut rows = vec![0f32; grid * m * dim];
    for r in 0..grid {
        for i in 0..m {
            let a = w[r * m + i];
            for (out, x) in rows[(r * m) * dim..(r * m + m) * dim]
                .iter_mut()
                .zip(&patch[(i * m) * dim..(i * m + m) * dim])
            {
                *out += a * x;
            }
        }
    }
    let mut data = Vec::with_capacity((1 + grid * grid) * dim);
    data.extend_from_slice(&pos.data[..dim]);
    for r in 0..grid {
        for c in 0..grid {
            let mut cell = vec![0f32; dim];
            for j in 0..m {
                let a = w[c * m + j];
                for (out, x) in cell.iter_mut().zip(&rows[(r * m + j) * dim..(r * m + j + 1) * dim])
                {
                    *out += a * x;
                }
            }
            data.extend_from_slice(&cell);
        }
    }
    Ok(RawTensor { shape: vec![1, 1 + grid * grid, dim], data })
}

/// The detected layout, or the given one if the keys agree with it (timm and torch-hub
/// share names, so either may be asked for the other).
fn resolve_format(detected: VitFormat, given: Option<VitFormat>, path: &Path) -> Result<VitFormat> {
    match given {
        None => Ok(detected),
        Some(f)
            if f == detected
                || (f != VitFormat::HuggingFace && detected != VitFormat::HuggingFace) =>
        {
            Ok(f)
        }
        Some(f) => Err(NnError::Format(format!(
            "{}: format {f} given, but the keys are in {detected} layout",
            path.display()
        ))),
    }
}

/// Loads a `.safetensors`/`.pth` DINOv2 checkpoint and builds the encoder it describes,
/// resizing position embeddings as the checkpoint's reference code does (torch-hub/timm:
/// scale factor with the +0.1 offset; Hugging Face: target size). Returns the detected format.
pub fn vit_from_file(
    path: &Path,
    format: Option<VitFormat>,
    num_heads: Option<usize>,
    device: &Device,
) -> Result<(VitConfig, Vit, VitFormat)> {
    let map = strip_common_prefix(read_tensors(path)?);
    let format = resolve_format(detect_vit_format(&map)?, format, path)?;
    let canonical = canonical_vit_tensors(map, format)?;
    let offset = if format == VitFormat::HuggingFace { 0.0 } else { 0.1 };
    let config = infer_vit_config(&canonical, num_heads)?.with_interpolate_offset(offset);
    let vit = apply_tensors(config.init(device), &canonical, &format.to_string(), true)?;
    Ok((config, vit, format))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(shape: &[usize]) -> RawTensor {
        RawTensor { shape: shape.to_vec(), data: vec![0.0; shape.iter().product()] }
    }

    #[test]
    fn relative_difference_is_per_tensor_and_sees_nan() {
        let m = |pairs: &[(&str, Vec<f32>)]| -> TensorMap {
            let raw = |d: &Vec<f32>| RawTensor { shape: vec![d.len()], data: d.clone() };
            pairs.iter().map(|(k, d)| (k.to_string(), raw(d))).collect()
        };
        let a = m(&[("big", vec![100.0, 1.0]), ("small", vec![0.011, 0.0])]);
        let b = m(&[("big", vec![100.0, 2.0]), ("small", vec![0.01, 0.0])]);
        let (d, name) = max_relative_difference(&a, &b).unwrap();
        assert_eq!(name, "small"); // 0.001 / 0.01 beats 1 / 100
        assert!((d - 0.1).abs() < 1e-4, "{d}");
        let nan = m(&[("big", vec![f32::NAN, 1.0]), ("small", vec![0.01, 0.0])]);
        assert_eq!(max_relative_difference(&nan, &b).unwrap().0, f32::INFINITY);
        assert!(max_relative_difference(&m(&[("other", vec![1.0])]), &b).is_err());
    }

    #[test]
    fn detects_formats_and_prefixes() {
        let mut hf = TensorMap::new();
        hf.insert(
            "dinov2.embeddings.patch_embeddings.projection.weight".into(),
            t(&[2, 3, 14, 14]),
        );
        assert_eq!(detect_vit_format(&strip_common_prefix(hf)).unwrap(), VitFormat::HuggingFace);
        let mut hub = TensorMap::new();
        hub.insert("patch_embed.proj.weight".into(), t(&[2, 3, 14, 14]));
        assert_eq!(detect_vit_format(&hub).unwrap(), VitFormat::Timm);
        hub.insert("blocks.1.3.norm1.weight".into(), t(&[2]));
        assert_eq!(detect_vit_format(&hub).unwrap(), VitFormat::TorchHub);
        let c = canonical_vit_tensors(hub, VitFormat::TorchHub).unwrap();
        assert!(c.contains_key("blocks.3.norm1.weight"));
        let mut other = TensorMap::new();
        other.insert("fc.weight".into(), t(&[2, 2]));
        assert!(detect_vit_format(&other).is_err());
    }
}
