//! Writes LeRobot v3.0 datasets: many episodes per data parquet file and per video file,
//! exact `from_timestamp`/`to_timestamp` per episode, `meta/` files LeRobot 0.6.1 loads.
//!
//! Everything is written into a hidden sibling folder `.NAME.partial` and renamed into place
//! by [`DatasetWriter::finish`], so an interrupted run never leaves a dataset that looks
//! complete (a stale partial folder is removed when the next run starts).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{ArrayRef, RecordBatch};
use arrow_schema::{Field, Schema};
use parquet::arrow::ArrowWriter;
use serde_json::{json, Map, Value};

use crate::arrow_io::{
    self, bool_array, f32_scalar_array, f32_vector_array, i64_array, image_struct_array,
    parquet_props,
};
use crate::error::{DataError, Result};
use crate::info::{
    fill_template, DatasetInfo, FeatureSpec, Features, CODEBASE_VERSION, DATA_PATH,
    DEFAULT_CHUNK_SIZE, DEFAULT_DATA_FILE_MB, DEFAULT_VIDEO_FILE_MB, EPISODES_PATH, VIDEO_PATH,
};
use crate::media::{Mp4Writer, VideoCodec};
use crate::stats::{FeatureStats, ImageStats, VectorStats};

/// How cameras are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    /// One MP4 per camera and file, many episodes each.
    Video(VideoCodec),
    /// PNG bytes in the data parquet (`struct<bytes, path>`).
    Image,
}

/// One frame-aligned column of an episode.
#[derive(Debug, Clone, PartialEq)]
pub enum ColumnData {
    /// `length * dim` floats (dim from the feature's shape).
    F32(Vec<f32>),
    /// One integer per frame.
    I64(Vec<i64>),
    /// One flag per frame.
    Bool(Vec<bool>),
    /// One string per frame.
    Str(Vec<String>),
}

/// One episode to write: its task string, its frame-aligned columns and camera frames.
#[derive(Debug, Clone, Default)]
pub struct EpisodeRecord {
    /// The natural-language task.
    pub task: String,
    /// Number of frames.
    pub length: usize,
    /// Non-camera features by name (the default columns are added by the writer).
    pub columns: BTreeMap<String, ColumnData>,
    /// Camera frames by feature name: `length * H * W * 3` RGB bytes.
    pub cameras: BTreeMap<String, Vec<u8>>,
}

/// Settings of a new dataset.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Frames per second.
    pub fps: u32,
    /// Robot name stored in info.json.
    pub robot_type: String,
    /// The features the episodes carry (cameras as `video` or `image` according to storage).
    pub features: Features,
    /// Camera storage.
    pub storage: Storage,
    /// Data file size limit (MB).
    pub data_file_mb: usize,
    /// Video file size limit (MB).
    pub video_file_mb: usize,
    /// Files per chunk folder.
    pub chunks_size: usize,
    /// Extra keys for `meta/info.json` (e.g. the simulator task).
    pub extra_info: Map<String, Value>,
    /// Video encoders in process groups of their own, so that Ctrl+C in a terminal reaches only
    /// the program, which can then finish the dataset (interactive recording); off for batch
    /// work, whose whole group a kill must stop.
    pub encoders_in_own_group: bool,
}

impl WriterOptions {
    /// LeRobot's default file sizes for the given features.
    pub fn new(fps: u32, robot_type: &str, features: Features, storage: Storage) -> Self {
        Self {
            fps,
            robot_type: robot_type.into(),
            features,
            storage,
            data_file_mb: DEFAULT_DATA_FILE_MB,
            video_file_mb: DEFAULT_VIDEO_FILE_MB,
            chunks_size: DEFAULT_CHUNK_SIZE,
            extra_info: Map::new(),
            encoders_in_own_group: false,
        }
    }
}

/// The default per-frame columns every LeRobot dataset has.
pub fn default_features() -> Vec<(&'static str, FeatureSpec)> {
    vec![
        ("timestamp", FeatureSpec::scalar("float32")),
        ("frame_index", FeatureSpec::scalar("int64")),
        ("episode_index", FeatureSpec::scalar("int64")),
        ("index", FeatureSpec::scalar("int64")),
        ("task_index", FeatureSpec::scalar("int64")),
    ]
}

/// A chunk/file position that advances when a file is full.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct FilePos {
    chunk: usize,
    file: usize,
}

