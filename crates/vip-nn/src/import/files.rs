//! Weight files on disk: which format a file is (sniffed from its first bytes), and reading its
//! tensors within a budget that follows from the file's own size.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::error::{NnError, Result};

/// A tensor read from a checkpoint, converted to f32, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTensor {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// Elements, row-major.
    pub data: Vec<f32>,
}

/// A checkpoint's tensors by name.
pub type TensorMap = BTreeMap<String, RawTensor>;

/// The container of a weight file, told from its first bytes ([`sniff_format`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightFormat {
    /// safetensors: an 8-byte little-endian header length N (with N + 8 within the file),
    /// then the JSON header starting with `{`.
    Safetensors,
    /// PyTorch 1.6+ zip container (`PK\x03\x04`).
    PytorchZip,
    /// PyTorch's legacy pickle stream: 0x80 and a protocol byte 2..=5.
    PytorchLegacy,
}

/// Tells a weight file's container from its first bytes and its size. A safetensors file
/// whose header length happens to start with 0x80 or "PK" is still safetensors: its length
/// fits in the file and a `{` follows it, which a PyTorch file never has at byte 8.
pub fn sniff_format(head: &[u8], file_len: u64) -> Option<WeightFormat> {
    if head.len() >= 9 {
        let n = u64::from_le_bytes(head[..8].try_into().expect("8 bytes"));
        if n.checked_add(8).is_some_and(|end| end <= file_len) && head[8] == b'{' {
            return Some(WeightFormat::Safetensors);
        }
    }
    if head.starts_with(b"PK\x03\x04") {
        return Some(WeightFormat::PytorchZip);
    }
    if head.len() >= 2 && head[0] == 0x80 && (2..=5).contains(&head[1]) {
        return Some(WeightFormat::PytorchLegacy);
    }
    None
}

/// How many bytes of f32 the tensors of one file may take, as a multiple of the file's size:
/// f16/bf16 weights double when converted, and views of a PyTorch file may share a storage.
/// What a hostile header declares beyond that is refused before anything is allocated.
pub const MAX_EXPANSION: u64 = 4;

/// What the tensors read from one file may still allocate (see [`MAX_EXPANSION`]).
struct Budget {
    file_len: u64,
    left: u64,
}

impl Budget {
    fn new(file_len: u64) -> Self {
        Self { file_len, left: file_len.saturating_mul(MAX_EXPANSION) }
    }

    /// Charges one tensor of `shape` stored with `elem_size`-byte elements: its stored bytes
    /// must fit in the file, and its f32 copy in what the file may still allocate.
    fn charge(&mut self, name: &str, shape: &[usize], elem_size: usize) -> Result<()> {
        let elements = shape.iter().try_fold(1u64, |acc, &d| acc.checked_mul(d as u64));
        let stored = elements.and_then(|e| e.checked_mul(elem_size as u64));
        let converted = elements.and_then(|e| e.checked_mul(4));
        match (stored, converted) {
            (Some(stored), Some(converted))
                if stored <= self.file_len && converted <= self.left =>
            {
                self.left -= converted;
                Ok(())
            }
            _ => Err(NnError::Format(format!(
                "tensor `{name}` of shape {shape:?} does not fit in a file of {} bytes \
                 (a tensor's data must lie in the file, and all of them may take at most \
                 {MAX_EXPANSION}x the file's size as f32)",
                self.file_len
            ))),
        }
    }
}

/// Reads a whole weight file, refusing what is not a regular file (a FIFO or a device would
/// never end).
pub fn read_weight_file(path: &Path) -> Result<Vec<u8>> {
    let meta = std::fs::metadata(path).map_err(|e| NnError::io(path, e))?;
    if !meta.is_file() {
        return Err(NnError::Format(format!("{}: not a regular file", path.display())));
    }
    std::fs::read(path).map_err(|e| NnError::io(path, e))
}

/// Reads every floating-point tensor of a `.safetensors` or PyTorch `.pth`/`.pt` file
/// (told apart by [`sniff_format`]), converting f16/bf16/f64 to f32. No tensor may declare
/// more data than the file holds ([`MAX_EXPANSION`]).
pub fn read_tensors(path: &Path) -> Result<TensorMap> {
    let bytes = read_weight_file(path)?;
    let in_file = |e: NnError| match e {
        NnError::Format(msg) => NnError::Format(format!("{}: {msg}", path.display())),
        other => other,
    };
    match sniff_format(&bytes, bytes.len() as u64) {
        Some(WeightFormat::Safetensors) => read_safetensors_bytes(&bytes).map_err(in_file),
        Some(WeightFormat::PytorchZip | WeightFormat::PytorchLegacy) => {
            drop(bytes);
            read_pytorch(path)
        }
        None => Err(NnError::Format(format!(
            "{}: not a weight file: neither safetensors (8-byte header length, then `{{`) \
             nor PyTorch (zip `PK\\x03\\x04`, or a pickle starting 0x80 0x02..0x05)",
            path.display()
        ))),
    }
}

