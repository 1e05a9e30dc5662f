//! `vip dataset check`: validates a dataset and reports every problem with its file,
//! instead of stopping at the first. Nothing is modified.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::arrow_io::{read_columns, Column};
use crate::error::DataError;
use crate::frames::TIMESTAMP_TOLERANCE_S;
use crate::info::{fill_template, DatasetInfo};
use crate::reader::{load_episodes, load_tasks, EpisodeMeta};
use crate::video::probe;

/// One problem found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Problem {
    /// The file it is in.
    pub file: String,
    /// What is wrong.
    pub message: String,
}

fn problem(file: &Path, message: impl Into<String>) -> Problem {
    Problem { file: file.display().to_string(), message: message.into() }
}

fn from_error(e: DataError) -> Problem {
    match &e {
        DataError::Io { path, .. }
        | DataError::Parquet { path, .. }
        | DataError::Invalid { path, .. }
        | DataError::Video { path, .. } => {
            let msg = e.to_string();
            let prefix = format!("{}: ", path.display());
            Problem {
                file: path.display().to_string(),
                message: msg.strip_prefix(&prefix).unwrap_or(&msg).to_string(),
            }
        }
        DataError::UnsupportedVersion { path, .. } => Problem {
            file: path.join("meta/info.json").display().to_string(),
            message: e.to_string(),
        },
        _ => Problem { file: String::new(), message: e.to_string() },
    }
}

/// Checks everything; an empty list means the dataset is valid.
pub fn check(root: &Path) -> Vec<Problem> {
    let mut problems = Vec::new();
    let info = match DatasetInfo::load(root) {
        Ok(i) => i,
        Err(e) => return vec![from_error(e)],
    };
    let info_path = root.join("meta/info.json");
    let tasks = match load_tasks(root) {
        Ok(t) => Some(t),
        Err(e) => {
            problems.push(from_error(e));
            None
        }
    };
    if let Some(t) = &tasks {
        if t.len() != info.total_tasks {
            problems.push(problem(
                &info_path,
                format!(
                    "total_tasks is {} but meta/tasks.parquet has {}",
                    info.total_tasks,
                    t.len()
                ),
            ));
        }
    }
    if !root.join("meta/stats.json").exists() {
        problems.push(problem(
            &root.join("meta/stats.json"),
            "missing, and training normalises with it: this dataset has no meta/stats.json; LeRobot writes one with every dataset",
        ));
    } else if let Err(e) = crate::stats::load_stats(root, &info.features) {
        problems.push(from_error(e));
    }
    let episodes = match load_episodes(root) {
        Ok(e) => e,
        Err(e) => {
            problems.push(from_error(e));
            return problems;
        }
    };
    if episodes.len() != info.total_episodes {
        problems.push(problem(
            &info_path,
            format!(
                "total_episodes is {} but meta/episodes lists {}",
                info.total_episodes,
                episodes.len()
            ),
        ));
    }
    let frames: usize = episodes.iter().map(|e| e.length).sum();
    if frames != info.total_frames {
        problems.push(problem(
            &info_path,
            format!("total_frames is {} but the episodes add up to {frames}", info.total_frames),
        ));
    }
    let mut expect_from = 0;
    for e in &episodes {
        if e.from_index != expect_from {
            problems.push(problem(
                &root.join("meta/episodes"),
                format!(
                    "episode {} starts at index {} instead of {expect_from}",
                    e.episode_index, e.from_index
                ),
            ));
        }
        expect_from = e.to_index;
    }
    check_data_files(root, &info, &episodes, tasks.as_deref(), &mut problems);
    check_videos(root, &info, &episodes, &mut problems);
    problems
}

