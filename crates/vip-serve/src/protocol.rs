//! The messages of `vip serve`, on openpi's WebSocket policy protocol.
//!
//! 1. On connect the server sends one binary frame: the [metadata](metadata) map.
//! 2. Each binary frame from the client is an observation map; the server answers with one
//!    binary frame, the action map ([`encode_reply`]), or, when the request is bad, one *text*
//!    frame holding a one-line error (openpi-client raises `RuntimeError` with it). The
//!    connection stays usable after an error in a request; it is closed only when the byte
//!    stream itself cannot be trusted any more (an oversized frame).
//!
//! Observation keys (every value a msgpack-numpy array, a NumPy scalar or a list of numbers):
//! - one per camera of the checkpoint's [`DataSpec`] (`observation.images.front`, …): uint8
//!   `[height, width, 3]`, any size (the server resizes to the policy's input size);
//! - `state`: float `[history, proprio_dim]`, oldest first, consecutive control steps at the
//!   policy's rate, the features of `DataSpec::state_keys` concatenated; or `[proprio_dim]`, the
//!   current state alone, which is repeated over the history (what training sees at the first
//!   frame of an episode);
//! - the instruction, one of: `instruction.box` float `[4]` (normalised `x1, y1, x2, y2` on the
//!   crop camera) or `[cameras, 4]` (one box per camera in metadata order, as `sim.target_bbox`
//!   stores them; the crop camera's row is used, or the first camera that sees the target
//!   when the crop camera does not, as the evaluator does), with optional `instruction.camera`
//!   (the camera name a `[4]` box is on, default the crop camera) and `instruction.expand`; or
//!   `instruction.image` uint8 `[height, width, 3]` (a crop the client made, or a future frame)
//!   with an optional `instruction.image_box` float `[4]` (its box in the source frame,
//!   default `0, 0, 1, 1`); or `instruction.blank` = true (no instruction). A policy trained
//!   without instruction (`mode` `none`) takes none of these.

use rmpv::{Value, ValueRef};
use vip_nn::checkpoint::{DataSpec, InstructionMode};
use vip_nn::policy::PolicyIo;
use vip_nn::preprocess::{
    box_is_visible, choose_crop, crop_resize, expand_box, ImageRef, InstructionInput,
};
use vip_nn::runner::{OwnedImage, OwnedInstruction, OwnedRunnerInput, RunnerInput, RunnerOutput};

use crate::error::{Result, ServeError};
use crate::msgpack::{
    self, f32_array, get, map, numbers, numbers_at_most, text_of, u8_array, DType, DecodeLimits,
    NdArrayRef,
};

/// Key of the proprioception array.
pub const STATE_KEY: &str = "state";
/// Key of the target box.
pub const BOX_KEY: &str = "instruction.box";
/// Key of the optional camera a `[4]` box is on (default: the crop camera).
pub const CAMERA_KEY: &str = "instruction.camera";
/// Key of the optional crop enlargement factor.
pub const EXPAND_KEY: &str = "instruction.expand";
/// Key of an instruction image.
pub const IMAGE_KEY: &str = "instruction.image";
/// Key of the optional box of an instruction image in its source frame.
pub const IMAGE_BOX_KEY: &str = "instruction.image_box";
/// Key that asks for no instruction.
pub const BLANK_KEY: &str = "instruction.blank";
/// Key of a text instruction (openpi's `prompt`), for text-instructed policies.
pub const PROMPT_KEY: &str = "prompt";
/// Longest prompt taken, in bytes.
pub const MAX_PROMPT_BYTES: usize = 4096;
/// Version of this message layout, in the metadata under `protocol`.
pub const PROTOCOL: &str = "vip-serve/1 (openpi websocket, msgpack-numpy)";
/// Largest image accepted (camera frame or instruction image), in pixels: 4096 x 4096.
pub const MAX_IMAGE_PIXELS: usize = 4096 * 4096;
/// Largest magnitude accepted in a numeric input (`state`, boxes, `instruction.expand`). No
/// robot's units come near it; a value beyond it is a unit or scaling mistake or a corrupt
/// reading, and would drive the policy's activations to infinity.
pub const MAX_ABS_INPUT: f32 = 1e6;

