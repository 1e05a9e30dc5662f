//! `meta/info.json` of a LeRobot v3.0 dataset, and the feature specs it holds.

use std::path::Path;

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::{Map, Value};

use crate::error::{DataError, Result};

/// The layout version we read and write.
pub const CODEBASE_VERSION: &str = "v3.0";
/// Default file-path template of data parquet files.
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// Default file-path template of videos.
pub const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
/// Path of the episodes metadata files (chunk/file templated like data).
pub const EPISODES_PATH: &str =
    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// LeRobot's default: files per chunk folder.
pub const DEFAULT_CHUNK_SIZE: usize = 1000;
/// LeRobot's default: largest data parquet file before starting a new one (MB).
pub const DEFAULT_DATA_FILE_MB: usize = 100;
/// LeRobot's default: largest video file before starting a new one (MB).
pub const DEFAULT_VIDEO_FILE_MB: usize = 200;

/// One feature: dtype (`float32`, `int64`, `bool`, `string`, `video`, `image`, ...), shape and
/// dimension names, plus whatever else the file carried (kept on rewrite).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureSpec {
    /// Element type.
    pub dtype: String,
    /// Shape of one frame's value (`[1]` for scalars, `[H, W, 3]` for cameras).
    pub shape: Vec<usize>,
    /// Dimension names (list, dict or null).
    #[serde(default)]
    pub names: Value,
    /// Any other keys (e.g. `info` of videos).
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

impl FeatureSpec {
    /// A float32 vector feature with named dimensions.
    pub fn vector(names: &[&str]) -> Self {
        Self {
            dtype: "float32".into(),
            shape: vec![names.len()],
            names: Value::from(names.to_vec()),
            extra: Map::new(),
        }
    }

    /// A scalar feature of `dtype`.
    pub fn scalar(dtype: &str) -> Self {
        Self { dtype: dtype.into(), shape: vec![1], names: Value::Null, extra: Map::new() }
    }

    /// A camera stored as video (`[H, W, 3]`) with LeRobot's `info` block.
    pub fn video(height: usize, width: usize, fps: u32, codec: &str) -> Self {
        let mut extra = Map::new();
        extra.insert(
            "info".into(),
            serde_json::json!({
                "video.height": height, "video.width": width, "video.codec": codec,
                "video.pix_fmt": "yuv420p", "video.is_depth_map": false, "video.fps": fps,
                "video.channels": 3, "has_audio": false
            }),
        );
        Self {
            dtype: "video".into(),
            shape: vec![height, width, 3],
            names: serde_json::json!(["height", "width", "channels"]),
            extra,
        }
    }

    /// A camera stored as PNG bytes in the parquet (`[H, W, 3]`).
    pub fn image(height: usize, width: usize) -> Self {
        Self {
            dtype: "image".into(),
            shape: vec![height, width, 3],
            names: serde_json::json!(["height", "width", "channels"]),
            extra: Map::new(),
        }
    }

    /// Is this a camera (video or image)?
    pub fn is_camera(&self) -> bool {
        self.dtype == "video" || self.dtype == "image"
    }

    /// Number of scalar elements per frame.
    pub fn numel(&self) -> usize {
        self.shape.iter().product::<usize>().max(1)
    }
}

/// Ordered feature map, serialised as a JSON object in file order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Features(pub Vec<(String, FeatureSpec)>);

impl Features {
    /// The spec of `name`.
    pub fn get(&self, name: &str) -> Option<&FeatureSpec> {
        self.0.iter().find(|(n, _)| n == name).map(|(_, f)| f)
    }

    /// Adds or replaces a feature.
    pub fn insert(&mut self, name: &str, spec: FeatureSpec) {
        match self.0.iter_mut().find(|(n, _)| n == name) {
            Some(slot) => slot.1 = spec,
            None => self.0.push((name.to_string(), spec)),
        }
    }

    /// Camera features (video or image), in order.
    pub fn cameras(&self) -> impl Iterator<Item = (&str, &FeatureSpec)> {
        self.0.iter().filter(|(_, f)| f.is_camera()).map(|(n, f)| (n.as_str(), f))
    }

    /// Iterates over (name, spec).
    pub fn iter(&self) -> impl Iterator<Item = (&str, &FeatureSpec)> {
        self.0.iter().map(|(n, f)| (n.as_str(), f))
    }
}

impl Serialize for Features {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<'de> Deserialize<'de> for Features {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let map = Map::<String, Value>::deserialize(d)?;
        let mut out = Vec::with_capacity(map.len());
        for (k, v) in map {
            let spec: FeatureSpec = serde_json::from_value(v)
                .map_err(|e| serde::de::Error::custom(format!("feature '{k}': {e}")))?;
            out.push((k, spec));
        }
        Ok(Features(out))
    }
}

