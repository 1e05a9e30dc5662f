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

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::Path;
use std::str::FromStr;

use burn::module::Module;
use burn::prelude::*;
use burn::store::{bridge, BurnToPyTorchAdapter, ModuleSnapshot, PyTorchToBurnAdapter};

use crate::error::{NnError, Result};
use crate::vit::{Vit, VitConfig};

mod files;
pub use files::*;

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

/// Loads DINOv2 weights into `vit`. `format = None` detects the layout from the keys; a
/// given format that disagrees with the keys is an error.
pub fn load_vit(vit: Vit, path: &Path, format: Option<VitFormat>) -> Result<Vit> {
    let map = strip_common_prefix(read_tensors(path)?);
    let format = resolve_format(detect_vit_format(&map)?, format, path)?;
    let map = canonical_vit_tensors(map, format)?;
    apply_tensors(vit, &map, &format.to_string(), true)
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

/// Expected tensors of a module, PyTorch names and `[out, in]` shapes, read from the
/// parameters' declared shapes: the weights of a freshly built module (burn initialises them
/// lazily) are not allocated by this, so a file can be checked against a model before the
/// model exists in memory.
pub fn module_tensor_shapes<M: Module>(module: &M) -> BTreeMap<String, Vec<usize>> {
    let mut visitor = ShapeVisitor::default();
    module.visit(&mut visitor);
    visitor.shapes
}

/// Walks a module like burn-store's collector (enum variants left out of the path, the
/// PyTorch adapter applied), but takes each parameter's lazy shape instead of its value.
#[derive(Default)]
struct ShapeVisitor {
    path: Vec<String>,
    containers: Vec<String>,
    shapes: BTreeMap<String, Vec<usize>>,
}

impl ShapeVisitor {
    fn record(&mut self, path: String, shape: burn::tensor::Shape) {
        use burn::store::{burn_pack, ModuleAdapter, ModuleContext};
        let never = || Err(burn_pack::Error::ValidationError("shape only".into()));
        let t = bridge::deferred(path, burn::tensor::DType::F32, shape, None, never);
        let t = BurnToPyTorchAdapter.adapt(t, ModuleContext::new(&self.containers));
        self.shapes.insert(t.name.clone(), t.shape.iter().copied().collect());
    }
}

impl burn::module::ModuleVisitor for ShapeVisitor {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        self.containers.push(container_type.to_string());
        if !container_type.starts_with("Enum:") {
            self.path.push(name.to_string());
        }
    }

    fn exit_module(&mut self, _name: &str, container_type: &str) {
        self.containers.pop();
        if !container_type.starts_with("Enum:") {
            self.path.pop();
        }
    }

    fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
        self.record(self.path.join("."), param.lazy_shape());
    }

    fn visit_int<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D, Int>>) {
        self.record(self.path.join("."), param.lazy_shape());
    }

    fn visit_bool<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D, Bool>>) {
        self.record(self.path.join("."), param.lazy_shape());
    }

    fn visit_float_with_path<const D: usize>(
        &mut self,
        path: &[String],
        _id: burn::module::ParamId,
        tensor: &Tensor<D>,
    ) {
        self.record(path.join("."), tensor.shape());
    }
}

/// Checks tensor names and shapes against what a module expects (sorted by name, so the
/// first mismatch named is always the same): every expected tensor present with its exact
/// shape and, with `strict`, nothing else.
pub fn check_tensor_shapes(
    expected: &BTreeMap<String, Vec<usize>>,
    found: &BTreeMap<String, Vec<usize>>,
    format: &str,
    strict: bool,
) -> Result<()> {
    for (key, shape) in expected {
        match found.get(key) {
            None => {
                return Err(NnError::MissingKey { key: key.clone(), format: format.to_string() })
            }
            Some(s) if s != shape => {
                return Err(NnError::ShapeMismatch {
                    key: key.clone(),
                    expected: shape.clone(),
                    found: s.clone(),
                });
            }
            Some(_) => {}
        }
    }
    if strict {
        if let Some(extra) = found.keys().find(|k| !expected.contains_key(*k)) {
            return Err(NnError::Format(format!(
                "checkpoint tensor `{extra}` ({format}) has no place in the model; wrong model size or format?"
            )));
        }
    }
    Ok(())
}

/// Copies `map` (PyTorch names and layouts) into `module`'s parameters. Every parameter must
/// be present with its exact shape; a missing one or a wrong shape is an error naming the key.
/// With `strict`, a tensor in `map` that the module lacks is an error too.
pub fn apply_tensors<M: Module>(
    mut module: M,
    map: &TensorMap,
    format: &str,
    strict: bool,
) -> Result<M> {
    let expected = module_tensor_shapes(&module);
    let found = map.iter().map(|(k, t)| (k.clone(), t.shape.clone())).collect();
    check_tensor_shapes(&expected, &found, format, strict)?;
    if let Some((key, t)) =
        map.iter().find(|(_, t)| t.data.len() != t.shape.iter().product::<usize>())
    {
        return Err(NnError::Format(format!(
            "tensor `{key}` holds {} values, its shape {:?} needs {}",
            t.data.len(),
            t.shape,
            t.shape.iter().product::<usize>()
        )));
    }
    let tensors = expected
        .keys()
        .map(|key| {
            let t = &map[key];
            bridge::from_data(TensorData::new(t.data.clone(), t.shape.clone()), key.clone(), None)
        })
        .collect();
    let result = module.apply(tensors, None, Some(Box::new(PyTorchToBurnAdapter)), true);
    if let Some(err) = result.errors.first() {
        return Err(NnError::Format(format!("loading weights: {err}")));
    }
    if let Some((missing, _)) = result.missing.first() {
        return Err(NnError::MissingKey { key: missing.clone(), format: format.to_string() });
    }
    Ok(module)
}