/// What a server tells each client on connect.
#[derive(Debug, Clone)]
pub struct PolicyInfo {
    /// Policy kind (`virt`, `act`, `diffusion`, `convmlp`).
    pub kind: String,
    /// Sub-task stages the policy's stage head predicts (0: none).
    pub stages: usize,
    /// Input and output shapes.
    pub io: PolicyIo,
    /// Cameras, state features, instruction mode, control rate.
    pub spec: DataSpec,
    /// Whether replies carry `sigma`.
    pub has_sigma: bool,
    /// Whether replies carry `stage`.
    pub has_stage: bool,
    /// Most requests answered by one forward pass.
    pub max_batch: usize,
    /// Largest message the server reads, in bytes.
    pub max_message_bytes: usize,
}

fn shape_entry(shape: &[i64], dtype: &str) -> Value {
    map(vec![
        ("shape", Value::Array(shape.iter().map(|&n| Value::from(n)).collect())),
        ("dtype", dtype.into()),
    ])
}

/// The metadata map the server sends first. `-1` in a shape means any size.
pub fn metadata(info: &PolicyInfo) -> Value {
    let (io, spec) = (&info.io, &info.spec);
    let mut observation: Vec<(&str, Value)> =
        spec.cameras.iter().map(|c| (c.as_str(), shape_entry(&[-1, -1, 3], "uint8"))).collect();
    observation
        .push((STATE_KEY, shape_entry(&[io.history as i64, io.proprio_dim as i64], "float32")));
    let forms: Vec<&str> = match spec.instruction {
        InstructionMode::None => vec![],
        InstructionMode::Text => vec!["prompt"],
        _ => vec!["box", "image", "blank"],
    };
    let mut keys: Vec<(&str, Value)> = Vec::new();
    if spec.instruction == InstructionMode::Text {
        keys.push((
            PROMPT_KEY,
            map(vec![("shape", Value::Array(vec![])), ("dtype", "str".into())]),
        ));
    } else if spec.instruction != InstructionMode::None {
        keys.push((BOX_KEY, shape_entry(&[4], "float32")));
        keys.push((
            CAMERA_KEY,
            map(vec![("shape", Value::Array(vec![])), ("dtype", "str".into())]),
        ));
        keys.push((EXPAND_KEY, shape_entry(&[], "float32")));
        keys.push((IMAGE_KEY, shape_entry(&[-1, -1, 3], "uint8")));
        keys.push((IMAGE_BOX_KEY, shape_entry(&[4], "float32")));
        keys.push((
            BLANK_KEY,
            map(vec![("shape", Value::Array(vec![])), ("dtype", "bool".into())]),
        ));
    }
    let mut outputs =
        vec![Value::from("actions"), Value::from("instruction_box"), Value::from("server_timing")];
    if info.has_sigma {
        outputs.push("sigma".into());
    }
    if info.has_stage {
        outputs.push("stage".into());
    }
    let vip = map(vec![
        ("policy_io", msgpack::from_json(&serde_json::to_value(io).expect("PolicyIo serialises"))),
        (
            "data_spec",
            msgpack::from_json(&serde_json::to_value(spec).expect("DataSpec serialises")),
        ),
    ]);
    map(vec![
        ("protocol", PROTOCOL.into()),
        ("server", concat!("vip-serve ", env!("CARGO_PKG_VERSION")).into()),
        (
            "policy",
            map(vec![
                ("kind", info.kind.as_str().into()),
                ("stages", (info.stages as u64).into()),
                ("task", spec.task.as_deref().map_or(Value::Nil, Value::from)),
            ]),
        ),
        ("observation", map(observation)),
        ("cameras", Value::Array(spec.cameras.iter().map(|c| Value::from(c.as_str())).collect())),
        (
            "image_size",
            map(vec![
                ("height", (io.image_height as u64).into()),
                ("width", (io.image_width as u64).into()),
            ]),
        ),
        (
            "source_image_size",
            spec.source_size.map_or(Value::Nil, |(w, h)| {
                map(vec![("height", (h as u64).into()), ("width", (w as u64).into())])
            }),
        ),
        (
            "state",
            map(vec![
                (
                    "features",
                    Value::Array(spec.state_keys.iter().map(|k| Value::from(k.as_str())).collect()),
                ),
                ("history", (io.history as u64).into()),
                ("dim", (io.proprio_dim as u64).into()),
                ("current_only_shape", Value::Array(vec![(io.proprio_dim as u64).into()])),
            ]),
        ),
        (
            "instruction",
            map(vec![
                ("mode", spec.instruction.to_string().into()),
                ("forms", Value::Array(forms.into_iter().map(Value::from).collect())),
                (
                    "crop_camera",
                    spec.cameras.get(spec.crop_camera).map_or(Value::Nil, |c| c.as_str().into()),
                ),
                ("crop_expand", Value::F64(spec.crop_expand as f64)),
                ("keys", map(keys)),
            ]),
        ),
        (
            "action",
            map(vec![
                ("key", spec.action_key.as_str().into()),
                (
                    "shape",
                    Value::Array(vec![(io.chunk as u64).into(), (io.action_dim as u64).into()]),
                ),
                ("dtype", "float32".into()),
            ]),
        ),
        ("control_rate_hz", Value::F64(spec.fps)),
        ("outputs", Value::Array(outputs)),
        (
            "limits",
            map(vec![
                ("max_batch", (info.max_batch as u64).into()),
                ("max_message_bytes", (info.max_message_bytes as u64).into()),
            ]),
        ),
        ("vip", vip),
    ])
}

