//! Fuzzing on a fixed budget, so it runs in CI: mutated and random `meta/info.json`,
//! `meta/stats.json` and parquet files (seeded from a dataset the crate's writer made) go
//! through the reading entry points: info parsing, statistics loading, `LeRobotDataset::open`,
//! `check`, windows and frames. The property: each returns `Ok` or `Err`, never panics, and
//! finishes (a case running past [`CASE_LIMIT`] fails).
//!
//! Deterministic: a fixed seed, no failure files. `VIP_FUZZ_CASES=N` changes the number of cases
//! of each target (default [`CASES`]) for a longer local run. Crashes found became the named
//! tests at the end of this file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestRng, TestRunner};
use serde_json::Value;
use vip_data::frames::FrameStore;
use vip_data::info::{DatasetInfo, FeatureSpec, Features};
use vip_data::media::VideoCodec;
use vip_data::window::{NormMode, WindowConfig, WindowSampler};
use vip_data::{ColumnData, DatasetWriter, EpisodeRecord, LeRobotDataset, Storage, WriterOptions};

/// Cases per target.
const CASES: u32 = 256;
/// Longest a case may take (it takes milliseconds).
const CASE_LIMIT: Duration = Duration::from_secs(20);

const CAMS: [&str; 2] = ["observation.images.front", "observation.images.hand"];

/// The seed corpus: a small dataset written by the crate (PNG cameras, so reading it spawns
/// no ffmpeg), plus the info.json of the same dataset stored as video.
struct Seed {
    _dir: tempfile::TempDir,
    image_root: PathBuf,
    video_info: String,
}

fn write_seed(root: &Path, storage: Storage) {
    let (w, h) = (8, 6);
    let mut features = Features::default();
    for c in CAMS {
        features.insert(c, FeatureSpec::image(h, w));
    }
    features.insert("observation.state", FeatureSpec::vector(&["a", "b", "c"]));
    features.insert("action", FeatureSpec::vector(&["u", "v"]));
    features.insert("sim.stage", FeatureSpec::scalar("int64"));
    features.insert("next.done", FeatureSpec::scalar("bool"));
    let mut writer =
        DatasetWriter::create(root, WriterOptions::new(30, "fuzz", features, storage)).unwrap();
    for (k, len) in [5usize, 3, 4].into_iter().enumerate() {
        let columns = BTreeMap::from([
            (
                "observation.state".to_string(),
                ColumnData::F32((0..len * 3).map(|i| i as f32 * 0.5 - k as f32).collect()),
            ),
            (
                "action".to_string(),
                ColumnData::F32((0..len * 2).map(|i| (i as f32).cos()).collect()),
            ),
            ("sim.stage".to_string(), ColumnData::I64((0..len as i64).collect())),
            ("next.done".to_string(), ColumnData::Bool((0..len).map(|i| i + 1 == len).collect())),
        ]);
        let cameras = CAMS
            .iter()
            .map(|c| (c.to_string(), (0..len * w * h * 3).map(|i| (i * 7 % 256) as u8).collect()))
            .collect();
        writer
            .add_episode(&EpisodeRecord {
                task: format!("task {}", k % 2),
                length: len,
                columns,
                cameras,
            })
            .unwrap();
    }
    writer.finish().unwrap();
}

fn seed() -> Seed {
    let dir = tempfile::tempdir().unwrap();
    let image_root = dir.path().join("image");
    write_seed(&image_root, Storage::Image);
    let video_root = dir.path().join("video");
    write_seed(&video_root, Storage::Video(VideoCodec::H264));
    let video_info = std::fs::read_to_string(video_root.join("meta/info.json")).unwrap();
    Seed { _dir: dir, image_root, video_info }
}

/// A copy of the seed dataset (each target mutates its own).
fn copy_dataset(from: &Path, to: &Path) {
    for entry in walk(from) {
        let rel = entry.strip_prefix(from).unwrap();
        let dest = to.join(rel);
        std::fs::create_dir_all(dest.parent().unwrap()).unwrap();
        std::fs::copy(&entry, &dest).unwrap();
    }
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out.sort();
    out
}

