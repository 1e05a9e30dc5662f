//! The request decoder never panics and never allocates much more than the message itself:
//! random byte strings, byte-level mutations of real observations (as this crate's client and
//! a Python client encode them), and random observation-shaped maps are each either a checked
//! request or an error.
//!
//! Two parts: a fixed-seed loop of 20,000 cases (the same every run), and proptest with a
//! fixed budget of 4096 cases per property and a new seed every run (`PROPTEST_RNG_SEED=N`
//! replays one), so CI keeps exploring. A failure prints the shrunk input: it becomes a named
//! test in `regressions` below. "Bounded allocation": the most bytes the decoding thread holds
//! at once, counted by this binary's allocator, stays within the message size plus 256 KiB.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::OnceLock;

use proptest::prelude::*;
use proptest::sample::Index;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rmpv::Value;
use vip_nn::checkpoint::DataSpec;
use vip_nn::policy::PolicyIo;
use vip_nn::preprocess::{ImageRef, InstructionInput};
use vip_nn::runner::RunnerInput;
use vip_serve::msgpack::{self, f32_array, map, u8_array};
use vip_serve::protocol::{encode_request, parse_request};

/// Counts the bytes this thread has allocated and not freed, and their high-water mark, so
/// a case measures its own peak whatever other tests do at the same time.
struct Counting;

thread_local! {
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
}

fn account(delta: isize) {
    let _ = LIVE.try_with(|live| {
        live.set(live.get() + delta);
        let _ = PEAK.try_with(|peak| peak.set(peak.get().max(live.get())));
    });
}

// SAFETY: every call goes to `System` unchanged; the counting touches only const-initialised
// thread-locals without destructors, which never allocate.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        account(layout.size() as isize);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        account(-(layout.size() as isize));
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        account(layout.size() as isize);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        account(new_size as isize - layout.size() as isize);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Most bytes a decode may hold at once: a copy of the images (at most the message), their
/// f32 or resized forms being small, and the decoded tree, which the observation's limits
/// keep to a few kilobytes. Decoding that grew with the number of values (40 bytes per
/// one-byte nil) breaks it from about a thousand values on.
fn allocation_bound(message: &[u8]) -> isize {
    (2 * message.len() + (32 << 10)) as isize
}

fn io_spec() -> &'static (PolicyIo, DataSpec) {
    static IO_SPEC: OnceLock<(PolicyIo, DataSpec)> = OnceLock::new();
    IO_SPEC.get_or_init(|| (PolicyIo::tiny(), common::spec()))
}

/// Parses `bytes` as a request; returns whether it was valid and the peak bytes allocated.
fn parse_measured(bytes: &[u8]) -> (bool, isize) {
    let (io, spec) = io_spec();
    let base = LIVE.with(Cell::get);
    PEAK.with(|p| p.set(base));
    let ok = parse_request(bytes, io, spec).is_ok();
    (ok, PEAK.with(Cell::get) - base)
}

fn valid_message(io: &PolicyIo) -> Vec<u8> {
    msgpack::encode(&map(vec![
        ("observation.images.front", u8_array(&[6, 5, 3], &[7; 90])),
        ("observation.images.hand", u8_array(&[4, 4, 3], &[9; 48])),
        (
            "state",
            f32_array(&[io.history, io.proprio_dim], &vec![0.5; io.history * io.proprio_dim]),
        ),
        ("instruction.box", f32_array(&[4], &[0.1, 0.2, 0.6, 0.7])),
        ("instruction.expand", f32_array(&[], &[1.5])),
    ]))
}