/// Reads [`PolicyInfo`] back from a metadata message (what [`crate::RemoteBackend`] does).
pub fn parse_metadata(bytes: &[u8]) -> Result<PolicyInfo> {
    let value =
        msgpack::decode(bytes).map_err(|e| ServeError::Protocol(format!("metadata: {e}")))?;
    let missing = |what: &str| {
        ServeError::Protocol(format!("metadata has no `{what}`; is this a vip-serve server?"))
    };
    let vip = get(&value, "vip").ok_or_else(|| missing("vip"))?;
    let io: PolicyIo = serde_json::from_value(msgpack::to_json(
        get(vip, "policy_io").ok_or_else(|| missing("vip.policy_io"))?,
    )?)
    .map_err(|e| ServeError::Protocol(format!("metadata vip.policy_io: {e}")))?;
    let spec: DataSpec = serde_json::from_value(msgpack::to_json(
        get(vip, "data_spec").ok_or_else(|| missing("vip.data_spec"))?,
    )?)
    .map_err(|e| ServeError::Protocol(format!("metadata vip.data_spec: {e}")))?;
    let kind = get(&value, "policy")
        .and_then(|p| get(p, "kind"))
        .and_then(text_of)
        .ok_or_else(|| missing("policy.kind"))?
        .to_string();
    let stages = get(&value, "policy")
        .and_then(|p| get(p, "stages"))
        .and_then(|v| v.as_u64())
        .ok_or_else(|| missing("policy.stages"))? as usize;
    let outputs: Vec<&str> = match get(&value, "outputs") {
        Some(ValueRef::Array(items)) => items.iter().filter_map(text_of).collect(),
        _ => Vec::new(),
    };
    let limit = |name: &str| {
        get(&value, "limits").and_then(|l| get(l, name)).and_then(|v| v.as_u64()).unwrap_or(0)
            as usize
    };
    Ok(PolicyInfo {
        kind,
        stages,
        io,
        spec,
        has_sigma: outputs.contains(&"sigma"),
        has_stage: outputs.contains(&"stage"),
        max_batch: limit("max_batch"),
        max_message_bytes: limit("max_message_bytes"),
    })
}

fn bad(msg: String) -> ServeError {
    ServeError::Request(msg)
}

