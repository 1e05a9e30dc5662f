//! Reads any LeRobot v3.0 dataset on disk: `meta/` (info, tasks, episodes, stats) and all
//! data parquet files, into frame-aligned columns in global `index` order. Camera frames
//! are decoded separately ([`crate::frames`]) so metadata-only uses stay cheap.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use crate::arrow_io::{read_columns, Column};
use crate::error::{DataError, Result};
use crate::info::{fill_template, DatasetInfo};
use crate::stats::{load_stats, FeatureStats};

/// Where one camera's frames of an episode live.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoRef {
    /// Chunk of the video file.
    pub chunk: usize,
    /// File within the chunk.
    pub file: usize,
    /// Time of the episode's first frame in the file (s).
    pub from_timestamp: f64,
    /// Time just after its last frame (s).
    pub to_timestamp: f64,
}

/// One row of `meta/episodes`.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeMeta {
    /// The episode's index.
    pub episode_index: i64,
    /// Its task strings.
    pub tasks: Vec<String>,
    /// Frames.
    pub length: usize,
    /// Chunk of its data file.
    pub data_chunk: usize,
    /// Its data file within the chunk.
    pub data_file: usize,
    /// First global frame index.
    pub from_index: usize,
    /// One past its last global frame index.
    pub to_index: usize,
    /// Video location per camera feature.
    pub videos: BTreeMap<String, VideoRef>,
}

/// An opened dataset: metadata plus every non-video column, rows in global index order.
#[derive(Debug)]
pub struct LeRobotDataset {
    /// Dataset folder.
    pub root: PathBuf,
    /// `meta/info.json`.
    pub info: DatasetInfo,
    /// Task strings by task index.
    pub tasks: Vec<String>,
    /// Episodes in index order.
    pub episodes: Vec<EpisodeMeta>,
    /// `meta/stats.json`, validated against the features (empty when absent: reading needs
    /// no statistics; what normalises asks [`LeRobotDataset::feature_stats`]).
    pub stats: BTreeMap<String, FeatureStats>,
    /// Whether `meta/stats.json` exists.
    stats_found: bool,
    columns: BTreeMap<String, Column>,
    /// Columns of types vip does not read.
    pub skipped_columns: Vec<String>,
    episode_of_row: Vec<u32>,
}

fn col_i64(cols: &[(String, Column)], name: &str, path: &Path) -> Result<Vec<i64>> {
    match cols.iter().find(|(n, _)| n == name).map(|(_, c)| c) {
        Some(Column::I64(v)) => Ok(v.clone()),
        Some(Column::F32 { dim: 1, values }) => Ok(values.iter().map(|&v| v as i64).collect()),
        Some(_) => {
            Err(DataError::invalid(path, format!("column '{name}' is not an integer column")))
        }
        None => Err(DataError::invalid(path, format!("missing column '{name}'"))),
    }
}

fn col_f64(cols: &[(String, Column)], name: &str, path: &Path) -> Result<Vec<f64>> {
    match cols.iter().find(|(n, _)| n == name).map(|(_, c)| c) {
        Some(Column::F64(v)) => Ok(v.clone()),
        Some(Column::F32 { dim: 1, values }) => Ok(values.iter().map(|&v| v as f64).collect()),
        Some(Column::I64(v)) => Ok(v.iter().map(|&x| x as f64).collect()),
        Some(_) => Err(DataError::invalid(path, format!("column '{name}' is not numeric"))),
        None => Err(DataError::invalid(path, format!("missing column '{name}'"))),
    }
}