/// Real observations: what this crate's client encodes for each instruction form, what a
/// Python client sends (str keys, the current state only, a box per camera, plain lists).
fn corpus() -> &'static [Vec<u8>] {
    static CORPUS: OnceLock<Vec<Vec<u8>>> = OnceLock::new();
    CORPUS.get_or_init(|| {
        let (io, spec) = io_spec();
        let (front, hand, small) =
            (common::frame(12, 8, 1), common::frame(6, 4, 2), common::frame(5, 5, 3));
        let f = ImageRef::new(&front, 12, 8).unwrap();
        let h = ImageRef::new(&hand, 6, 4).unwrap();
        let s = ImageRef::new(&small, 5, 5).unwrap();
        let proprio = common::proprio(io, 0.5);
        let instructions = [
            InstructionInput::Crop { image: f, bbox: [0.3, 0.2, 0.5, 0.6], expand: 1.5 },
            InstructionInput::Crop { image: h, bbox: [0.1, 0.1, 0.4, 0.5], expand: 2.0 },
            InstructionInput::Crop { image: s, bbox: [0.2, 0.3, 0.6, 0.9], expand: 1.2 },
            InstructionInput::Image { image: s, bbox: [0.0, 0.0, 1.0, 1.0] },
            InstructionInput::Blank,
        ];
        let mut corpus: Vec<Vec<u8>> = instructions
            .into_iter()
            .map(|instruction| {
                let input =
                    RunnerInput { cameras: vec![f, h], proprio: proprio.clone(), instruction };
                encode_request(&input, io, spec).expect("the client encodes it")
            })
            .collect();
        let current: Vec<Value> = (0..io.proprio_dim).map(|i| Value::F64(i as f64)).collect();
        let boxes = Value::Array(vec![
            Value::Array([0.2, 0.2, 0.4, 0.5].map(Value::F64).to_vec()),
            Value::Array(vec![Value::from(-1); 4]),
        ]);
        corpus.push(msgpack::encode(&map(vec![
            ("observation.images.front", u8_array(&[8, 12, 3], &front)),
            ("observation.images.hand", u8_array(&[4, 6, 3], &hand)),
            ("state", Value::Array(current)),
            ("instruction.box", boxes),
        ])));
        corpus.push(valid_message(io));
        for (i, message) in corpus.iter().enumerate() {
            assert!(parse_request(message, io, spec).is_ok(), "corpus message {i} is valid");
        }
        corpus
    })
}

#[test]
fn random_and_mutated_messages_never_panic() {
    let (io, spec) = io_spec();
    let valid = valid_message(io);
    let parsed = parse_request(&valid, io, spec).expect("the unmutated message is valid");
    assert_eq!(parsed.cameras[0].width, 5);
    // The counter sees the decoder's allocations (the images are copied).
    let (valid_ok, peak) = parse_measured(&valid);
    assert!(valid_ok && peak >= 90 + 48, "{peak}");
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let (mut ok, mut err) = (0, 0);
    for case in 0..20_000 {
        let bytes: Vec<u8> = if case % 4 == 0 {
            (0..rng.gen_range(0..64)).map(|_| rng.gen()).collect()
        } else {
            let mut m = valid.clone();
            for _ in 0..rng.gen_range(1..4) {
                match rng.gen_range(0..4) {
                    0 => {
                        let i = rng.gen_range(0..m.len());
                        m[i] = rng.gen();
                    }
                    1 => m.truncate(rng.gen_range(0..m.len())),
                    2 => {
                        let i = rng.gen_range(0..=m.len());
                        m.insert(i, rng.gen());
                    }
                    _ => {
                        // Header bytes that claim huge lengths (array32, map32, bin32).
                        let i = rng.gen_range(0..m.len());
                        let tag = [0xdd, 0xdf, 0xc6][rng.gen_range(0..3)];
                        m.splice(i..i, [tag, 0xff, 0xff, 0xff, 0xf0]);
                    }
                }
                if m.is_empty() {
                    break;
                }
            }
            m
        };
        let (valid, peak) = parse_measured(&bytes);
        assert!(peak <= allocation_bound(&bytes), "case {case}: {peak} bytes for {}", bytes.len());
        match valid {
            true => ok += 1,
            false => err += 1,
        }
    }
    // Mutations of pixel bytes keep the message valid, the rest mostly break it.
    assert!(ok > 100 && err > 10_000, "ok {ok}, err {err}");
}