fn check_data_files(
    root: &Path,
    info: &DatasetInfo,
    episodes: &[EpisodeMeta],
    tasks: Option<&[String]>,
    problems: &mut Vec<Problem>,
) {
    let files: BTreeSet<(usize, usize)> =
        episodes.iter().map(|e| (e.data_chunk, e.data_file)).collect();
    let fps = info.fps as f64;
    for (chunk, file) in files {
        let path: PathBuf = root.join(info.data_file(chunk, file));
        if !path.exists() {
            problems.push(problem(&path, "data file listed in meta/episodes is missing"));
            continue;
        }
        let (cols, _) = match read_columns(&path) {
            Ok(c) => c,
            Err(e) => {
                problems.push(from_error(e));
                continue;
            }
        };
        let get = |n: &str| cols.iter().find(|(k, _)| k == n).map(|(_, c)| c);
        for (name, spec) in info.features.iter() {
            if spec.dtype == "video" {
                continue;
            }
            match get(name) {
                None => problems
                    .push(problem(&path, format!("feature '{name}' from info.json has no column"))),
                Some(Column::F32 { dim, .. }) if *dim != spec.numel() => problems.push(problem(
                    &path,
                    format!(
                        "feature '{name}' has {dim} values per frame, info.json says shape {:?}",
                        spec.shape
                    ),
                )),
                _ => {}
            }
        }
        let (Some(Column::I64(index)), Some(Column::I64(ep_col))) =
            (get("index"), get("episode_index"))
        else {
            problems.push(problem(&path, "missing int64 'index' or 'episode_index' column"));
            continue;
        };
        let frame_index = match get("frame_index") {
            Some(Column::I64(v)) => Some(v),
            _ => None,
        };
        let timestamps = match get("timestamp") {
            Some(Column::F32 { dim: 1, values }) => Some(values),
            _ => None,
        };
        if let (Some(Column::I64(ti)), Some(t)) = (get("task_index"), tasks) {
            if let Some(bad) = ti.iter().find(|&&v| v < 0 || v as usize >= t.len()) {
                problems.push(problem(
                    &path,
                    format!("task_index {bad} is not in meta/tasks.parquet ({} tasks)", t.len()),
                ));
            }
        }
        let mut rows_of: std::collections::BTreeMap<i64, Vec<usize>> = Default::default();
        for (r, &ep) in ep_col.iter().enumerate() {
            rows_of.entry(ep).or_default().push(r);
        }
        for e in episodes.iter().filter(|e| (e.data_chunk, e.data_file) == (chunk, file)) {
            let rows = rows_of.remove(&e.episode_index).unwrap_or_default();
            if rows.len() != e.length {
                problems.push(problem(
                    &path,
                    format!(
                        "episode {} has {} rows, meta/episodes says {}",
                        e.episode_index,
                        rows.len(),
                        e.length
                    ),
                ));
                continue;
            }
            for (k, &r) in rows.iter().enumerate() {
                if index[r] != (e.from_index + k) as i64 {
                    problems.push(problem(
                        &path,
                        format!(
                            "episode {} row {k}: index {} should be {}",
                            e.episode_index,
                            index[r],
                            e.from_index + k
                        ),
                    ));
                    break;
                }
                if let Some(fi) = frame_index {
                    if fi[r] != k as i64 {
                        problems.push(problem(
                            &path,
                            format!("episode {} row {k}: frame_index {}", e.episode_index, fi[r]),
                        ));
                        break;
                    }
                }
            }
            if let Some(ts) = timestamps {
                let t: Vec<f64> = rows.iter().map(|&r| ts[r] as f64).collect();
                if let Some(k) = t.windows(2).position(|w| w[1] <= w[0]) {
                    problems.push(problem(
                        &path,
                        format!(
                            "episode {}: timestamps are not increasing at frame {} ({} then {})",
                            e.episode_index,
                            k + 1,
                            t[k],
                            t[k + 1]
                        ),
                    ));
                } else if let Some(k) = t
                    .iter()
                    .enumerate()
                    .position(|(k, &v)| (v - k as f64 / fps).abs() > TIMESTAMP_TOLERANCE_S + 1e-6)
                {
                    problems.push(problem(
                        &path,
                        format!(
                            "episode {}: frame {k} has timestamp {} but {} fps puts it at {}",
                            e.episode_index,
                            t[k],
                            fps,
                            k as f64 / fps
                        ),
                    ));
                }
            }
        }
    }
}

fn check_videos(
    root: &Path,
    info: &DatasetInfo,
    episodes: &[EpisodeMeta],
    problems: &mut Vec<Problem>,
) {
    let cams: Vec<(String, Vec<usize>)> = info
        .features
        .iter()
        .filter(|(_, f)| f.dtype == "video")
        .map(|(n, f)| (n.to_string(), f.shape.clone()))
        .collect();
    if cams.is_empty() {
        return;
    }
    let Some(template) = &info.video_path else {
        problems
            .push(problem(&root.join("meta/info.json"), "video features but video_path is null"));
        return;
    };
    let fps = info.fps as f64;
    for (key, shape) in cams {
        let mut files: Vec<((usize, usize), f64)> = Vec::new();
        for e in episodes {
            match e.videos.get(&key) {
                None => problems.push(problem(
                    &root.join("meta/episodes"),
                    format!("episode {} has no entry for video '{key}'", e.episode_index),
                )),
                Some(v) => {
                    if ((v.to_timestamp - v.from_timestamp) * fps - e.length as f64).abs() > 0.5 {
                        problems.push(problem(
                            &root.join("meta/episodes"),
                            format!(
                                "episode {} '{key}': {}..{} s does not hold its {} frames",
                                e.episode_index, v.from_timestamp, v.to_timestamp, e.length
                            ),
                        ));
                    }
                    match files.iter_mut().find(|f| f.0 == (v.chunk, v.file)) {
                        Some(f) => f.1 = f.1.max(v.to_timestamp),
                        None => files.push(((v.chunk, v.file), v.to_timestamp)),
                    }
                }
            }
        }
        for ((chunk, file), end) in files {
            let path = root.join(fill_template(template, &key, chunk, file));
            match probe(&path) {
                Err(e) => problems.push(from_error(e)),
                Ok(p) => {
                    let need = (end * fps).round() as usize;
                    if p.frames < need {
                        problems.push(problem(
                            &path,
                            format!("{} frames, but the episodes need {need}", p.frames),
                        ));
                    }
                    if shape.len() == 3 && (p.height != shape[0] || p.width != shape[1]) {
                        problems.push(problem(
                            &path,
                            format!(
                                "{}x{} video, info.json says {}x{}",
                                p.width, p.height, shape[1], shape[0]
                            ),
                        ));
                    }
                }
            }
        }
    }
}