// ----- what each case runs ------------------------------------------------------------------

/// Cases whose dataset opened (the rest stopped at an error before).
static OPENED: AtomicUsize = AtomicUsize::new(0);

/// Every reading entry point on `root`; what they return does not matter, only that they do,
/// and that what an opened dataset promises holds (so a check that lets bad values through
/// fails here, not later in a binary).
fn read_everything(root: &Path) {
    let _ = DatasetInfo::load(root);
    if let Ok(info) = DatasetInfo::load(root) {
        let _ = vip_data::stats::load_stats(root, &info.features);
        for (chunk, file) in [(0, 0), (1, 2)] {
            let _ = info.data_file(chunk, file);
            for (key, _) in info.features.cameras() {
                let _ = info.video_file(key, chunk, file);
            }
        }
    }
    let _ = vip_data::check::check(root);
    let Ok(ds) = LeRobotDataset::open(root) else { return };
    OPENED.fetch_add(1, Ordering::Relaxed);
    // What readers index without checking again.
    for (name, spec) in ds.info.features.iter() {
        if spec.is_camera() {
            let (w, h) =
                spec.camera_size().unwrap_or_else(|| panic!("camera {name}: {:?}", spec.shape));
            assert!(w >= 1 && h >= 1 && w <= 8192 && h <= 8192, "camera {name}: {w}x{h}");
        }
        if let Some(s) = ds.stats.get(name) {
            let dim = if spec.is_camera() { 3 } else { spec.numel() };
            for v in [&s.min, &s.max, &s.mean, &s.std] {
                assert_eq!(v.len(), dim, "stats of {name}");
                assert!(v.iter().all(|x| (*x as f32).is_finite()), "stats of {name}: {v:?}");
            }
        }
    }
    let _ = vip_data::reader::load_tasks(root);
    for row in 0..ds.num_frames() {
        let _ = ds.task_of_row(row);
        let _ = ds.timestamp(row);
        let _ = ds.episode_of(row);
    }
    let cameras: Vec<String> = ds.info.features.cameras().map(|(n, _)| n.to_string()).collect();
    for cam in &cameras {
        for e in 0..ds.episodes.len() {
            let _ = ds.video_path(cam, e);
        }
        // At a fixed small size: frames are decoded at the training size, not the declared one.
        if let Ok(frames) = FrameStore::build(&ds, std::slice::from_ref(cam), 4, 3, None) {
            for row in 0..ds.num_frames() {
                let _ = frames.frame(0, row);
            }
        }
    }
    for norm in [NormMode::MeanStd, NormMode::MinMax, NormMode::Identity] {
        let config =
            WindowConfig { future_offset: 2, chunk: 3, history: 2, norm, ..Default::default() };
        if let Ok(s) = WindowSampler::new(&ds, config) {
            for row in 0..ds.num_frames() {
                let w = s.window(row);
                let _ = (w.actions.len(), w.proprio.len());
            }
        }
    }
    let _ = vip_data::droid::is_droid(&ds.info);
}

/// Writes `bytes` to `root/file`, runs [`read_everything`] on another thread and fails the
/// case on a panic or when it runs past [`CASE_LIMIT`].
fn run_case(root: &Path, file: &str, bytes: &[u8]) -> Result<(), TestCaseError> {
    std::fs::write(root.join(file), bytes).map_err(|e| TestCaseError::fail(e.to_string()))?;
    let (tx, rx) = mpsc::channel();
    let root = root.to_path_buf();
    std::thread::spawn(move || {
        read_everything(&root);
        let _ = tx.send(());
    });
    match rx.recv_timeout(CASE_LIMIT) {
        Ok(()) => Ok(()),
        Err(mpsc::RecvTimeoutError::Disconnected) => {
            Err(TestCaseError::fail(format!("{file}: panicked")))
        }
        Err(mpsc::RecvTimeoutError::Timeout) => {
            Err(TestCaseError::fail(format!("{file}: still running after {CASE_LIMIT:?}")))
        }
    }
}