/// The module's parameters as PyTorch-named, PyTorch-laid-out f32 tensors.
pub fn module_tensors<M: Module>(module: &M) -> Result<TensorMap> {
    let mut out = TensorMap::new();
    for t in module.collect(None, Some(Box::new(BurnToPyTorchAdapter)), true) {
        let name = t.name.clone();
        let data =
            bridge::into_data(t).map_err(|e| NnError::Format(format!("reading `{name}`: {e}")))?;
        let shape = data.shape().to_vec();
        let data = data
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| NnError::Format(format!("reading `{name}`: {e:?}")))?;
        out.insert(name, RawTensor { shape, data });
    }
    Ok(out)
}

/// Writes tensors (and string metadata) as a safetensors file, atomically: temp file, fsync,
/// rename — an interrupted write never leaves a half-written file under `path`.
pub fn write_safetensors(
    path: &Path,
    tensors: &TensorMap,
    metadata: HashMap<String, String>,
) -> Result<()> {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(k, t)| {
            (k.clone(), t.data.iter().flat_map(|x| x.to_le_bytes()).collect(), t.shape.clone())
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(k, b, s)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .map(|v| (k.clone(), v))
                .map_err(|e| NnError::Format(format!("tensor `{k}`: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let meta = (!metadata.is_empty()).then_some(metadata);
    let buffer = safetensors::serialize(views, &meta)
        .map_err(|e| NnError::Format(format!("serialising {}: {e}", path.display())))?;
    let buffer = sorted_header(&buffer)
        .ok_or_else(|| NnError::Format(format!("serialising {}: bad header", path.display())))?;
    vip_core::fs::write_atomic(path, &buffer).map_err(|e| NnError::io(path, e))
}

/// `buffer` (a safetensors file) with its header's JSON keys in sorted order. The crate writes
/// the metadata map in hash order, which changes from one process to the next, so the same
/// weights would give different bytes (a resumed run's checkpoint must equal the
/// uninterrupted run's). The header stays padded with spaces to a multiple of 8 bytes.
fn sorted_header(buffer: &[u8]) -> Option<Vec<u8>> {
    fn write(v: &serde_json::Value, out: &mut String) {
        match v {
            serde_json::Value::Object(m) => {
                let mut keys: Vec<&String> = m.keys().collect();
                keys.sort();
                out.push('{');
                for (i, k) in keys.into_iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    out.push_str(&serde_json::Value::from(k.as_str()).to_string());
                    out.push(':');
                    write(&m[k], out);
                }
                out.push('}');
            }
            serde_json::Value::Array(a) => {
                out.push('[');
                for (i, x) in a.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    write(x, out);
                }
                out.push(']');
            }
            other => out.push_str(&other.to_string()),
        }
    }
    let n = usize::try_from(u64::from_le_bytes(buffer.get(..8)?.try_into().ok()?)).ok()?;
    let header: serde_json::Value =
        serde_json::from_slice(buffer.get(8..8usize.checked_add(n)?)?).ok()?;
    let mut text = String::with_capacity(n);
    write(&header, &mut text);
    while text.len() % 8 != 0 {
        text.push(' ');
    }
    let mut out = Vec::with_capacity(buffer.len() + 8);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(&buffer[8 + n..]);
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(shape: &[usize]) -> RawTensor {
        RawTensor { shape: shape.to_vec(), data: vec![0.0; shape.iter().product()] }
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

    #[test]
    fn the_same_tensors_and_metadata_give_the_same_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let mut tensors = TensorMap::new();
        tensors.insert("b.weight".into(), RawTensor { shape: vec![2], data: vec![1.0, -2.0] });
        tensors.insert("a.bias".into(), t(&[3]));
        let keys = ["vip.z", "vip.format", "vip.config", "vip.a", "vip.stats", "vip.m"];
        let mut files = Vec::new();
        // Maps filled in other orders (and each with its own hash seed) write the same file.
        for order in [keys.to_vec(), keys.iter().rev().copied().collect()] {
            let meta: HashMap<String, String> =
                order.iter().map(|k| (k.to_string(), format!("{{\"v\": \"{k}\"}}"))).collect();
            let path = dir.path().join(format!("{}.safetensors", files.len()));
            write_safetensors(&path, &tensors, meta).unwrap();
            files.push(std::fs::read(&path).unwrap());
        }
        assert_eq!(files[0], files[1]);
        let n = u64::from_le_bytes(files[0][..8].try_into().unwrap()) as usize;
        assert_eq!(n % 8, 0, "header padded to 8 bytes");
        let header = std::str::from_utf8(&files[0][8..8 + n]).unwrap();
        let at = |k: &str| header.find(k).unwrap();
        assert!(at("vip.a") < at("vip.config") && at("vip.config") < at("vip.z"), "{header}");
        // Still a safetensors file, with the metadata and the tensors intact.
        let (_, meta) = safetensors::SafeTensors::read_metadata(&files[0]).unwrap();
        assert_eq!(meta.metadata().as_ref().unwrap()["vip.m"], "{\"v\": \"vip.m\"}");
        let st = safetensors::SafeTensors::deserialize(&files[0]).unwrap();
        assert_eq!(
            st.tensor("b.weight").unwrap().data(),
            [1.0f32, -2.0].map(f32::to_le_bytes).concat()
        );
    }
}
