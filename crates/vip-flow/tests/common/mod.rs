//! What the ONNX tests share: their fixtures and the ONNX Runtime library they need.

use std::path::{Path, PathBuf};

/// `tests/fixtures/<name>`.
pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

/// The ONNX Runtime library, failing the test with the fix when it is not installed.
pub fn ort_library() -> PathBuf {
    let lib = vip_flow::onnx::default_library();
    assert!(
        lib.is_file(),
        "ONNX Runtime missing at {}: run `make setup-onnx` or set ORT_DYLIB_PATH",
        lib.display()
    );
    lib
}