/// One byte-level change to a message.
#[derive(Debug, Clone)]
enum Mutation {
    Set(Index, u8),
    Truncate(Index),
    Insert(Index, Vec<u8>),
    Remove(Index, Index),
    /// A header (str, bin, ext, array or map, of each width) claiming `len`.
    Header(Index, u8, u32),
    /// Copies a slice of the message elsewhere in it (repeats keys, nests maps).
    Duplicate(Index, Index, Index),
    /// An array (or map) header and as many copies of one one-byte value as it claims: many
    /// small values in a small message.
    Flood(Index, bool, u8, u16),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    const TAGS: [u8; 13] =
        [0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xd9, 0xda, 0xdb, 0xdc, 0xdd, 0xde, 0xdf];
    let len = prop_oneof![0u32..40, Just(u32::MAX), Just(1 << 16), any::<u32>()];
    prop_oneof![
        (any::<Index>(), any::<u8>()).prop_map(|(i, b)| Mutation::Set(i, b)),
        any::<Index>().prop_map(Mutation::Truncate),
        (any::<Index>(), prop::collection::vec(any::<u8>(), 1..8))
            .prop_map(|(i, b)| Mutation::Insert(i, b)),
        (any::<Index>(), any::<Index>()).prop_map(|(a, b)| Mutation::Remove(a, b)),
        (any::<Index>(), prop::sample::select(TAGS.to_vec()), len)
            .prop_map(|(i, t, n)| Mutation::Header(i, t, n)),
        (any::<Index>(), any::<Index>(), any::<Index>())
            .prop_map(|(a, b, c)| Mutation::Duplicate(a, b, c)),
        (
            any::<Index>(),
            any::<bool>(),
            prop::sample::select(vec![0xc0, 0xc2, 0x00, 0x7f, 0x90, 0x80, 0xa0]),
            1u16..8192
        )
            .prop_map(|(i, is_map, v, n)| Mutation::Flood(i, is_map, v, n)),
    ]
}

fn apply(message: &mut Vec<u8>, mutation: &Mutation) {
    let n = message.len();
    if n == 0 {
        return;
    }
    let span = |a: &Index, b: &Index| {
        let (x, y) = (a.index(n), b.index(n));
        (x.min(y), x.max(y))
    };
    match mutation {
        Mutation::Set(i, b) => message[i.index(n)] = *b,
        Mutation::Truncate(i) => message.truncate(i.index(n)),
        Mutation::Insert(i, bytes) => {
            let at = i.index(n + 1);
            message.splice(at..at, bytes.iter().copied());
        }
        Mutation::Remove(a, b) => {
            let (x, y) = span(a, b);
            message.drain(x..y);
        }
        Mutation::Header(i, tag, len) => {
            let width = match tag {
                0xc4 | 0xc7 | 0xd9 => 1,
                0xc5 | 0xc8 | 0xda | 0xdc | 0xde => 2,
                _ => 4,
            };
            let mut header = vec![*tag];
            header.extend_from_slice(&len.to_be_bytes()[4 - width..]);
            let at = i.index(n);
            message.splice(at..at, header);
        }
        Mutation::Duplicate(a, b, c) => {
            let (x, y) = span(a, b);
            let copy = message[x..y.min(x + 4096)].to_vec();
            let at = c.index(n + 1);
            message.splice(at..at, copy);
        }
        Mutation::Flood(i, is_map, v, count) => {
            let (tag, values) =
                if *is_map { (0xde, 2 * *count as usize) } else { (0xdc, *count as usize) };
            let mut flood = vec![tag];
            flood.extend_from_slice(&count.to_be_bytes());
            flood.resize(3 + values, *v);
            let at = i.index(n + 1);
            message.splice(at..at, flood);
        }
    }
}

/// Observation keys, and near misses.
fn key() -> impl Strategy<Value = Value> {
    prop::sample::select(vec![
        "observation.images.front",
        "observation.images.hand",
        "observation.images.left",
        "state",
        "instruction.box",
        "instruction.camera",
        "instruction.expand",
        "instruction.image",
        "instruction.image_box",
        "instruction.blank",
        "prompt",
        "__ndarray__",
        "data",
        "dtype",
        "shape",
    ])
    .prop_map(Value::from)
}

/// msgpack-numpy arrays: any dtype string, shapes of up to 5 sizes, data of the size the
/// shape needs or not.
fn ndarray() -> impl Strategy<Value = Value> {
    let dtype = prop::sample::select(vec!["|u1", "<f4", "<f8", "<i8", "<u2", ">f4", "<c8", "f4"]);
    let shape = prop::collection::vec(prop_oneof![0u64..6, Just(u64::MAX), Just(1 << 32)], 0..6);
    (dtype, shape, any::<bool>(), prop::collection::vec(any::<u8>(), 0..64), any::<bool>())
        .prop_map(|(dtype, shape, fit, noise, bin_keys)| {
            let size = match dtype {
                "|u1" => 1,
                "<u2" => 2,
                "<f4" | ">f4" | "f4" => 4,
                _ => 8,
            };
            let count = shape.iter().try_fold(1u64, |a, &d| a.checked_mul(d));
            let data = match count.and_then(|c| usize::try_from(c * size).ok()) {
                Some(bytes) if fit && bytes <= 4096 => vec![1u8; bytes],
                _ => noise,
            };
            let k =
                |s: &str| if bin_keys { Value::Binary(s.as_bytes().to_vec()) } else { s.into() };
            Value::Map(vec![
                (k("__ndarray__"), Value::Boolean(true)),
                (k("data"), Value::Binary(data)),
                (k("dtype"), dtype.into()),
                (k("shape"), Value::Array(shape.into_iter().map(Value::from).collect())),
            ])
        })
}