impl FilePos {
    fn next(self, chunks_size: usize) -> FilePos {
        if self.file + 1 >= chunks_size {
            FilePos { chunk: self.chunk + 1, file: 0 }
        } else {
            FilePos { chunk: self.chunk, file: self.file + 1 }
        }
    }
}

struct DataFile {
    writer: ArrowWriter<File>,
    pos: FilePos,
}

struct VideoFile {
    writer: Mp4Writer,
    pos: FilePos,
}

/// Per-episode row of `meta/episodes/…parquet`.
#[derive(Debug, Clone)]
struct EpisodeMetaRow {
    index: usize,
    task: String,
    length: usize,
    data: FilePos,
    from: usize,
    to: usize,
    videos: Vec<(FilePos, f64, f64)>,
}

/// Writes a dataset episode by episode.
pub struct DatasetWriter {
    root: PathBuf,
    tmp: PathBuf,
    options: WriterOptions,
    schema: Arc<Schema>,
    camera_keys: Vec<String>,
    tasks: Vec<String>,
    episodes: Vec<EpisodeMetaRow>,
    data: Option<DataFile>,
    next_data: FilePos,
    videos: Vec<Option<VideoFile>>,
    next_video: Vec<FilePos>,
    frames_in_video: Vec<usize>,
    total_frames: usize,
    vector_stats: BTreeMap<String, VectorStats>,
    image_stats: BTreeMap<String, ImageStats>,
}

