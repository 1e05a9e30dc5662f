//! Rewriting a dataset's `meta/` JSON in place, for the tests that break it on purpose: this
//! crate's `tests/hostile.rs` and the `vip` crate's `tests/hostile_data.rs` (the same cases
//! through the binary), which includes this file.

use std::path::Path;

/// Rewrites `meta/<file>` of the dataset at `root` with `edit` applied to its JSON.
pub fn edit_meta(root: &Path, file: &str, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = root.join("meta").join(file);
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

/// A `data_path` asking for a 999,999,999-digit chunk index: readers must refuse the width
/// before formatting anything with it.
pub const HUGE_WIDTH_DATA_PATH: &str =
    "data/chunk-{chunk_index:0999999999d}/file-{file_index:03d}.parquet";