/// The parquet files under `dir/chunk-*/file-*.parquet`, sorted.
pub fn chunked_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    for chunk in entries.flatten() {
        if !chunk.path().is_dir() {
            continue;
        }
        for f in
            std::fs::read_dir(chunk.path()).map_err(|e| DataError::io(&chunk.path(), e))?.flatten()
        {
            if f.path().extension().is_some_and(|e| e == "parquet") {
                out.push(f.path());
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Reads `meta/tasks.parquet` (task strings by index).
pub fn load_tasks(root: &Path) -> Result<Vec<String>> {
    let path = root.join("meta/tasks.parquet");
    let (cols, _) = read_columns(&path)?;
    let idx = col_i64(&cols, "task_index", &path)?;
    let strings = cols
        .iter()
        .find(|(n, c)| (n == "task" || n == "__index_level_0__") && matches!(c, Column::Str(_)))
        .map(|(_, c)| match c {
            Column::Str(s) => s.clone(),
            _ => unreachable!(),
        })
        .ok_or_else(|| DataError::invalid(&path, "no 'task' string column"))?;
    let mut tasks = vec![String::new(); idx.len()];
    for (i, t) in idx.iter().zip(strings) {
        let slot = tasks
            .get_mut(*i as usize)
            .ok_or_else(|| DataError::invalid(&path, format!("task_index {i} out of range")))?;
        *slot = t;
    }
    Ok(tasks)
}

/// Reads every `meta/episodes/…parquet` file, validating that episode indices are unique.
pub fn load_episodes(root: &Path) -> Result<Vec<EpisodeMeta>> {
    let dir = root.join("meta/episodes");
    let files = chunked_files(&dir)?;
    if files.is_empty() {
        return Err(DataError::invalid(
            &dir,
            "no episode metadata files (meta/episodes/chunk-*/file-*.parquet)",
        ));
    }
    let mut out = Vec::new();
    for path in files {
        // `tasks` is a list column: read_columns reports it among the columns it skips.
        let (cols, skipped) = read_columns(&path)?;
        let ep = col_i64(&cols, "episode_index", &path)?;
        let length = col_i64(&cols, "length", &path)?;
        let dchunk = col_i64(&cols, "data/chunk_index", &path)?;
        let dfile = col_i64(&cols, "data/file_index", &path)?;
        let from = col_i64(&cols, "dataset_from_index", &path)?;
        let to = col_i64(&cols, "dataset_to_index", &path)?;
        let tasks: Vec<Vec<String>> = if skipped.iter().any(|n| n == "tasks") {
            read_task_lists(&path)?
        } else {
            vec![Vec::new(); ep.len()]
        };
        let video_keys: BTreeSet<String> = cols
            .iter()
            .filter_map(|(n, _)| {
                n.strip_prefix("videos/")
                    .and_then(|r| r.strip_suffix("/chunk_index"))
                    .map(String::from)
            })
            .collect();
        let mut videos: Vec<BTreeMap<String, VideoRef>> = vec![BTreeMap::new(); ep.len()];
        for key in &video_keys {
            let c = col_i64(&cols, &format!("videos/{key}/chunk_index"), &path)?;
            let f = col_i64(&cols, &format!("videos/{key}/file_index"), &path)?;
            let a = col_f64(&cols, &format!("videos/{key}/from_timestamp"), &path)?;
            let b = col_f64(&cols, &format!("videos/{key}/to_timestamp"), &path)?;
            for i in 0..ep.len() {
                videos[i].insert(
                    key.clone(),
                    VideoRef {
                        chunk: c[i] as usize,
                        file: f[i] as usize,
                        from_timestamp: a[i],
                        to_timestamp: b[i],
                    },
                );
            }
        }
        for i in 0..ep.len() {
            if from[i] < 0 || to[i] < from[i] || (to[i] - from[i]) != length[i] {
                return Err(DataError::invalid(
                    &path,
                    format!("episode {}: dataset_from_index {} .. dataset_to_index {} disagrees with length {}", ep[i], from[i], to[i], length[i]),
                ));
            }
            out.push(EpisodeMeta {
                episode_index: ep[i],
                tasks: tasks[i].clone(),
                length: length[i] as usize,
                data_chunk: dchunk[i] as usize,
                data_file: dfile[i] as usize,
                from_index: from[i] as usize,
                to_index: to[i] as usize,
                videos: std::mem::take(&mut videos[i]),
            });
        }
    }
    out.sort_by_key(|e| (e.from_index, e.episode_index));
    let mut seen = BTreeSet::new();
    let dups: Vec<i64> =
        out.iter().filter(|e| !seen.insert(e.episode_index)).map(|e| e.episode_index).collect();
    if !dups.is_empty() {
        return Err(DataError::invalid(
            &dir,
            format!("episode_index values are not unique: {:?}", &dups[..dups.len().min(10)]),
        ));
    }
    Ok(out)
}

fn read_task_lists(path: &Path) -> Result<Vec<Vec<String>>> {
    use arrow_array::cast::AsArray;
    use arrow_array::Array;
    let (schema, batches) = crate::arrow_io::read_batches(path)?;
    let i = schema.index_of("tasks").map_err(|e| DataError::parquet(path, e))?;
    let mut out = Vec::new();
    for b in &batches {
        let col = b.column(i);
        let list = col
            .as_list_opt::<i32>()
            .ok_or_else(|| DataError::invalid(path, "'tasks' is not a list<string> column"))?;
        for row in 0..list.len() {
            let v = list.value(row);
            let s = v
                .as_string_opt::<i32>()
                .ok_or_else(|| DataError::invalid(path, "'tasks' items are not strings"))?;
            out.push(s.iter().map(|x| x.unwrap_or("").to_string()).collect());
        }
    }
    Ok(out)
}

impl LeRobotDataset {
    /// Opens the dataset at `root`, reading metadata and all data files.
    pub fn open(root: &Path) -> Result<Self> {
        let info = DatasetInfo::load(root)?;
        let tasks = load_tasks(root)?;
        let episodes = load_episodes(root)?;
        let stats_path = root.join("meta/stats.json");
        let stats_found = stats_path.try_exists().map_err(|e| DataError::io(&stats_path, e))?;
        let stats = if stats_found { load_stats(root, &info.features)? } else { BTreeMap::new() };
        let files: BTreeSet<(usize, usize)> =
            episodes.iter().map(|e| (e.data_chunk, e.data_file)).collect();
        let mut columns: BTreeMap<String, Column> = BTreeMap::new();
        let mut skipped = Vec::new();
        let mut first_file = true;
        for (chunk, file) in files {
            let path = root.join(info.data_file(chunk, file));
            if !path.exists() {
                return Err(DataError::invalid(
                    &path,
                    "data file listed in meta/episodes is missing",
                ));
            }
            let (cols, sk) = read_columns(&path)?;
            for s in sk {
                if !skipped.contains(&s) {
                    skipped.push(s);
                }
            }
            for (name, c) in cols {
                let c = c.into_f32();
                match columns.get_mut(&name) {
                    Some(existing) => existing
                        .append(c)
                        .map_err(|m| DataError::invalid(&path, format!("column '{name}': {m}")))?,
                    None if first_file => {
                        columns.insert(name, c);
                    }
                    None => {
                        return Err(DataError::invalid(
                            &path,
                            format!("column '{name}' is not in the other data files"),
                        ))
                    }
                }
            }
            first_file = false;
        }
        for (name, spec) in info.features.iter() {
            if let Some(Column::F32 { dim, .. }) = columns.get(name) {
                if *dim != spec.numel() {
                    return Err(DataError::invalid(
                        &root.join("meta/info.json"),
                        format!(
                            "feature '{name}' has shape {:?} but the data files hold {dim} values per frame",
                            spec.shape
                        ),
                    ));
                }
            }
        }
        let index = match columns.get("index") {
            Some(Column::I64(v)) => v.clone(),
            _ => {
                return Err(DataError::invalid(
                    &root.join("data"),
                    "data files lack the int64 'index' column",
                ))
            }
        };
        let n = index.len();
        if n != info.total_frames {
            return Err(DataError::invalid(
                &root.join("meta/info.json"),
                format!("total_frames is {} but the data files hold {n} rows", info.total_frames),
            ));
        }
        // Rows in global index order: sort once if the files are not already in order.
        if index.windows(2).any(|w| w[1] <= w[0]) {
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by_key(|&r| index[r]);
            if order.windows(2).any(|w| index[w[0]] == index[w[1]]) {
                return Err(DataError::invalid(
                    &root.join("data"),
                    "the 'index' column has duplicate values",
                ));
            }
            for c in columns.values_mut() {
                permute(c, &order);
            }
        }
        let index = match columns.get("index") {
            Some(Column::I64(v)) => v.clone(),
            _ => unreachable!(),
        };
        if index.first().copied() != Some(0) || index.last().copied() != Some(n as i64 - 1) {
            return Err(DataError::invalid(
                &root.join("data"),
                format!("'index' should run 0..{} without gaps", n),
            ));
        }
        let mut episode_of_row = vec![u32::MAX; n];
        for (ei, e) in episodes.iter().enumerate() {
            if e.to_index > n {
                return Err(DataError::invalid(
                    &root.join("meta/episodes"),
                    format!(
                        "episode {} ends at row {} beyond the {n} rows",
                        e.episode_index, e.to_index
                    ),
                ));
            }
            episode_of_row[e.from_index..e.to_index].fill(ei as u32);
        }
        if episode_of_row.contains(&u32::MAX) {
            return Err(DataError::invalid(
                &root.join("meta/episodes"),
                "some data rows belong to no episode",
            ));
        }
        if let Some(Column::I64(ep_col)) = columns.get("episode_index") {
            for (r, &ei) in episode_of_row.iter().enumerate() {
                if ep_col[r] != episodes[ei as usize].episode_index {
                    return Err(DataError::invalid(
                        &root.join("data"),
                        format!(
                            "row {r}: episode_index {} but meta/episodes places it in episode {}",
                            ep_col[r], episodes[ei as usize].episode_index
                        ),
                    ));
                }
            }
        }
        if let Some(Column::F32 { dim: 1, values: ts }) = columns.get("timestamp") {
            for e in &episodes {
                let t = &ts[e.from_index..e.to_index];
                if let Some(k) = t.windows(2).position(|w| w[1] <= w[0]) {
                    return Err(DataError::invalid(
                        &root.join("data"),
                        format!("episode {}: timestamps are not increasing at frame {} ({} then {}); run `vip dataset check`", e.episode_index, k + 1, t[k], t[k + 1]),
                    ));
                }
            }
        }
        Ok(Self {
            root: root.to_path_buf(),
            info,
            tasks,
            episodes,
            stats,
            stats_found,
            columns,
            skipped_columns: skipped,
            episode_of_row,
        })
    }

    /// The statistics of `feature` for normalising it: an error naming `meta/stats.json` and
    /// the fix when the dataset has no such file or it lists nothing for `feature`.
    pub fn feature_stats(&self, feature: &str) -> Result<&FeatureStats> {
        let path = self.root.join("meta/stats.json");
        if !self.stats_found {
            return Err(DataError::invalid(
                &path,
                format!("not found, and normalising '{feature}' needs it: this dataset has no meta/stats.json; LeRobot writes one with every dataset"),
            ));
        }
        self.stats.get(feature).ok_or_else(|| {
            DataError::invalid(
                &path,
                format!("no statistics for feature '{feature}', which normalisation needs"),
            )
        })
    }

    /// Number of frames.
    pub fn num_frames(&self) -> usize {
        self.episode_of_row.len()
    }

    /// Position (in [`Self::episodes`]) of the episode holding row `row`.
    pub fn episode_of(&self, row: usize) -> usize {
        self.episode_of_row[row] as usize
    }

    /// A float feature as `([rows * dim], dim)`.
    pub fn vector(&self, name: &str) -> Option<(&[f32], usize)> {
        match self.columns.get(name)? {
            Column::F32 { dim, values } => Some((values, *dim)),
            _ => None,
        }
    }

    /// An integer feature.
    pub fn ints(&self, name: &str) -> Option<&[i64]> {
        match self.columns.get(name)? {
            Column::I64(v) => Some(v),
            _ => None,
        }
    }

    /// A boolean feature.
    pub fn flags(&self, name: &str) -> Option<&[bool]> {
        match self.columns.get(name)? {
            Column::Bool(v) => Some(v),
            _ => None,
        }
    }

    /// Encoded image bytes of an image-stored camera.
    pub fn images(&self, name: &str) -> Option<&[Vec<u8>]> {
        match self.columns.get(name)? {
            Column::Image(v) => Some(v),
            _ => None,
        }
    }

    /// The camera feature a user means by `name`: a full feature name
    /// (`observation.images.front`) or its last part (`front`).
    pub fn resolve_camera(&self, name: &str) -> Option<String> {
        self.info
            .features
            .cameras()
            .map(|(n, _)| n)
            .find(|n| *n == name || n.rsplit('.').next() == Some(name))
            .map(str::to_string)
    }

    /// Names of the loaded columns.
    pub fn column_names(&self) -> impl Iterator<Item = &str> {
        self.columns.keys().map(String::as_str)
    }

    /// Task string of row `row`.
    pub fn task_of_row(&self, row: usize) -> Option<&str> {
        let ti = *self.ints("task_index")?.get(row)?;
        self.tasks.get(ti as usize).map(String::as_str)
    }

    /// Timestamp (s) of row `row` within its episode.
    pub fn timestamp(&self, row: usize) -> f64 {
        match self.vector("timestamp") {
            Some((v, 1)) => v[row] as f64,
            _ => {
                let e = &self.episodes[self.episode_of(row)];
                (row - e.from_index) as f64 / self.info.fps as f64
            }
        }
    }

    /// Absolute path of the video holding camera `key` of episode position `episode`.
    pub fn video_path(&self, key: &str, episode: usize) -> Option<PathBuf> {
        let r = self.episodes[episode].videos.get(key)?;
        let t = self.info.video_path.as_ref()?;
        Some(self.root.join(fill_template(t, key, r.chunk, r.file)))
    }
}

fn permute(c: &mut Column, order: &[usize]) {
    match c {
        Column::F32 { dim, values } => {
            let d = *dim;
            let mut out = Vec::with_capacity(values.len());
            for &r in order {
                out.extend_from_slice(&values[r * d..(r + 1) * d]);
            }
            *values = out;
        }
        Column::F64(v) => *v = order.iter().map(|&r| v[r]).collect(),
        Column::I64(v) => *v = order.iter().map(|&r| v[r]).collect(),
        Column::Bool(v) => *v = order.iter().map(|&r| v[r]).collect(),
        Column::Str(v) => *v = order.iter().map(|&r| v[r].clone()).collect(),
        Column::Image(v) => *v = order.iter().map(|&r| v[r].clone()).collect(),
    }
}