// ----- mutations ----------------------------------------------------------------------------

const NUMBERS: &[f64] = &[
    0.0,
    -0.0,
    1.0,
    -1.0,
    2.0,
    3.0,
    0.5,
    30.0,
    8192.0,
    8193.0,
    65536.0,
    4294967295.0,
    4294967296.0,
    9007199254740993.0,
    1e19,
    -1e19,
    1e300,
    -1e300,
    1e-300,
    3.4e38,
    3.5e38,
];

const STRINGS: &[&str] = &[
    "",
    "v3.0",
    "v2.1",
    "video",
    "image",
    "float32",
    "float64",
    "int64",
    "bool",
    "string",
    "{chunk_index:0999999999d}",
    "{chunk_index:099d}",
    "{file_index:032d}",
    "{video_key}",
    "{episode_index:03d}",
    "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
    "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
    "videos/{video_key}/{video_key}/{video_key}.mp4",
    "{",
    "}",
    "{{}}",
    "{chunk_index:",
    "../../../../etc/passwd",
    "/dev/zero",
    "meta/info.json",
    "observation.images.front",
    "action",
    "\u{0}",
    "é{file_index:3d}€",
];

const KEYS: &[&str] = &[
    "codebase_version",
    "fps",
    "features",
    "shape",
    "dtype",
    "names",
    "data_path",
    "video_path",
    "total_frames",
    "total_episodes",
    "total_tasks",
    "chunks_size",
    "info",
    "min",
    "max",
    "mean",
    "std",
    "count",
    "q01",
    "q50",
    "q99",
    "action",
    "observation.state",
    CAMS[0],
];

fn leaf() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::from),
        prop::sample::select(NUMBERS).prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        (-1e6f64..1e6).prop_map(Value::from),
        prop::sample::select(STRINGS).prop_map(Value::from),
        "[a-z{}:0-9_./-]{0,24}".prop_map(Value::from),
    ]
}

fn json() -> impl Strategy<Value = Value> {
    leaf().prop_recursive(3, 24, 4, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..5).prop_map(Value::from),
            // Shapes and statistics: short lists of numbers.
            prop::collection::vec(prop_oneof![0u64..4, 0u64..10_000, Just(u64::MAX)], 0..5)
                .prop_map(Value::from),
            prop::collection::vec(prop::sample::select(NUMBERS), 0..5).prop_map(Value::from),
            prop::collection::btree_map(prop::sample::select(KEYS), inner, 0..4).prop_map(|m| {
                Value::Object(m.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
            }),
        ]
    })
}

/// One change to a JSON document; node numbers are taken modulo the nodes there are.
#[derive(Debug, Clone)]
enum JsonEdit {
    Replace(usize, Value),
    Remove(usize),
    Insert(usize, &'static str, Value),
}

fn json_edit() -> impl Strategy<Value = JsonEdit> {
    prop_oneof![
        4 => (any::<usize>(), json()).prop_map(|(n, v)| JsonEdit::Replace(n, v)),
        2 => any::<usize>().prop_map(JsonEdit::Remove),
        1 => (any::<usize>(), prop::sample::select(KEYS), json())
            .prop_map(|(n, k, v)| JsonEdit::Insert(n, k, v)),
    ]
}

#[derive(Debug, Clone)]
enum Step {
    Key(String),
    Index(usize),
}

fn paths(v: &Value, at: &mut Vec<Step>, out: &mut Vec<Vec<Step>>) {
    out.push(at.clone());
    match v {
        Value::Object(m) => {
            for (k, c) in m {
                at.push(Step::Key(k.clone()));
                paths(c, at, out);
                at.pop();
            }
        }
        Value::Array(a) => {
            for (i, c) in a.iter().enumerate() {
                at.push(Step::Index(i));
                paths(c, at, out);
                at.pop();
            }
        }
        _ => {}
    }
}

fn node_mut<'a>(mut v: &'a mut Value, path: &[Step]) -> Option<&'a mut Value> {
    for s in path {
        v = match s {
            Step::Key(k) => v.get_mut(k.as_str())?,
            Step::Index(i) => v.get_mut(*i)?,
        };
    }
    Some(v)
}

