//! A user-supplied point tracker in ONNX (e.g. CoTracker3 exported by the user), run with
//! ONNX Runtime loaded at run time (crate `ort`, `load-dynamic`; nothing is downloaded).
//!
//! Export contract (checked when the model is loaded):
//! - input `video`: float32 `[1, T, 3, H, W]`, RGB in 0..255;
//! - input `queries`: float32 `[1, N, 3]`, rows `(t, x, y)` in pixels;
//! - output `tracks`: float32 `[1, T, N, 2]`, `(x, y)` in pixels;
//! - output `visibility`: `[1, T, N]`, float (> 0.5 = visible) or bool.
//!
//! The runtime library comes from PyPI's `onnxruntime` wheel (`onnxruntime/capi/libonnxruntime.so.*`,
//! version 1.24 or later); point `ORT_DYLIB_PATH` at it or pass its path.

use std::path::Path;

use std::sync::OnceLock;

use ort::environment::Environment;
use ort::session::Session;
use ort::value::{Tensor, ValueType};

use crate::tracker::{Clip, Query, Tracker, Tracks};
use crate::{FlowError, Result};

/// The ONNX tracker.
pub struct OnnxTracker {
    session: Session,
    name: String,
}

fn err(e: impl std::fmt::Display) -> FlowError {
    FlowError::Usage(format!("onnx tracker: {e}"))
}

static ENVIRONMENT: OnceLock<Environment> = OnceLock::new();

/// Where ONNX Runtime is looked for: `ORT_DYLIB_PATH`, else what `make setup-onnx` fetched
/// into this checkout (`third_party/onnxruntime/lib/libonnxruntime.so`).
pub fn default_library() -> std::path::PathBuf {
    std::env::var_os("ORT_DYLIB_PATH").map(std::path::PathBuf::from).unwrap_or_else(|| {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../third_party/onnxruntime/lib/libonnxruntime.so")
    })
}

/// ONNX Runtime loaded from `library`, once per process.
pub fn runtime(library: &Path) -> Result<Environment> {
    if let Some(env) = ENVIRONMENT.get() {
        return Ok(env.clone());
    }
    if !library.is_file() {
        return Err(FlowError::Usage(format!(
            "ONNX Runtime library {} not found: set ORT_DYLIB_PATH to libonnxruntime.so (from PyPI's onnxruntime wheel, onnxruntime/capi/)",
            library.display()
        )));
    }
    let env = ort::init_from(library).map_err(err)?.build().map_err(err)?;
    Ok(ENVIRONMENT.get_or_init(|| env).clone())
}

impl OnnxTracker {
    /// Loads `model` with the runtime at `library` and checks its inputs and outputs against
    /// the export contract.
    pub fn load(library: &Path, model: &Path) -> Result<Self> {
        if !model.is_file() {
            return Err(FlowError::Usage(format!("ONNX model {} not found", model.display())));
        }
        let env = runtime(library)?;
        let session =
            Session::builder(&env).map_err(err)?.commit_from_file(model).map_err(|e| {
                FlowError::Usage(format!("{}: not a loadable ONNX model ({e})", model.display()))
            })?;
        let want_in = [("video", 5usize), ("queries", 3)];
        let want_out = [("tracks", 4usize), ("visibility", 3)];
        let describe = |outlets: &[ort::value::Outlet]| {
            outlets
                .iter()
                .map(|o| format!("{} {:?}", o.name(), o.dtype().tensor_shape()))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let check = |outlets: &[ort::value::Outlet],
                     want: &[(&str, usize)],
                     what: &str|
         -> Result<()> {
            for (name, rank) in want {
                let o = outlets.iter().find(|o| o.name() == *name).ok_or_else(|| {
                    FlowError::Usage(format!("{}: {what} '{name}' missing (has {}); see the export contract in `vip flows --help`", model.display(), describe(outlets)))
                })?;
                let ok =
                    matches!(o.dtype(), ValueType::Tensor { shape, .. } if shape.len() == *rank);
                if !ok {
                    return Err(FlowError::Usage(format!(
                        "{}: {what} '{name}' should be a rank-{rank} tensor, is {:?}",
                        model.display(),
                        o.dtype()
                    )));
                }
            }
            Ok(())
        };
        check(session.inputs(), &want_in, "input")?;
        check(session.outputs(), &want_out, "output")?;
        Ok(Self {
            session,
            name: format!(
                "onnx:{}",
                model.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
            ),
        })
    }
}

impl Tracker for OnnxTracker {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn track(&mut self, clip: &Clip, queries: &[Query]) -> Result<Tracks> {
        let (t, w, h) = (clip.frames.len(), clip.width, clip.height);
        let mut video = vec![0f32; t * 3 * h * w];
        for (f, frame) in clip.frames.iter().enumerate() {
            for (i, px) in frame.chunks_exact(3).enumerate() {
                for c in 0..3 {
                    video[((f * 3 + c) * h * w) + i] = px[c] as f32;
                }
            }
        }
        let q: Vec<f32> = queries.iter().flat_map(|q| [q.t as f32, q.x, q.y]).collect();
        let n = queries.len();
        let video = Tensor::from_array(([1usize, t, 3, h, w], video)).map_err(err)?;
        let qt = Tensor::from_array(([1usize, n, 3], q)).map_err(err)?;
        let outputs =
            self.session.run(ort::inputs!["video" => video, "queries" => qt]).map_err(err)?;
        let (shape, tracks) = outputs["tracks"].try_extract_tensor::<f32>().map_err(err)?;
        if shape.iter().copied().collect::<Vec<i64>>() != [1, t as i64, n as i64, 2] {
            return Err(err(format!("'tracks' has shape {shape:?}, expected [1, {t}, {n}, 2]")));
        }
        let vis: Vec<bool> = match outputs["visibility"].try_extract_tensor::<f32>() {
            Ok((_, v)) => v.iter().map(|&x| x > 0.5).collect(),
            Err(_) => outputs["visibility"].try_extract_tensor::<bool>().map_err(err)?.1.to_vec(),
        };
        if vis.len() != t * n {
            return Err(err(format!("'visibility' has {} values, expected {}", vis.len(), t * n)));
        }
        let mut out = Tracks::new(t, n);
        for f in 0..t {
            for (p, q) in queries.iter().enumerate().take(n) {
                let k = f * n + p;
                out.set(f, p, (tracks[2 * k], tracks[2 * k + 1]), vis[k] && f >= q.t);
            }
        }
        Ok(out)
    }
}
