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
/// Widest number a path template may ask for (`{chunk_index:032d}`): formatting a width read
/// from a file would otherwise allocate whatever it says.
pub const MAX_TEMPLATE_WIDTH: usize = 32;
/// Largest camera side (pixels) `meta/info.json` may declare.
pub const MAX_CAMERA_SIDE: usize = 8192;
/// Most values per frame a non-camera feature may declare.
pub const MAX_FEATURE_VALUES: usize = 1 << 20;
/// Largest `meta/info.json` read (bytes); real ones are a few kB.
pub const MAX_INFO_BYTES: u64 = 16 << 20;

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

    /// Number of scalar elements per frame (saturating: [`DatasetInfo::load`] refuses
    /// shapes above [`MAX_FEATURE_VALUES`]).
    pub fn numel(&self) -> usize {
        self.shape.iter().fold(1usize, |n, &d| n.saturating_mul(d)).max(1)
    }

    /// `(width, height)` of a camera shaped `[height, width, 3]`; `None` for other shapes.
    pub fn camera_size(&self) -> Option<(usize, usize)> {
        match self.shape.as_slice() {
            [h, w, 3] => Some((*w, *h)),
            _ => None,
        }
    }

    /// Why this feature's shape cannot be read, if it cannot: a camera must be
    /// `[height, width, 3]` with both sides in 1..=[`MAX_CAMERA_SIDE`]; any other feature
    /// holds at most [`MAX_FEATURE_VALUES`] values per frame.
    pub fn shape_problem(&self) -> Option<String> {
        if self.is_camera() {
            let sides_ok = |(w, h): (usize, usize)| {
                (1..=MAX_CAMERA_SIDE).contains(&w) && (1..=MAX_CAMERA_SIDE).contains(&h)
            };
            if self.camera_size().is_some_and(sides_ok) {
                return None;
            }
            return Some(format!(
                "shape {:?} is not a camera's: a {} feature's shape must be [height, width, 3] with height and width in 1..={MAX_CAMERA_SIDE}",
                self.shape, self.dtype
            ));
        }
        let values = self.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
        match values {
            Some(n) if n <= MAX_FEATURE_VALUES => None,
            _ => Some(format!(
                "shape {:?} holds more than {MAX_FEATURE_VALUES} values per frame",
                self.shape
            )),
        }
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
/// Key of `meta/info.json` holding the settings `vip collect` wrote the dataset with (and the
/// seeds whose expert failed), so the same command run again finds its work done.
pub const COLLECT_KEY: &str = "vip_collect";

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
    /// Reads `root/meta/info.json`, refusing layouts other than v3.0 and anything a reader
    /// could not use safely ([`DatasetInfo::validate`]).
    pub fn load(root: &Path) -> Result<Self> {
        let path = root.join("meta/info.json");
        let text = crate::error::read_text(&path, MAX_INFO_BYTES).map_err(|e| match e {
            DataError::Io { error, .. } if error.kind() == std::io::ErrorKind::NotFound => {
                DataError::invalid(&path, "not found: is this a LeRobot dataset folder?")
            }
            other => other,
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
        info.validate().map_err(|msg| DataError::invalid(&path, msg))?;
        Ok(info)
    }

    /// What a reader relies on before building anything from these values: a positive fps,
    /// path templates with known placeholders and small widths, camera shapes
    /// `[height, width, 3]` of sensible sizes, and feature shapes of bounded size.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.fps == 0 {
            return Err("fps must be positive".into());
        }
        check_template(&self.data_path, "data_path", &["chunk_index", "file_index"], DATA_PATH)?;
        if let Some(t) = &self.video_path {
            check_template(
                t,
                "video_path",
                &["video_key", "chunk_index", "file_index"],
                VIDEO_PATH,
            )?;
        }
        for (name, spec) in self.features.iter() {
            if let Some(p) = spec.shape_problem() {
                return Err(format!("feature '{name}': {p}"));
            }
        }
        Ok(())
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

/// One piece of a path template: literal text or a `{name}` / `{name:0Nd}` placeholder.
enum Piece<'a> {
    Text(&'a str),
    Field {
        /// The whole placeholder, braces included.
        raw: &'a str,
        name: &'a str,
        /// Width and whether it pads with zeros, or why the format spec is not one vip reads.
        width: std::result::Result<(usize, bool), String>,
    },
}

/// Splits a template into text and placeholders (never fails: [`check_template`] judges).
fn pieces(template: &str) -> Vec<Piece<'_>> {
    let mut out = Vec::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        let Some(len) = rest[open..].find('}') else { break };
        if open > 0 {
            out.push(Piece::Text(&rest[..open]));
        }
        let raw = &rest[open..open + len + 1];
        let inner = &raw[1..raw.len() - 1];
        let (name, spec) = inner.split_once(':').unwrap_or((inner, ""));
        out.push(Piece::Field { raw, name, width: parse_width(spec) });
        rest = &rest[open + len + 1..];
    }
    if !rest.is_empty() {
        out.push(Piece::Text(rest));
    }
    out
}

