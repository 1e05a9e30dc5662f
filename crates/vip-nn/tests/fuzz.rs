//! Property tests with a fixed budget (256 cases each, nothing persisted, same seeds every
//! run; `VIP_FUZZ_CASES=N` searches deeper by hand): weight files and policy presets from hostile hands give Ok or a one-line Err, never
//! a panic, and reading a file never allocates much more than the file.
//!
//! - safetensors: a file written by this crate's own writer, its header mutated (bytes
//!   flipped, inserted, cut; numbers of shapes and offsets replaced by edge values).
//! - a vip checkpoint: its `vip.config` JSON mutated the same way, then loaded.
//! - PyTorch: the `.pth` fixtures (zip, legacy pickle, an expand view) mutated, and random
//!   bytes behind each container's magic.
//! - policy presets: the TOML files of `configs/`, mutated, through `PolicyConfig::from_toml`.

#[path = "support/byte_edit.rs"]
mod byte_edit;
mod common;

use std::collections::HashMap;
use std::sync::OnceLock;

use burn::prelude::*;
use byte_edit::ByteEdit;
use common::{fixture, peak_during, split_safetensors, Counting};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use vip_nn::checkpoint::{self, NormStats};
use vip_nn::import::{
    read_safetensors_bytes, read_tensors, write_safetensors, RawTensor, TensorMap,
};
use vip_nn::policies::{PolicyConfig, VirtConfig, PRESETS};

#[global_allocator]
static ALLOC: Counting = Counting;

/// Cases per target; `VIP_FUZZ_CASES=N` runs more by hand (a deeper search, same seeds).
fn cases() -> u32 {
    std::env::var("VIP_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(256)
}

/// A runner with a fixed budget and a fixed seed, so CI runs the same cases every time.
fn runner(name: &str) -> TestRunner {
    let config = Config { cases: cases(), failure_persistence: None, ..Config::default() };
    let mut seed = [0u8; 32];
    for (i, b) in name.bytes().enumerate() {
        seed[i % 32] ^= b;
    }
    TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &seed))
}

/// Edge values a mutated number becomes.
const EDGES: &[&str] = &[
    "0",
    "1",
    "-1",
    "3",
    "8",
    "255",
    "65536",
    "65537",
    "4294967296",
    "9223372036854775807",
    "18446744073709551615",
    "18446744073709551616",
    "1e308",
    "-1e308",
    "0.5",
    "1e-300",
    "nan",
    "inf",
    "-inf",
    "\"x\"",
    "[]",
    "{}",
    "null",
    "true",
];

/// One edit of a text or byte buffer.
#[derive(Debug, Clone)]
enum Edit {
    /// Replace the n-th run of digits (modulo how many there are) with an edge value.
    Number(usize, usize),
    /// One byte overwritten, inserted or deleted.
    Byte(ByteEdit),
}

fn edits() -> impl Strategy<Value = Vec<Edit>> {
    let edit = prop_oneof![
        3 => (any::<usize>(), 0..EDGES.len()).prop_map(|(n, v)| Edit::Number(n, v)),
        1 => (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Edit::Byte(ByteEdit::Overwrite(p, b))),
        1 => (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Edit::Byte(ByteEdit::Insert(p, b))),
        1 => any::<usize>().prop_map(|p| Edit::Byte(ByteEdit::Delete(p))),
    ];
    prop::collection::vec(edit, 1..6)
}

/// Applies `edits` to `text`.
fn mutate(text: &[u8], edits: &[Edit]) -> Vec<u8> {
    let mut out = text.to_vec();
    for e in edits {
        match *e {
            Edit::Number(n, v) => {
                let runs = digit_runs(&out);
                if let Some(&(a, b)) = runs.get(n % runs.len().max(1)) {
                    out.splice(a..b, EDGES[v].bytes());
                }
            }
            Edit::Byte(ref b) => b.apply(&mut out),
        }
    }
    out
}

fn digit_runs(text: &[u8]) -> Vec<(usize, usize)> {
    let mut runs = Vec::new();
    let mut i = 0;
    while i < text.len() {
        if text[i].is_ascii_digit() {
            let start = i;
            while i < text.len() && text[i].is_ascii_digit() {
                i += 1;
            }
            runs.push((start, i));
        } else {
            i += 1;
        }
    }
    runs
}

/// Peak memory a read of `len` bytes may take: the file, its f32 tensors (at most 4x), and
/// room for the parsers' own tables.
fn allowed(len: usize) -> usize {
    8 * len + (16 << 20)
}