fn apply_json(v: &mut Value, edit: &JsonEdit) {
    let mut all = Vec::new();
    paths(v, &mut Vec::new(), &mut all);
    let pick = |n: usize| all[n % all.len()].clone();
    match edit {
        JsonEdit::Replace(n, new) => {
            if let Some(node) = node_mut(v, &pick(*n)) {
                *node = new.clone();
            }
        }
        JsonEdit::Remove(n) => {
            let mut path = pick(*n);
            let Some(last) = path.pop() else { return };
            match (node_mut(v, &path), last) {
                (Some(Value::Object(m)), Step::Key(k)) => {
                    m.remove(&k);
                }
                (Some(Value::Array(a)), Step::Index(i)) if i < a.len() => {
                    a.remove(i);
                }
                _ => {}
            }
        }
        JsonEdit::Insert(n, key, new) => {
            if let Some(Value::Object(m)) = node_mut(v, &pick(*n)) {
                m.insert(key.to_string(), new.clone());
            }
        }
    }
}

/// One change to bytes; positions are taken modulo the length.
#[derive(Debug, Clone)]
enum ByteEdit {
    Set(usize, u8),
    Insert(usize, Vec<u8>),
    Delete(usize, usize),
    Truncate(usize),
    /// Copies `len` bytes from one place over another (duplicated structure).
    Copy(usize, usize, usize),
}

fn byte_edit() -> impl Strategy<Value = ByteEdit> {
    prop_oneof![
        4 => (any::<usize>(), prop_oneof![any::<u8>(), Just(0u8), Just(0xff), Just(0x7f)])
            .prop_map(|(p, b)| ByteEdit::Set(p, b)),
        2 => (any::<usize>(), prop::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(p, b)| ByteEdit::Insert(p, b)),
        2 => (any::<usize>(), 1usize..64).prop_map(|(p, n)| ByteEdit::Delete(p, n)),
        1 => any::<usize>().prop_map(ByteEdit::Truncate),
        1 => (any::<usize>(), any::<usize>(), 1usize..64).prop_map(|(a, b, n)| ByteEdit::Copy(a, b, n)),
    ]
}

fn apply_bytes(b: &mut Vec<u8>, edit: &ByteEdit) {
    let at = |p: usize, b: &Vec<u8>| if b.is_empty() { 0 } else { p % b.len() };
    match edit {
        ByteEdit::Set(p, v) => {
            let i = at(*p, b);
            if let Some(x) = b.get_mut(i) {
                *x = *v;
            }
        }
        ByteEdit::Insert(p, v) => {
            let i = at(*p, b);
            b.splice(i..i, v.iter().copied());
        }
        ByteEdit::Delete(p, n) => {
            let i = at(*p, b);
            let end = (i + n).min(b.len());
            b.drain(i..end);
        }
        ByteEdit::Truncate(p) => {
            let i = at(*p, b);
            b.truncate(i);
        }
        ByteEdit::Copy(from, to, n) => {
            let (f, t) = (at(*from, b), at(*to, b));
            let n = (*n).min(b.len() - f.max(t));
            let chunk: Vec<u8> = b[f..f + n].to_vec();
            b[t..t + n].copy_from_slice(&chunk);
        }
    }
}

// ----- the runs -----------------------------------------------------------------------------

fn cases() -> u32 {
    std::env::var("VIP_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(CASES)
}

fn runner(salt: u8) -> TestRunner {
    let config = Config {
        cases: cases(),
        failure_persistence: None,
        max_shrink_iters: 512,
        ..Config::default()
    };
    TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &[salt; 32]))
}