fn image(value: &ValueRef, key: &str) -> Result<OwnedImage> {
    let array = NdArrayRef::parse(value)?
        .ok_or_else(|| bad(format!("`{key}` must be a NumPy uint8 array [height, width, 3]")))?;
    if array.dtype != DType::U8 {
        return Err(bad(format!(
            "`{key}` has dtype {}, expected uint8 [height, width, 3] (HWC, 0..255)",
            array.dtype.name()
        )));
    }
    match *array.shape() {
        [h, w, 3] if h > 0 && w > 0 && h.saturating_mul(w) <= MAX_IMAGE_PIXELS => {
            Ok(OwnedImage { rgb: array.data.to_vec(), width: w, height: h })
        }
        [h, w, 3] if h > 0 && w > 0 => Err(bad(format!(
            "`{key}` is {w} x {h} pixels, more than the {MAX_IMAGE_PIXELS} accepted; send the camera's frames (the server resizes them)"
        ))),
        _ => Err(bad(format!(
            "`{key}` has shape {:?}, expected [height, width, 3] (HWC)",
            array.shape()
        ))),
    }
}

/// Refuses NaN, infinities and values beyond [`MAX_ABS_INPUT`].
fn in_range(values: &[f32], key: &str) -> Result<()> {
    if values.iter().any(|v| !v.is_finite()) {
        return Err(bad(format!("`{key}` holds NaN or infinite values")));
    }
    match values.iter().position(|v| v.abs() > MAX_ABS_INPUT) {
        None => Ok(()),
        Some(i) => Err(bad(format!(
            "`{key}` holds {:e} (value {i}), beyond +-{MAX_ABS_INPUT:e}: out of range for any robot's units; check the units and scaling of what you send",
            values[i]
        ))),
    }
}

/// One box `[4]`, or one per camera `[cameras, 4]` when `cameras > 0`.
fn boxes(value: &ValueRef, key: &str, cameras: usize) -> Result<Vec<[f32; 4]>> {
    let (values, shape) = numbers_at_most(value, key, 4 * cameras.max(1))?;
    match shape.as_slice() {
        [4] => {}
        [n, 4] if *n == cameras && cameras > 0 => {}
        _ if cameras > 0 => return Err(bad(format!("`{key}` has shape {shape:?}, expected [4] (x1, y1, x2, y2 normalised) or [{cameras}, 4]"))),
        _ => return Err(bad(format!("`{key}` has shape {shape:?}, expected [4] (x1, y1, x2, y2 normalised)"))),
    }
    in_range(&values, key)?;
    Ok(values.chunks_exact(4).map(|b| [b[0], b[1], b[2], b[3]]).collect())
}