/// Width (and zero padding) of a Python integer format spec as LeRobot writes them: ``,
/// `d`, `03d`, `3`.
fn parse_width(spec: &str) -> std::result::Result<(usize, bool), String> {
    let digits = spec.strip_suffix('d').unwrap_or(spec);
    if !digits.bytes().all(|b| b.is_ascii_digit()) {
        return Err(format!("format ':{}' is not an integer format like ':03d'", shorten(spec)));
    }
    let zero = digits.starts_with('0');
    match digits.trim_start_matches('0') {
        "" => Ok((0, zero)),
        w if w.len() > 3 => Err(format!("width {} is above {MAX_TEMPLATE_WIDTH}", shorten(w))),
        w => {
            let n: usize = w.parse().map_err(|_| format!("width {w} is not a number"))?;
            if n > MAX_TEMPLATE_WIDTH {
                Err(format!("width {n} is above {MAX_TEMPLATE_WIDTH}"))
            } else {
                Ok((n, zero))
            }
        }
    }
}

/// Refuses a path template vip could not fill safely: unknown placeholders, widths above
/// [`MAX_TEMPLATE_WIDTH`], an unclosed `{`, absolute paths or `..`. The message names the
/// field and what is allowed.
pub fn check_template(
    template: &str,
    field: &str,
    allowed: &[&str],
    example: &str,
) -> std::result::Result<(), String> {
    let names = allowed.iter().map(|a| format!("{{{a}}}")).collect::<Vec<_>>().join(", ");
    let refuse = |what: String| {
        Err(format!(
            "{field} \"{}\": {what}; allowed are {names} with widths up to {MAX_TEMPLATE_WIDTH} (e.g. \"{example}\")",
            shorten(template)
        ))
    };
    for piece in pieces(template) {
        match piece {
            Piece::Text(t) if t.contains('{') => return refuse("unclosed '{'".into()),
            Piece::Text(_) => {}
            Piece::Field { raw, name, width } => {
                if !allowed.contains(&name) {
                    return refuse(format!("unknown placeholder {}", shorten(raw)));
                }
                if let Err(e) = width {
                    return refuse(format!("placeholder {}: {e}", shorten(raw)));
                }
                if name == "video_key" && raw != "{video_key}" {
                    return refuse("{video_key} takes no format".into());
                }
            }
        }
    }
    let path = Path::new(template);
    if path.is_absolute() || path.components().any(|c| c == std::path::Component::ParentDir) {
        return refuse("a path inside the dataset folder is needed (relative, no '..')".into());
    }
    Ok(())
}

/// At most 80 characters of `s`, for messages about text read from a file.
fn shorten(s: &str) -> String {
    match s.char_indices().nth(80) {
        Some((i, _)) => format!("{}…", &s[..i]),
        None => s.to_string(),
    }
}