/// Runs `test` over `strategy`; panics with the smallest failing input found.
fn fuzz<S: Strategy>(
    name: &str,
    salt: u8,
    strategy: S,
    test: impl Fn(S::Value) -> Result<(), TestCaseError>,
) where
    S::Value: std::fmt::Debug,
{
    let ran = Arc::new(AtomicUsize::new(0));
    let counter = ran.clone();
    let opened_before = OPENED.load(Ordering::Relaxed);
    let start = Instant::now();
    let result = runner(salt).run(&strategy, move |v| {
        counter.fetch_add(1, Ordering::Relaxed);
        test(v)
    });
    eprintln!(
        "fuzz {name}: {} cases (shrinking included) in {:.1} s, {} opened as a dataset",
        ran.load(Ordering::Relaxed),
        start.elapsed().as_secs_f64(),
        OPENED.load(Ordering::Relaxed) - opened_before
    );
    if let Err(e) = result {
        panic!("fuzz {name}: {e}");
    }
}

/// The folder a target mutates: a copy of the seed dataset.
fn workdir(seed: &Seed, name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join(name);
    copy_dataset(&seed.image_root, &root);
    (dir, root)
}

#[test]
fn fuzz_info_json() {
    let seed = seed();
    let (_dir, root) = workdir(&seed, "info");
    let texts =
        [std::fs::read_to_string(root.join("meta/info.json")).unwrap(), seed.video_info.clone()];
    let docs: Vec<Value> = texts.iter().map(|t| serde_json::from_str(t).unwrap()).collect();
    let strategy = (
        0usize..2,
        prop_oneof![
            4 => prop::collection::vec(json_edit(), 1..5).prop_map(|e| (e, vec![])),
            1 => prop::collection::vec(byte_edit(), 1..5).prop_map(|b| (vec![], b)),
        ],
    );
    fuzz("info.json", 1, strategy, |(which, (edits, bytes))| {
        let mut doc = docs[which].clone();
        for e in &edits {
            apply_json(&mut doc, e);
        }
        let mut text = serde_json::to_vec_pretty(&doc).unwrap();
        if !bytes.is_empty() {
            text = texts[which].clone().into_bytes();
        }
        for b in &bytes {
            apply_bytes(&mut text, b);
        }
        run_case(&root, "meta/info.json", &text)
    });
}

#[test]
fn fuzz_stats_json() {
    let seed = seed();
    let (_dir, root) = workdir(&seed, "stats");
    let text = std::fs::read_to_string(root.join("meta/stats.json")).unwrap();
    let doc: Value = serde_json::from_str(&text).unwrap();
    let strategy = prop_oneof![
        4 => prop::collection::vec(json_edit(), 1..5).prop_map(|e| (e, vec![])),
        1 => prop::collection::vec(byte_edit(), 1..5).prop_map(|b| (vec![], b)),
    ];
    fuzz("stats.json", 2, strategy, |(edits, bytes)| {
        let mut doc = doc.clone();
        for e in &edits {
            apply_json(&mut doc, e);
        }
        let mut out = if bytes.is_empty() {
            serde_json::to_vec(&doc).unwrap()
        } else {
            text.clone().into_bytes()
        };
        for b in &bytes {
            apply_bytes(&mut out, b);
        }
        run_case(&root, "meta/stats.json", &out)
    });
}

/// [`run_case`], then `original` back in `file` for the next case.
fn run_case_and_restore(
    root: &Path,
    file: &str,
    bytes: &[u8],
    original: &[u8],
) -> Result<(), TestCaseError> {
    let result = run_case(root, file, bytes);
    std::fs::write(root.join(file), original).unwrap();
    result
}

const PARQUETS: [&str; 3] = [
    "data/chunk-000/file-000.parquet",
    "meta/episodes/chunk-000/file-000.parquet",
    "meta/tasks.parquet",
];