/// `meta/info.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetInfo {
    /// Layout version; "v3.0".
    pub codebase_version: String,
    /// Robot name (free text).
    #[serde(default)]
    pub robot_type: Option<String>,
    /// Episodes in the dataset.
    pub total_episodes: usize,
    /// Frames in the dataset.
    pub total_frames: usize,
    /// Distinct task strings.
    pub total_tasks: usize,
    /// Files per chunk folder.
    #[serde(default = "default_chunks")]
    pub chunks_size: usize,
    /// Size at which a data file is closed (MB).
    #[serde(default = "default_data_mb")]
    pub data_files_size_in_mb: usize,
    /// Size at which a video file is closed (MB).
    #[serde(default = "default_video_mb")]
    pub video_files_size_in_mb: usize,
    /// Frames per second.
    pub fps: u32,
    /// Named splits, e.g. `{"train": "0:100"}`.
    #[serde(default)]
    pub splits: Map<String, Value>,
    /// Template of data file paths.
    pub data_path: String,
    /// Template of video file paths (null without videos).
    #[serde(default)]
    pub video_path: Option<String>,
    /// The features.
    pub features: Features,
    /// Any other keys (kept on read, written back; `vip collect` adds `vip_task`).
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// Key of `meta/info.json` naming the simulator task a dataset was collected for.
pub const SIM_TASK_KEY: &str = "vip_task";

fn default_chunks() -> usize {
    DEFAULT_CHUNK_SIZE
}
fn default_data_mb() -> usize {
    DEFAULT_DATA_FILE_MB
}
fn default_video_mb() -> usize {
    DEFAULT_VIDEO_FILE_MB
}

impl DatasetInfo {
    /// Reads `root/meta/info.json`, refusing layouts other than v3.0.
    pub fn load(root: &Path) -> Result<Self> {
        let path = root.join("meta/info.json");
        let text = std::fs::read_to_string(&path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                DataError::invalid(&path, "not found: is this a LeRobot dataset folder?")
            } else {
                DataError::io(&path, e)
            }
        })?;
        let raw: Value = serde_json::from_str(&text)
            .map_err(|e| DataError::invalid(&path, format!("not valid JSON: {e}")))?;
        let version =
            raw.get("codebase_version").and_then(Value::as_str).unwrap_or("unknown").to_string();
        if version != CODEBASE_VERSION {
            return Err(DataError::UnsupportedVersion { path: root.to_path_buf(), version });
        }
        let info: DatasetInfo =
            serde_json::from_value(raw).map_err(|e| DataError::invalid(&path, e.to_string()))?;
        if info.fps == 0 {
            return Err(DataError::invalid(&path, "fps must be positive"));
        }
        Ok(info)
    }

    /// Path of a data file relative to the root.
    pub fn data_file(&self, chunk: usize, file: usize) -> String {
        fill_template(&self.data_path, "", chunk, file)
    }

    /// Path of a video file relative to the root.
    pub fn video_file(&self, key: &str, chunk: usize, file: usize) -> Option<String> {
        self.video_path.as_ref().map(|t| fill_template(t, key, chunk, file))
    }
}

/// Fills LeRobot's Python-format templates (`{chunk_index:03d}`, `{file_index:03d}`, `{video_key}`).
pub fn fill_template(template: &str, video_key: &str, chunk: usize, file: usize) -> String {
    let mut out = template.replace("{video_key}", video_key);
    for (name, value) in [("chunk_index", chunk), ("file_index", file)] {
        while let Some(start) = out.find(&format!("{{{name}")) {
            let Some(len) = out[start..].find('}') else { break };
            let spec = &out[start + 1..start + len];
            let width: usize = spec
                .split_once(":0")
                .and_then(|(_, w)| w.trim_end_matches('d').parse().ok())
                .unwrap_or(0);
            out.replace_range(start..start + len + 1, &format!("{value:0width$}"));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_are_filled_like_python_format() {
        assert_eq!(fill_template(DATA_PATH, "", 0, 7), "data/chunk-000/file-007.parquet");
        assert_eq!(
            fill_template(VIDEO_PATH, "observation.images.front", 12, 3),
            "videos/observation.images.front/chunk-012/file-003.mp4"
        );
        assert_eq!(fill_template("x/{chunk_index}/{file_index}", "", 4, 5), "x/4/5");
    }

    #[test]
    fn features_keep_their_order() {
        let mut f = Features::default();
        f.insert("b", FeatureSpec::scalar("int64"));
        f.insert("a", FeatureSpec::vector(&["x", "y"]));
        let json = serde_json::to_string(&f).unwrap();
        assert!(json.find("\"b\"").unwrap() < json.find("\"a\"").unwrap());
        let back: Features = serde_json::from_str(&json).unwrap();
        assert_eq!(back, f);
    }
}