/// `read` of a `len`-byte input gives Ok or a one-line error, allocating at most `times` the
/// [`allowed`] bytes at its peak.
fn ok_or_one_line_within<T, E: std::fmt::Display>(
    read: impl FnOnce() -> Result<T, E>,
    len: usize,
    times: usize,
) -> Result<(), TestCaseError> {
    let (result, peak) = peak_during(read);
    if let Err(e) = result {
        prop_assert!(!e.to_string().contains('\n'), "multi-line error: {e}");
    }
    prop_assert!(peak <= times * allowed(len), "{peak} bytes for {len}");
    Ok(())
}

/// The seed corpus of the safetensors target: tensors of several shapes (a scalar among
/// them) and string metadata, written by `write_safetensors`.
fn safetensors_seed() -> &'static [u8] {
    static SEED: OnceLock<Vec<u8>> = OnceLock::new();
    SEED.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let mut t = TensorMap::new();
        for (name, shape) in
            [("a.weight", vec![4, 3]), ("a.bias", vec![4]), ("s", vec![]), ("c", vec![2, 1, 3])]
        {
            let n = shape.iter().product();
            t.insert(name.into(), RawTensor { shape, data: (0..n).map(|i| i as f32).collect() });
        }
        let meta = HashMap::from([("note".to_string(), "seed 12".to_string())]);
        let path = dir.path().join("seed.safetensors");
        write_safetensors(&path, &t, meta).unwrap();
        std::fs::read(path).unwrap()
    })
}

#[test]
fn mutated_safetensors_headers_never_panic() {
    let seed = safetensors_seed();
    let (_, header, data) = split_safetensors(seed);
    let (header, data) = (header.to_vec(), data.to_vec());
    let mut runner = runner("safetensors");
    let strategy = (edits(), any::<bool>(), any::<u64>());
    runner
        .run(&strategy, |(edits, relength, length)| {
            let h = mutate(&header, &edits);
            // The declared length: the new header's, or (sometimes) any number at all.
            let n = if relength { length % (h.len() as u64 + 64) } else { h.len() as u64 };
            let mut bytes = n.to_le_bytes().to_vec();
            bytes.extend_from_slice(&h);
            bytes.extend_from_slice(&data);
            ok_or_one_line_within(|| read_safetensors_bytes(&bytes), bytes.len(), 1)
        })
        .unwrap();
}

/// A virt-tiny checkpoint (the seed of the checkpoint target), its bytes split.
fn checkpoint_seed() -> &'static (HashMap<String, String>, TensorMap) {
    static SEED: OnceLock<(HashMap<String, String>, TensorMap)> = OnceLock::new();
    SEED.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let d = Device::flex();
        d.seed(5);
        let config = PolicyConfig::Virt(VirtConfig::tiny());
        let policy = config.init(&d).unwrap();
        let path = dir.path().join("virt.safetensors");
        checkpoint::save(&path, &policy, &config, &NormStats::identity(4, 6)).unwrap();
        let meta = vip_nn::import::read_safetensors_metadata(&path).unwrap();
        (meta, read_tensors(&path).unwrap())
    })
}

#[test]
fn mutated_checkpoint_configs_never_panic() {
    let (meta, tensors) = checkpoint_seed();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("mutated.safetensors");
    let config = meta[checkpoint::CONFIG_KEY].clone().into_bytes();
    let stats = meta[checkpoint::STATS_KEY].clone().into_bytes();
    let mut runner = runner("checkpoint");
    runner
        .run(&(edits(), any::<bool>()), |(edits, on_stats)| {
            let mut meta = meta.clone();
            let (key, text) = if on_stats {
                (checkpoint::STATS_KEY, &stats)
            } else {
                (checkpoint::CONFIG_KEY, &config)
            };
            meta.insert(key.into(), String::from_utf8_lossy(&mutate(text, &edits)).into());
            write_safetensors(&path, tensors, meta).unwrap();
            let len = std::fs::metadata(&path).unwrap().len() as usize;
            // A config the file's tensors fit is the seed's model: no more than it takes.
            ok_or_one_line_within(|| checkpoint::load(&path, &Device::flex()), len, 4)
        })
        .unwrap();
}