impl DatasetWriter {
    /// Starts a dataset that will appear at `root` when finished; `root` must not exist.
    pub fn create(root: &Path, mut options: WriterOptions) -> Result<Self> {
        if root.exists() {
            return Err(DataError::Usage(format!(
                "{} already exists; choose another --out or remove it first (nothing was overwritten)",
                root.display()
            )));
        }
        if options.fps == 0 {
            return Err(DataError::Usage("fps must be positive".into()));
        }
        let name = root
            .file_name()
            .ok_or_else(|| DataError::Usage(format!("{} is not a folder name", root.display())))?;
        let tmp = root.with_file_name(format!(".{}.partial", name.to_string_lossy()));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| DataError::io(&tmp, e))?;
        }
        std::fs::create_dir_all(tmp.join("meta")).map_err(|e| DataError::io(&tmp, e))?;
        // Cameras take the storage's dtype.
        for (_, spec) in options.features.0.iter_mut() {
            if spec.is_camera() {
                let (h, w) = (spec.shape[0], spec.shape[1]);
                *spec = match options.storage {
                    Storage::Video(codec) => FeatureSpec::video(h, w, options.fps, codec.name()),
                    Storage::Image => FeatureSpec::image(h, w),
                };
            }
        }
        for (name, spec) in default_features() {
            if options.features.get(name).is_none() {
                options.features.insert(name, spec);
            }
        }
        let camera_keys: Vec<String> =
            options.features.cameras().map(|(n, _)| n.to_string()).collect();
        let schema = Arc::new(data_schema(&options.features, options.storage)?);
        let mut vector_stats = BTreeMap::new();
        for (name, spec) in options.features.iter() {
            if !spec.is_camera() && spec.dtype != "string" {
                vector_stats.insert(name.to_string(), VectorStats::new(spec.numel()));
            }
        }
        let image_stats = camera_keys.iter().map(|k| (k.clone(), ImageStats::default())).collect();
        let n = camera_keys.len();
        Ok(Self {
            root: root.to_path_buf(),
            tmp,
            options,
            schema,
            camera_keys,
            tasks: Vec::new(),
            episodes: Vec::new(),
            data: None,
            next_data: FilePos::default(),
            videos: (0..n).map(|_| None).collect(),
            next_video: vec![FilePos::default(); n],
            frames_in_video: vec![0; n],
            total_frames: 0,
            vector_stats,
            image_stats,
        })
    }

    /// The features as they will appear in info.json.
    pub fn features(&self) -> &Features {
        &self.options.features
    }

    /// Episodes written so far.
    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Sets a key of `meta/info.json` besides the format's own (written by [`Self::finish`]).
    pub fn set_info(&mut self, key: &str, value: serde_json::Value) {
        self.options.extra_info.insert(key.into(), value);
    }

    /// Appends one episode.
    pub fn add_episode(&mut self, ep: &EpisodeRecord) -> Result<()> {
        let n = ep.length;
        if n == 0 {
            return Err(DataError::Usage("an episode needs at least one frame".into()));
        }
        let ep_index = self.episodes.len();
        let task_index = match self.tasks.iter().position(|t| *t == ep.task) {
            Some(i) => i,
            None => {
                self.tasks.push(ep.task.clone());
                self.tasks.len() - 1
            }
        };
        let fps = self.options.fps as f64;
        let from = self.total_frames;
        let mut defaults: BTreeMap<&str, ColumnData> = BTreeMap::new();
        defaults.insert(
            "timestamp",
            ColumnData::F32((0..n).map(|k| (k as f64 / fps) as f32).collect()),
        );
        defaults.insert("frame_index", ColumnData::I64((0..n as i64).collect()));
        defaults.insert("episode_index", ColumnData::I64(vec![ep_index as i64; n]));
        defaults.insert("index", ColumnData::I64((from as i64..(from + n) as i64).collect()));
        defaults.insert("task_index", ColumnData::I64(vec![task_index as i64; n]));

        // Build the record batch in schema order.
        let mut arrays: Vec<ArrayRef> = Vec::with_capacity(self.schema.fields().len());
        for field in self.schema.fields() {
            let name = field.name().as_str();
            let spec = self.options.features.get(name).expect("schema built from features");
            if spec.dtype == "image" {
                let frames = ep
                    .cameras
                    .get(name)
                    .ok_or_else(|| DataError::Usage(format!("episode lacks camera '{name}'")))?;
                arrays.push(image_struct_array(frames, spec.shape[1], spec.shape[0], n)?);
                continue;
            }
            let col = defaults
                .get(name)
                .or_else(|| ep.columns.get(name))
                .ok_or_else(|| DataError::Usage(format!("episode lacks feature '{name}'")))?;
            let dim = spec.numel();
            let array = match (col, spec.dtype.as_str()) {
                (ColumnData::F32(v), "float32") if v.len() == n * dim => {
                    if let Some(s) = self.vector_stats.get_mut(name) {
                        s.extend(v);
                    }
                    if spec.shape == [1] {
                        f32_scalar_array(v)
                    } else {
                        f32_vector_array(v, dim)
                    }
                }
                (ColumnData::I64(v), "int64") if v.len() == n && dim == 1 => {
                    if let Some(s) = self.vector_stats.get_mut(name) {
                        s.extend(&v.iter().map(|&x| x as f32).collect::<Vec<_>>());
                    }
                    i64_array(v)
                }
                (ColumnData::Str(v), "string") if v.len() == n && dim == 1 => {
                    Arc::new(arrow_array::StringArray::from(v.clone())) as ArrayRef
                }
                (ColumnData::Bool(v), "bool") if v.len() == n && dim == 1 => {
                    if let Some(s) = self.vector_stats.get_mut(name) {
                        s.extend(&v.iter().map(|&x| x as u8 as f32).collect::<Vec<_>>());
                    }
                    bool_array(v)
                }
                _ => {
                    return Err(DataError::Usage(format!(
                    "feature '{name}': column does not match dtype {} shape {:?} for {n} frames",
                    spec.dtype, spec.shape
                )))
                }
            };
            arrays.push(array);
        }
        let batch = RecordBatch::try_new(self.schema.clone(), arrays)
            .map_err(|e| DataError::Usage(format!("building the data batch: {e}")))?;

        // Data parquet: open (or roll over) and append.
        if self.data.is_none() {
            let pos = self.next_data;
            let path = self.tmp.join(fill_template(DATA_PATH, "", pos.chunk, pos.file));
            std::fs::create_dir_all(path.parent().expect("data path has a folder"))
                .map_err(|e| DataError::io(&path, e))?;
            let file = File::create(&path).map_err(|e| DataError::io(&path, e))?;
            let writer = ArrowWriter::try_new(file, self.schema.clone(), Some(parquet_props()))
                .map_err(|e| DataError::parquet(&path, e))?;
            self.data = Some(DataFile { writer, pos });
            self.next_data = pos.next(self.options.chunks_size);
        }
        let data = self.data.as_mut().expect("opened above");
        data.writer.write(&batch).map_err(|e| DataError::parquet(&self.tmp, e))?;
        let data_pos = data.pos;
        if data.writer.bytes_written() + data.writer.in_progress_size()
            >= self.options.data_file_mb * 1_000_000
        {
            self.close_data()?;
        }

        // Videos, one stream per camera.
        let mut video_refs = Vec::new();
        if let Storage::Video(codec) = self.options.storage {
            for (ci, key) in self.camera_keys.clone().iter().enumerate() {
                let spec = self.options.features.get(key).expect("camera feature").clone();
                let (h, w) = (spec.shape[0], spec.shape[1]);
                let frames = ep
                    .cameras
                    .get(key)
                    .ok_or_else(|| DataError::Usage(format!("episode lacks camera '{key}'")))?;
                if frames.len() != n * h * w * 3 {
                    return Err(DataError::Usage(format!(
                        "camera '{key}': {} bytes for {n} frames of {w}x{h}",
                        frames.len()
                    )));
                }
                if self.videos[ci].is_none() {
                    let pos = self.next_video[ci];
                    let path = self.tmp.join(fill_template(VIDEO_PATH, key, pos.chunk, pos.file));
                    let own_group = self.options.encoders_in_own_group;
                    let writer = Mp4Writer::create_with(&path, w, h, fps, codec, own_group)?;
                    self.videos[ci] = Some(VideoFile { writer, pos });
                    self.next_video[ci] = pos.next(self.options.chunks_size);
                    self.frames_in_video[ci] = 0;
                }
                let video = self.videos[ci].as_mut().expect("opened above");
                for f in frames.chunks_exact(h * w * 3) {
                    video.writer.write_frame(f)?;
                }
                let from_ts = self.frames_in_video[ci] as f64 / fps;
                self.frames_in_video[ci] += n;
                video_refs.push((video.pos, from_ts, from_ts + n as f64 / fps));
                if video.writer.bytes_on_disk() >= (self.options.video_file_mb * 1_000_000) as u64 {
                    let v = self.videos[ci].take().expect("open");
                    v.writer.finish()?;
                }
            }
        }
        for key in &self.camera_keys {
            if let (Some(stats), Some(frames)) =
                (self.image_stats.get_mut(key), ep.cameras.get(key))
            {
                let spec = self.options.features.get(key).expect("camera");
                let frame_bytes = spec.numel();
                for f in frames.chunks_exact(frame_bytes).step_by(3) {
                    stats.add_frame(f, 7);
                }
            }
        }
        self.episodes.push(EpisodeMetaRow {
            index: ep_index,
            task: ep.task.clone(),
            length: n,
            data: data_pos,
            from,
            to: from + n,
            videos: video_refs,
        });
        self.total_frames += n;
        Ok(())
    }

    fn close_data(&mut self) -> Result<()> {
        if let Some(d) = self.data.take() {
            d.writer.close().map_err(|e| DataError::parquet(&self.tmp, e))?;
        }
        Ok(())
    }

    /// Gives the dataset up: its partial folder is removed and nothing appears at the root
    /// (`vip teleop` closed before any episode was saved).
    pub fn abandon(self) -> Result<()> {
        drop(self.data);
        drop(self.videos);
        if self.tmp.exists() {
            std::fs::remove_dir_all(&self.tmp).map_err(|e| DataError::io(&self.tmp, e))?;
        }
        Ok(())
    }

    /// Writes the metadata, closes every file and moves the dataset into place.
    pub fn finish(mut self) -> Result<PathBuf> {
        if self.episodes.is_empty() {
            return Err(DataError::Usage("no episodes were written".into()));
        }
        self.close_data()?;
        for v in self.videos.iter_mut() {
            if let Some(v) = v.take() {
                v.writer.finish()?;
            }
        }
        self.write_tasks()?;
        self.write_episodes()?;
        self.write_stats()?;
        let info = DatasetInfo {
            codebase_version: CODEBASE_VERSION.into(),
            robot_type: Some(self.options.robot_type.clone()),
            total_episodes: self.episodes.len(),
            total_frames: self.total_frames,
            total_tasks: self.tasks.len(),
            chunks_size: self.options.chunks_size,
            data_files_size_in_mb: self.options.data_file_mb,
            video_files_size_in_mb: self.options.video_file_mb,
            fps: self.options.fps,
            splits: {
                let mut m = Map::new();
                m.insert("train".into(), Value::from(format!("0:{}", self.episodes.len())));
                m
            },
            data_path: DATA_PATH.into(),
            video_path: matches!(self.options.storage, Storage::Video(_))
                .then(|| VIDEO_PATH.to_string()),
            features: self.options.features.clone(),
            extra: self.options.extra_info.clone(),
        };
        let text = serde_json::to_string_pretty(&info).expect("info serialises");
        write_file_synced(&self.tmp.join("meta/info.json"), text.as_bytes())?;
        sync_dir(&self.tmp);
        vip_core::fs::publish(&self.tmp, &self.root).map_err(|e| DataError::io(&self.root, e))?;
        Ok(self.root)
    }

    fn write_tasks(&self) -> Result<()> {
        let path = self.tmp.join("meta/tasks.parquet");
        arrow_io::write_tasks_parquet(&path, &self.tasks)
    }

    fn write_episodes(&self) -> Result<()> {
        let path = self.tmp.join(fill_template(EPISODES_PATH, "", 0, 0));
        std::fs::create_dir_all(path.parent().expect("folder"))
            .map_err(|e| DataError::io(&path, e))?;
        let eps = &self.episodes;
        let i64s =
            |f: &dyn Fn(&EpisodeMetaRow) -> i64| i64_array(&eps.iter().map(f).collect::<Vec<_>>());
        let mut cols: Vec<(String, ArrayRef)> = vec![
            ("episode_index".into(), i64s(&|e| e.index as i64)),
            (
                "tasks".into(),
                arrow_io::string_list_array(
                    &eps.iter().map(|e| vec![e.task.clone()]).collect::<Vec<_>>(),
                ),
            ),
            ("length".into(), i64s(&|e| e.length as i64)),
            ("data/chunk_index".into(), i64s(&|e| e.data.chunk as i64)),
            ("data/file_index".into(), i64s(&|e| e.data.file as i64)),
            ("dataset_from_index".into(), i64s(&|e| e.from as i64)),
            ("dataset_to_index".into(), i64s(&|e| e.to as i64)),
        ];
        for (ci, key) in self.camera_keys.iter().enumerate() {
            if !matches!(self.options.storage, Storage::Video(_)) {
                break;
            }
            cols.push((
                format!("videos/{key}/chunk_index"),
                i64s(&|e| e.videos[ci].0.chunk as i64),
            ));
            cols.push((format!("videos/{key}/file_index"), i64s(&|e| e.videos[ci].0.file as i64)));
            cols.push((
                format!("videos/{key}/from_timestamp"),
                arrow_io::f64_array(&eps.iter().map(|e| e.videos[ci].1).collect::<Vec<_>>()),
            ));
            cols.push((
                format!("videos/{key}/to_timestamp"),
                arrow_io::f64_array(&eps.iter().map(|e| e.videos[ci].2).collect::<Vec<_>>()),
            ));
        }
        cols.push(("meta/episodes/chunk_index".into(), i64s(&|_| 0)));
        cols.push(("meta/episodes/file_index".into(), i64s(&|_| 0)));
        arrow_io::write_columns(&path, cols, Default::default())
    }

    fn write_stats(&self) -> Result<()> {
        let mut out = Map::new();
        for (name, spec) in self.options.features.iter() {
            let stats: Option<FeatureStats> = if spec.is_camera() {
                self.image_stats.get(name).map(|s| s.finish())
            } else {
                self.vector_stats.get(name).map(|s| s.finish())
            };
            if let Some(s) = stats {
                out.insert(name.to_string(), s.to_json(spec.is_camera()));
            }
        }
        let text = serde_json::to_string_pretty(&json!(out)).expect("stats serialise");
        write_file_synced(&self.tmp.join("meta/stats.json"), text.as_bytes())
    }
}

/// Arrow schema of the data parquet: every non-video feature in feature order.
fn data_schema(features: &Features, storage: Storage) -> Result<Schema> {
    let mut fields = Vec::new();
    for (name, spec) in features.iter() {
        if spec.dtype == "video" {
            continue;
        }
        if spec.dtype == "image" && !matches!(storage, Storage::Image) {
            continue;
        }
        fields.push(Field::new(name, arrow_io::arrow_type(spec).map_err(DataError::Usage)?, true));
    }
    Ok(Schema::new(fields))
}

/// Writes bytes and fsyncs them.
pub fn write_file_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = File::create(path).map_err(|e| DataError::io(path, e))?;
    f.write_all(bytes).map_err(|e| DataError::io(path, e))?;
    f.sync_all().map_err(|e| DataError::io(path, e))
}

fn sync_dir(path: &Path) {
    if let Ok(d) = File::open(path) {
        let _ = d.sync_all();
    }
}