/// Parses and checks an observation message against the policy's shapes. Every mistake is
/// one line naming the key and what was expected. The message is decoded within
/// [`DecodeLimits::observation`], so what it may cost in memory follows from the policy's
/// shapes, not from what its headers claim.
pub fn parse_request(bytes: &[u8], io: &PolicyIo, spec: &DataSpec) -> Result<OwnedRunnerInput> {
    let value = msgpack::decode_with(bytes, &DecodeLimits::observation(io, spec))?;
    let ValueRef::Map(entries) = &value else {
        return Err(bad("the observation must be a map (a Python dict) of arrays".into()));
    };
    let mut cameras: Vec<Option<OwnedImage>> = vec![None; spec.cameras.len()];
    let (mut state, mut bbox, mut expand, mut instr_image, mut image_box, mut blank) =
        (None, None, None, None, None, false);
    let mut box_camera = None;
    let mut prompt = None;
    let text = spec.instruction == InstructionMode::Text;
    let allow_instruction = spec.instruction != InstructionMode::None;
    for (k, v) in entries {
        let key = text_of(k).ok_or_else(|| bad("observation keys must be strings".into()))?;
        if let Some(i) = spec.cameras.iter().position(|c| c == key) {
            cameras[i] = Some(image(v, key)?);
            continue;
        }
        match key {
            STATE_KEY => state = Some(numbers_at_most(v, key, io.history * io.proprio_dim)?),
            PROMPT_KEY if !text => {
                return Err(bad(format!(
                    "unknown key `{key}`: this policy is vision-instructed (mode {}); send the target as `{BOX_KEY}` or `{IMAGE_KEY}`, not words",
                    spec.instruction
                )));
            }
            PROMPT_KEY => {
                let words = text_of(v)
                    .ok_or_else(|| bad(format!("`{key}` must be a string (the task's words)")))?;
                if words.len() > MAX_PROMPT_BYTES {
                    return Err(bad(format!(
                        "`{key}` has {} bytes; at most {MAX_PROMPT_BYTES}",
                        words.len()
                    )));
                }
                prompt = Some(words.to_string());
            }
            BOX_KEY | CAMERA_KEY | EXPAND_KEY | IMAGE_KEY | IMAGE_BOX_KEY | BLANK_KEY if text => {
                return Err(bad(format!("`{key}`: this policy is text-instructed; send `{PROMPT_KEY}` (the task's words) instead")));
            }
            BOX_KEY | CAMERA_KEY | EXPAND_KEY | IMAGE_KEY | IMAGE_BOX_KEY | BLANK_KEY
                if !allow_instruction =>
            {
                return Err(bad(format!("`{key}`: this policy was trained without an instruction (mode none); send no instruction keys")));
            }
            BOX_KEY => bbox = Some(boxes(v, key, spec.cameras.len())?),
            CAMERA_KEY => {
                let name =
                    text_of(v).ok_or_else(|| bad(format!("`{key}` must be a camera name")))?;
                let index = spec.cameras.iter().position(|c| c == name);
                box_camera = Some(index.ok_or_else(|| {
                    bad(format!(
                        "`{key}`: unknown camera `{name}`; this policy takes {}",
                        spec.cameras.join(", ")
                    ))
                })?);
            }
            EXPAND_KEY => {
                let (values, _) = numbers_at_most(v, key, 1)?;
                match values.as_slice() {
                    [e] if e.is_finite() && *e > 0.0 && *e <= MAX_ABS_INPUT => expand = Some(*e),
                    _ => {
                        return Err(bad(format!(
                            "`{key}` must be one positive number (at most {MAX_ABS_INPUT:e})"
                        )))
                    }
                }
            }
            IMAGE_KEY => instr_image = Some(image(v, key)?),
            IMAGE_BOX_KEY => image_box = Some(boxes(v, key, 0)?[0]),
            BLANK_KEY => blank = matches!(v, ValueRef::Boolean(true)),
            _ if key.starts_with("observation.images.") => {
                return Err(bad(format!(
                    "unknown camera `{key}`; this policy takes {}",
                    spec.cameras.join(", ")
                )));
            }
            _ => {
                return Err(bad(format!(
                    "unknown key `{key}`; expected {}, `{STATE_KEY}` and an instruction (`{BOX_KEY}` or `{IMAGE_KEY}`)",
                    spec.cameras.join(", ")
                )));
            }
        }
    }
    let cameras = cameras
        .into_iter()
        .zip(&spec.cameras)
        .map(|(img, name)| {
            img.ok_or_else(|| bad(format!("missing camera `{name}` (uint8 [height, width, 3])")))
        })
        .collect::<Result<Vec<_>>>()?;
    let (values, shape) = state.ok_or_else(|| {
        bad(format!("missing `{STATE_KEY}` (float32 [{}, {}])", io.history, io.proprio_dim))
    })?;
    let proprio = match shape.as_slice() {
        [h, d] if *h == io.history && *d == io.proprio_dim => values,
        [d] if *d == io.proprio_dim => {
            values.iter().copied().cycle().take(io.history * io.proprio_dim).collect()
        }
        _ => {
            return Err(bad(format!(
                "`{STATE_KEY}` has shape {shape:?}, expected [{}, {}] (history, oldest first) or [{}] (current state only)",
                io.history, io.proprio_dim, io.proprio_dim
            )));
        }
    };
    in_range(&proprio, STATE_KEY)?;
    if text {
        let words = prompt.ok_or_else(|| {
            bad(format!(
                "missing `{PROMPT_KEY}`: this policy is text-instructed (a string naming the task)"
            ))
        })?;
        return Ok(OwnedRunnerInput {
            cameras,
            proprio,
            instruction: OwnedInstruction::Prompt(words),
        });
    }
    let given = [bbox.is_some(), instr_image.is_some(), blank].iter().filter(|&&b| b).count();
    if given > 1 {
        return Err(bad(format!(
            "give one instruction: `{BOX_KEY}`, `{IMAGE_KEY}` or `{BLANK_KEY}`"
        )));
    }
    let instruction = if let Some(given) = bbox {
        let expand = expand.unwrap_or(spec.crop_expand);
        if given.len() == 1 {
            let b = given[0];
            if !box_is_visible(&b) {
                return Err(bad(format!(
                    "`{BOX_KEY}` {b:?} is not a visible box (x1 < x2, y1 < y2, all >= 0)"
                )));
            }
            OwnedInstruction::Crop {
                camera: box_camera.unwrap_or(spec.crop_camera),
                bbox: b,
                expand,
            }
        } else {
            if box_camera.is_some() {
                return Err(bad(format!("`{CAMERA_KEY}` goes with a [4] box; a [cameras, 4] box names its camera by row")));
            }
            let (camera, b) = choose_crop(&given, spec.crop_camera)
                .ok_or_else(|| bad(format!("`{BOX_KEY}`: the target is visible in no camera (every row has -1 or an empty box)")))?;
            OwnedInstruction::Crop { camera, bbox: b, expand }
        }
    } else if let Some(image) = instr_image {
        OwnedInstruction::Image { image, bbox: image_box.unwrap_or([0.0, 0.0, 1.0, 1.0]) }
    } else if blank || !allow_instruction {
        OwnedInstruction::Blank
    } else {
        return Err(bad(format!(
            "missing instruction: send `{BOX_KEY}` (target box on `{}`), `{IMAGE_KEY}`, or `{BLANK_KEY}`: true",
            spec.cameras.get(spec.crop_camera).map_or("?", String::as_str)
        )));
    };
    Ok(OwnedRunnerInput { cameras, proprio, instruction })
}