fn pth_seeds() -> Vec<Vec<u8>> {
    ["tiny_zip.pth", "tiny_legacy.pth", "expand_zip.pth", "dinov2_tiny_hub.pth"]
        .iter()
        .map(|n| std::fs::read(fixture(n)).unwrap())
        .collect()
}

#[test]
fn mutated_and_random_pth_files_never_panic() {
    let seeds = pth_seeds();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fuzz.pth");
    let mut runner = runner("pth");
    let magic: &[&[u8]] = &[b"PK\x03\x04", b"\x80\x02", b"\x80\x05", b""];
    let strategy = (
        0..seeds.len() + magic.len(),
        prop::collection::vec((any::<usize>(), any::<u8>(), 0..3u8), 1..24),
        prop::collection::vec(any::<u8>(), 0..512),
        any::<Option<usize>>(),
    );
    runner
        .run(&strategy, |(which, flips, random, cut)| {
            let mut bytes = if which < seeds.len() {
                seeds[which].clone()
            } else {
                let mut b = magic[which - seeds.len()].to_vec();
                b.extend_from_slice(&random);
                b
            };
            for (p, b, kind) in flips {
                let i = p % bytes.len().max(1);
                match kind {
                    0 if !bytes.is_empty() => bytes[i] = b,
                    1 => bytes.insert(i.min(bytes.len()), b),
                    _ if !bytes.is_empty() => {
                        bytes.remove(i);
                    }
                    _ => {}
                }
            }
            if let Some(c) = cut {
                bytes.truncate(c % (bytes.len() + 1));
            }
            std::fs::write(&path, &bytes).unwrap();
            ok_or_one_line_within(|| read_tensors(&path), bytes.len(), 1)
        })
        .unwrap();
}

/// Reshapes, drops and renames tensors of the DINOv2 fixtures (all three layouts) and imports
/// them: the key renaming, q/k/v fusion, config inference and loading give Ok or Err.
#[test]
fn reshaped_dinov2_checkpoints_never_panic() {
    let seeds: Vec<TensorMap> =
        ["dinov2_tiny_hf.safetensors", "dinov2_tiny_timm.safetensors", "dinov2_tiny_hub.pth"]
            .iter()
            .map(|n| read_tensors(&fixture(n)).unwrap())
            .collect();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("vit.safetensors");
    let op = (any::<usize>(), 0..4u8, prop::collection::vec(0..70usize, 0..5));
    let mut runner = runner("dinov2");
    runner
        .run(&(0..seeds.len(), prop::collection::vec(op, 1..4)), |(which, ops)| {
            let mut map = seeds[which].clone();
            for (k, kind, dims) in ops {
                let key = map.keys().nth(k % map.len().max(1)).cloned();
                let Some(key) = key else { continue };
                match kind {
                    0 => {
                        map.remove(&key);
                    }
                    1 => {
                        let n = dims.iter().product();
                        map.insert(key, RawTensor { shape: dims, data: vec![0.25; n] });
                    }
                    2 => {
                        let t = map.remove(&key).unwrap();
                        map.insert(format!("{key}.{}", dims.len()), t);
                    }
                    _ => {
                        let t = map.remove(&key).unwrap();
                        map.insert(key.replace('0', &dims.len().to_string()), t);
                    }
                }
            }
            write_safetensors(&path, &map, HashMap::new()).unwrap();
            let result = vip_nn::import::vit_from_file(&path, None, None, &Device::flex());
            if let Err(e) = result {
                prop_assert!(!e.to_string().contains('\n'), "multi-line error: {e}");
            }
            Ok(())
        })
        .unwrap();
}

#[test]
fn mutated_preset_tomls_never_panic() {
    let dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let seeds: Vec<Vec<u8>> =
        PRESETS.iter().map(|n| std::fs::read(dir.join(format!("{n}.toml"))).unwrap()).collect();
    let mut runner = runner("presets");
    runner
        .run(&(0..seeds.len(), edits()), |(which, edits)| {
            let text = String::from_utf8_lossy(&mutate(&seeds[which], &edits)).into_owned();
            match PolicyConfig::from_toml(&text) {
                Ok(config) => {
                    // Valid: it must also build (weights unallocated) or be refused as too big.
                    if let Err(e) = config.init_unloaded(&Device::flex()) {
                        prop_assert!(!e.to_string().contains('\n'), "multi-line error: {e}");
                    }
                }
                Err(e) => prop_assert!(!e.to_string().contains('\n'), "multi-line error: {e}"),
            }
            Ok(())
        })
        .unwrap();
}