#[test]
fn fuzz_mutated_parquet_files() {
    let seed = seed();
    let (_dir, root) = workdir(&seed, "parquet");
    let originals: Vec<Vec<u8>> =
        PARQUETS.iter().map(|p| std::fs::read(root.join(p)).unwrap()).collect();
    let strategy = (0usize..PARQUETS.len(), prop::collection::vec(byte_edit(), 1..8));
    fuzz("parquet (mutated)", 3, strategy, |(which, edits)| {
        let mut bytes = originals[which].clone();
        for e in &edits {
            apply_bytes(&mut bytes, e);
        }
        run_case_and_restore(&root, PARQUETS[which], &bytes, &originals[which])
    });
}

#[test]
fn fuzz_random_bytes_as_dataset_files() {
    let seed = seed();
    let (_dir, root) = workdir(&seed, "random");
    let files = [PARQUETS[0], PARQUETS[1], PARQUETS[2], "meta/info.json", "meta/stats.json"];
    let originals: Vec<Vec<u8>> =
        files.iter().map(|p| std::fs::read(root.join(p)).unwrap()).collect();
    let strategy = (
        0usize..files.len(),
        prop_oneof![
            prop::collection::vec(any::<u8>(), 0..2048),
            // Parquet's magic at both ends around random bytes: the footer parser runs.
            prop::collection::vec(any::<u8>(), 0..2048).prop_map(|mut b| {
                let mut out = b"PAR1".to_vec();
                out.append(&mut b);
                out.extend_from_slice(b"PAR1");
                out
            }),
        ],
    );
    fuzz("random bytes", 4, strategy, |(which, bytes)| {
        run_case_and_restore(&root, files[which], &bytes, &originals[which])
    });
}

// ----- crashes the fuzzing found ------------------------------------------------------------

/// parquet 60.2.0 asserts ("column start and length should not be negative", in
/// `ColumnChunkMetaData::byte_range`) on a footer whose column offset is negative: found by
/// `fuzz_mutated_parquet_files` with VIP_FUZZ_CASES=20000, shrunk to one byte of the data file
/// set to 0xff. The input is replayed, then footer bytes of each parquet file (at most 400
/// a file) are set to 0xff and 0x80: each read is a result, and none is a panic caught
/// inside the reader.
#[test]
fn regression_a_corrupt_parquet_footer_is_an_error_not_a_panic() {
    let seed = seed();
    let (_dir, root) = workdir(&seed, "footer");
    let path = root.join(PARQUETS[0]);
    let original = std::fs::read(&path).unwrap();
    let mut bytes = original.clone();
    apply_bytes(&mut bytes, &ByteEdit::Set(6094564108215549725, 255));
    std::fs::write(&path, &bytes).unwrap();
    let e = vip_data::arrow_io::read_columns(&path).map(|_| ()).expect_err("refused").to_string();
    assert!(e.contains("file-000.parquet") && e.contains("corrupt footer"), "{e}");
    run_case_and_restore(&root, PARQUETS[0], &bytes, &original).unwrap();
    for file in PARQUETS {
        let path = root.join(file);
        let original = std::fs::read(&path).unwrap();
        let n = original.len();
        let footer = u32::from_le_bytes(original[n - 8..n - 4].try_into().unwrap()) as usize;
        // At most 400 positions a file, spread over the footer (each read takes ~1 ms).
        let stride = footer.div_ceil(400).max(1);
        for pos in (n - 8 - footer..n - 8).step_by(stride) {
            for v in [0xffu8, 0x80] {
                let mut b = original.clone();
                b[pos] = v;
                std::fs::write(&path, &b).unwrap();
                let read = std::panic::catch_unwind(|| vip_data::arrow_io::read_columns(&path));
                let read = read.unwrap_or_else(|_| panic!("{file}: byte {pos} = {v:#x} panicked"));
                if let Err(e) = read {
                    let e = e.to_string();
                    assert!(
                        !e.contains("parquet reader failed"),
                        "{file}: byte {pos} = {v:#x}: {e}"
                    );
                }
            }
        }
        std::fs::write(&path, &original).unwrap();
    }
}