/// Server-side timing of one reply, in milliseconds (openpi's `server_timing`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ServerTiming {
    /// Time in the policy's forward pass (shared by the batch).
    pub infer_ms: f64,
    /// Time the request waited in the batch queue.
    pub queue_ms: f64,
    /// Requests answered by the same forward pass.
    pub batch_size: usize,
    /// Receive-to-sent time of this connection's previous request.
    pub prev_total_ms: Option<f64>,
}

/// The action map of one reply: `actions` float32 `[chunk, action_dim]` in robot units,
/// `instruction_box` float32 `[4]`, `sigma` float32 `[chunk]` and `stage` (int) when the
/// policy has them, and `server_timing`.
pub fn encode_reply(out: &RunnerOutput, io: &PolicyIo, timing: &ServerTiming) -> Vec<u8> {
    let mut entries = vec![
        ("actions", f32_array(&[io.chunk, io.action_dim], &out.actions)),
        ("instruction_box", f32_array(&[4], &out.instruction_box)),
    ];
    if let Some(sigma) = &out.sigma {
        entries.push(("sigma", f32_array(&[sigma.len()], sigma)));
    }
    if let Some(stage) = out.stage {
        entries.push(("stage", (stage as u64).into()));
    }
    let mut t = vec![
        ("infer_ms", Value::F64(timing.infer_ms)),
        ("queue_ms", Value::F64(timing.queue_ms)),
        ("batch_size", (timing.batch_size as u64).into()),
    ];
    if let Some(prev) = timing.prev_total_ms {
        t.push(("prev_total_ms", Value::F64(prev)));
    }
    entries.push(("server_timing", map(t)));
    msgpack::encode(&map(entries))
}

/// Reads a reply back (what [`crate::RemoteBackend`] does).
pub fn parse_reply(bytes: &[u8], io: &PolicyIo) -> Result<(RunnerOutput, ServerTiming)> {
    let value = msgpack::decode(bytes).map_err(|e| ServeError::Protocol(format!("reply: {e}")))?;
    let proto = |m: String| ServeError::Protocol(format!("reply: {m}"));
    let floats = |key: &str| -> Result<Option<Vec<f32>>> {
        get(&value, key)
            .map(|v| numbers(v, key).map(|(vals, _)| vals).map_err(|e| proto(e.to_string())))
            .transpose()
    };
    let actions = floats("actions")?.ok_or_else(|| proto("no `actions`".into()))?;
    if actions.len() != io.chunk * io.action_dim {
        return Err(proto(format!(
            "`actions` has {} values, expected {} x {}",
            actions.len(),
            io.chunk,
            io.action_dim
        )));
    }
    let b = floats("instruction_box")?.unwrap_or_else(|| vec![0.0; 4]);
    if b.len() != 4 {
        return Err(proto("`instruction_box` is not 4 numbers".into()));
    }
    let stage = get(&value, "stage")
        .map(|v| {
            v.as_u64().map(|s| s as usize).ok_or_else(|| proto("`stage` is not an index".into()))
        })
        .transpose()?;
    let timing = get(&value, "server_timing").map_or_else(ServerTiming::default, |t| {
        let num = |k: &str| get(t, k).and_then(msgpack::number);
        ServerTiming {
            infer_ms: num("infer_ms").unwrap_or(0.0),
            queue_ms: num("queue_ms").unwrap_or(0.0),
            batch_size: get(t, "batch_size").and_then(|v| v.as_u64()).unwrap_or(1) as usize,
            prev_total_ms: num("prev_total_ms"),
        }
    });
    Ok((
        RunnerOutput {
            actions,
            sigma: floats("sigma")?,
            stage,
            instruction_box: [b[0], b[1], b[2], b[3]],
        },
        timing,
    ))
}