/// Fills LeRobot's Python-format templates (`{chunk_index:03d}`, `{file_index:03d}`,
/// `{video_key}`) in one pass: the key is not re-read as a template, placeholders other
/// than these, or wider than [`MAX_TEMPLATE_WIDTH`], stay as they are (templates
/// from files are refused beforehand by [`check_template`]).
pub fn fill_template(template: &str, video_key: &str, chunk: usize, file: usize) -> String {
    let mut out = String::with_capacity(template.len() + video_key.len() + 8);
    for piece in pieces(template) {
        match piece {
            Piece::Text(t) => out.push_str(t),
            Piece::Field { name: "video_key", .. } => out.push_str(video_key),
            Piece::Field { name, width: Ok((width, zero)), .. }
                if name == "chunk_index" || name == "file_index" =>
            {
                let value = if name == "chunk_index" { chunk } else { file };
                if zero {
                    out.push_str(&format!("{value:0width$}"));
                } else {
                    out.push_str(&format!("{value:width$}"));
                }
            }
            Piece::Field { raw, .. } => out.push_str(raw),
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
        assert_eq!(fill_template("{chunk_index:3}-{file_index:d}", "", 4, 5), "  4-5");
    }

    #[test]
    fn huge_widths_and_unknown_placeholders_are_refused_and_never_filled() {
        let allowed = ["chunk_index", "file_index"];
        let bad = "data/chunk-{chunk_index:0999999999d}/file-{file_index:03d}.parquet";
        let e = check_template(bad, "data_path", &allowed, DATA_PATH).unwrap_err();
        assert!(
            e.contains("data_path") && e.contains("above 32") && e.contains("{chunk_index}"),
            "{e}"
        );
        // Filling never allocates what the file says: a refused placeholder stays as it is.
        assert_eq!(
            fill_template(bad, "", 1, 2),
            "data/chunk-{chunk_index:0999999999d}/file-002.parquet"
        );
        assert_eq!(fill_template("{chunk_index:099d}", "", 1, 2), "{chunk_index:099d}");
        assert_eq!(fill_template("{chunk_index:032d}", "", 1, 2).len(), 32);
        let e =
            check_template("data/{episode}.parquet", "data_path", &allowed, DATA_PATH).unwrap_err();
        assert!(e.contains("unknown placeholder {episode}"), "{e}");
        for t in [
            "data/{chunk_index:x3}.parquet",
            "data/{chunk_index",
            "/etc/{file_index}",
            "../{file_index}",
        ] {
            assert!(check_template(t, "data_path", &allowed, DATA_PATH).is_err(), "{t}");
        }
        assert!(check_template(DATA_PATH, "data_path", &allowed, DATA_PATH).is_ok());
        let video = ["video_key", "chunk_index", "file_index"];
        assert!(check_template(VIDEO_PATH, "video_path", &video, VIDEO_PATH).is_ok());
        // A key is put in as it is, not read again as a template.
        assert_eq!(
            fill_template("{video_key}/{file_index}", "{chunk_index:0999d}", 1, 2),
            "{chunk_index:0999d}/2"
        );
    }

    #[test]
    fn camera_shapes_must_be_height_width_3() {
        assert_eq!(FeatureSpec::video(32, 48, 30, "h264").shape_problem(), None);
        assert_eq!(FeatureSpec::image(32, 48).camera_size(), Some((48, 32)));
        for shape in
            [vec![], vec![32], vec![32, 48], vec![0, 0, 3], vec![32, 48, 4], vec![9000, 48, 3]]
        {
            let spec = FeatureSpec { shape: shape.clone(), ..FeatureSpec::image(1, 1) };
            let p = spec.shape_problem().unwrap_or_else(|| panic!("{shape:?} accepted"));
            assert!(p.contains("[height, width, 3]") && p.contains("8192"), "{p}");
        }
        let huge = FeatureSpec { shape: vec![usize::MAX, 2], ..FeatureSpec::vector(&["a"]) };
        assert!(huge.shape_problem().is_some());
        assert_eq!(huge.numel(), usize::MAX);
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