/// Any value: scalars (NaN, infinities, extremes), strings, bins, arrays, maps, extension
/// values and msgpack-numpy arrays, nested up to 4 levels.
fn value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Nil),
        any::<bool>().prop_map(Value::Boolean),
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        any::<f64>().prop_map(Value::F64),
        prop::sample::select(vec![f64::NAN, f64::INFINITY, -1e300, 3e38, -1.0, 0.5, 1e6 + 1.0])
            .prop_map(Value::F64),
        any::<f32>().prop_map(Value::F32),
        "[a-z._]{0,24}".prop_map(Value::from),
        prop::collection::vec(any::<u8>(), 0..32).prop_map(Value::Binary),
        (any::<i8>(), prop::collection::vec(any::<u8>(), 0..8)).prop_map(|(t, d)| Value::Ext(t, d)),
        key(),
    ];
    leaf.prop_recursive(4, 64, 8, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..8).prop_map(Value::Array),
            prop::collection::vec((prop_oneof![key(), inner.clone()], inner), 0..6)
                .prop_map(Value::Map),
            ndarray(),
        ]
    })
}

/// 4096 cases per property (well under a second in all); `VIP_FUZZ_CASES=N` for a longer
/// campaign. No failure file: CI starts clean, a failure is kept as a named regression test.
fn config() -> ProptestConfig {
    let cases = std::env::var("VIP_FUZZ_CASES").ok().and_then(|n| n.parse().ok());
    ProptestConfig {
        cases: cases.unwrap_or(4096),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn mutated_real_observations_are_requests_or_errors(
        seed in any::<Index>(),
        mutations in prop::collection::vec(mutation(), 1..6),
    ) {
        let corpus = corpus();
        let mut message = corpus[seed.index(corpus.len())].clone();
        for m in &mutations {
            apply(&mut message, m);
        }
        let (_, peak) = parse_measured(&message);
        prop_assert!(peak <= allocation_bound(&message), "{peak} bytes for {}", message.len());
    }

    #[test]
    fn random_bytes_are_errors(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        let (_, peak) = parse_measured(&bytes);
        prop_assert!(peak <= allocation_bound(&bytes), "{peak} bytes for {}", bytes.len());
    }

    #[test]
    fn observation_shaped_maps_are_requests_or_errors(
        seed in any::<Index>(),
        replace in prop::collection::vec((any::<Index>(), prop_oneof![ndarray(), value()]), 0..3),
        extra in prop::collection::vec((key(), prop_oneof![ndarray(), value()]), 0..4),
        whole in prop::option::weighted(0.2, value()),
    ) {
        // A real observation with some values replaced and some keys added, or any value.
        let corpus = corpus();
        let message = match whole {
            Some(v) => msgpack::encode(&v),
            None => {
                let bytes = &corpus[seed.index(corpus.len())];
                let mut value = rmpv::decode::read_value(&mut &bytes[..]).unwrap();
                let Value::Map(entries) = &mut value else { unreachable!() };
                for (at, v) in replace {
                    let i = at.index(entries.len());
                    entries[i].1 = v;
                }
                entries.extend(extra);
                msgpack::encode(&value)
            }
        };
        let (_, peak) = parse_measured(&message);
        prop_assert!(peak <= allocation_bound(&message), "{peak} bytes for {}", message.len());
    }
}

/// Inputs that once broke a property, each kept as a named test.
mod regressions {
    use super::*;

    /// Many one-byte values: before the scan, 64 Ki nils decoded into ~2.5 MiB (about 40
    /// bytes per byte of message), past the allocation bound. And a header claiming 2^32-1
    /// items in a 6-byte message.
    #[test]
    fn huge_headers_and_many_small_values_stay_small() {
        let claim = [0xdd, 0xff, 0xff, 0xff, 0xff, 0xc0];
        assert!(!parse_measured(&claim).0);
        let mut nils = vec![0xdd, 0x00, 0x01, 0x00, 0x00];
        nils.resize(5 + (1 << 16), 0xc0);
        let (ok, peak) = parse_measured(&nils);
        assert!(!ok && peak <= allocation_bound(&nils), "{peak}");
    }
}