fn camera_value(image: ImageRef) -> Value {
    u8_array(&[image.height, image.width, 3], image.rgb)
}

/// Encodes a [`RunnerInput`] as an observation message, so that the server feeds the policy
/// exactly what a local runner would. A crop of one of the cameras is sent as a box with its
/// camera (the server crops); a crop of any other image is made here and sent as an image with its box.
pub fn encode_request(input: &RunnerInput, io: &PolicyIo, spec: &DataSpec) -> Result<Vec<u8>> {
    if input.cameras.len() != spec.cameras.len() {
        return Err(ServeError::Request(format!(
            "{} camera images given, the policy takes {}",
            input.cameras.len(),
            spec.cameras.len()
        )));
    }
    let mut entries: Vec<(&str, Value)> = spec
        .cameras
        .iter()
        .zip(&input.cameras)
        .map(|(name, img)| (name.as_str(), camera_value(*img)))
        .collect();
    if input.proprio.len() != io.history * io.proprio_dim {
        return Err(ServeError::Request(format!(
            "proprioception has {} values, the policy takes {}",
            input.proprio.len(),
            io.history * io.proprio_dim
        )));
    }
    entries.push((STATE_KEY, f32_array(&[io.history, io.proprio_dim], &input.proprio)));
    match input.instruction {
        InstructionInput::Crop { image, bbox, expand } => {
            let same = |s: &ImageRef| {
                s.width == image.width
                    && s.height == image.height
                    && (std::ptr::eq(s.rgb, image.rgb) || s.rgb == image.rgb)
            };
            // The crop camera first, so identical frames on two cameras still name the usual one.
            let source = std::iter::once(spec.crop_camera)
                .chain(0..input.cameras.len())
                .find(|&i| input.cameras.get(i).is_some_and(same));
            if let Some(camera) = source {
                entries.push((BOX_KEY, f32_array(&[4], &bbox)));
                entries.push((CAMERA_KEY, Value::from(spec.cameras[camera].as_str())));
                entries.push((EXPAND_KEY, f32_array(&[], &[expand])));
            } else {
                let b = expand_box(bbox, expand);
                let crop = crop_resize(image, b, io.instruction_width, io.instruction_height);
                entries.push((
                    IMAGE_KEY,
                    u8_array(&[io.instruction_height, io.instruction_width, 3], &crop),
                ));
                entries.push((IMAGE_BOX_KEY, f32_array(&[4], &b)));
            }
        }
        InstructionInput::Image { image, bbox } => {
            entries.push((IMAGE_KEY, camera_value(image)));
            entries.push((IMAGE_BOX_KEY, f32_array(&[4], &bbox)));
        }
        InstructionInput::Blank if spec.instruction == InstructionMode::None => {}
        InstructionInput::Blank => entries.push((BLANK_KEY, Value::Boolean(true))),
        InstructionInput::Prompt(words) => entries.push((PROMPT_KEY, Value::from(words))),
        InstructionInput::Text(_) => {
            return Err(ServeError::Request(
                "a sentence embedding cannot be sent: send the prompt's words".into(),
            ))
        }
    }
    Ok(msgpack::encode(&map(entries)))
}