/// Reads the tensors of a safetensors buffer (at most [`MAX_EXPANSION`] times its size as f32).
pub fn read_safetensors_bytes(bytes: &[u8]) -> Result<TensorMap> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| NnError::Format(format!("not a safetensors file: {e}")))?;
    let mut budget = Budget::new(bytes.len() as u64);
    let mut out = TensorMap::new();
    let mut views = st.tensors();
    views.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, view) in views {
        if !is_float(view.dtype()) {
            continue; // integer buffers (e.g. step counters) are not weights
        }
        budget.charge(&name, view.shape(), view.dtype().size())?;
        let data = to_f32(view.dtype(), view.data()).expect("float dtype");
        out.insert(name, RawTensor { shape: view.shape().to_vec(), data });
    }
    Ok(out)
}

/// Names and shapes of the floating-point tensors of a safetensors buffer, from its header
/// alone (nothing is converted).
pub fn safetensors_shapes(bytes: &[u8]) -> Result<BTreeMap<String, Vec<usize>>> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| NnError::Format(format!("not a safetensors file: {e}")))?;
    Ok(st
        .tensors()
        .into_iter()
        .filter(|(_, v)| is_float(v.dtype()))
        .map(|(name, v)| (name, v.shape().to_vec()))
        .collect())
}

/// Reads the `__metadata__` string map of a safetensors file.
pub fn read_safetensors_metadata(path: &Path) -> Result<HashMap<String, String>> {
    let bytes = read_weight_file(path)?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| NnError::Format(format!("{}: not a safetensors file: {e}", path.display())))?;
    Ok(meta.metadata().clone().unwrap_or_default())
}

fn is_float(dtype: safetensors::Dtype) -> bool {
    use safetensors::Dtype as D;
    matches!(dtype, D::F32 | D::F64 | D::F16 | D::BF16)
}

fn to_f32(dtype: safetensors::Dtype, data: &[u8]) -> Option<Vec<f32>> {
    use safetensors::Dtype as D;
    Some(match dtype {
        D::F32 => {
            data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
        }
        D::F64 => data
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32)
            .collect(),
        D::F16 => {
            data.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect()
        }
        D::BF16 => {
            data.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect()
        }
        _ => return None,
    })
}

fn read_pytorch(path: &Path) -> Result<TensorMap> {
    use burn::store::pytorch_reader::{DType as P, PytorchReader};
    let file_len = std::fs::metadata(path).map_err(|e| NnError::io(path, e))?.len();
    let reader = PytorchReader::new(path).map_err(|e| {
        NnError::Format(format!("{}: cannot read PyTorch file: {e}", path.display()))
    })?;
    let mut budget = Budget::new(file_len);
    let mut out = TensorMap::new();
    let mut tensors: Vec<_> = reader.tensors().iter().collect();
    tensors.sort_by(|a, b| a.0.cmp(b.0));
    for (name, tensor) in tensors {
        if !matches!(tensor.dtype(), P::F32 | P::F64 | P::F16 | P::BF16) {
            continue;
        }
        // A view may declare far more elements than its storage holds (an `expand`): what
        // it would materialise must fit in the file before it is read.
        budget
            .charge(name, tensor.shape(), tensor.dtype().size())
            .map_err(|e| NnError::Format(format!("{}: {e}", path.display())))?;
        let bytes =
            tensor.read().map_err(|e| NnError::Format(format!("{}: {e}", path.display())))?;
        let data: Vec<f32> = match tensor.dtype() {
            P::F32 => bytes
                .chunks_exact(4)
                .map(|c| f32::from_ne_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            P::F64 => bytes
                .chunks_exact(8)
                .map(|c| f64::from_ne_bytes(c.try_into().expect("8 bytes")) as f32)
                .collect(),
            P::F16 => bytes
                .chunks_exact(2)
                .map(|c| half::f16::from_ne_bytes([c[0], c[1]]).to_f32())
                .collect(),
            P::BF16 => bytes
                .chunks_exact(2)
                .map(|c| half::bf16::from_ne_bytes([c[0], c[1]]).to_f32())
                .collect(),
            _ => continue,
        };
        if data.len() != tensor.num_elements() {
            return Err(NnError::Format(format!(
                "{}: tensor `{name}` holds {} values, its shape {:?} needs {}",
                path.display(),
                data.len(),
                tensor.shape(),
                tensor.num_elements()
            )));
        }
        out.insert(name.clone(), RawTensor { shape: tensor.shape().to_vec(), data });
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

    #[test]
    fn the_same_tensors_and_metadata_give_the_same_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let mut tensors = TensorMap::new();
        tensors.insert("b.weight".into(), RawTensor { shape: vec![2], data: vec![1.0, -2.0] });
        tensors.insert("a.bias".into(), RawTensor { shape: vec![3], data: vec![0.0; 3] });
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
