//! Target boxes for the crop instruction from a box file: the user's own labels, or what
//! `vip boxes` wrote with a detector.
//!
//! The file is CSV with a header, one box per line:
//!
//! ```text
//! episode_index,frame_index,camera,x1,y1,x2,y2[,score]
//! 0,0,front,31.0,20.0,36.0,25.0
//! ```
//!
//! Coordinates are pixels of that camera's images in the dataset (x2/y2 the far edges);
//! `camera` is a short name (`front`) or the feature (`observation.images.front`). A frame
//! without a line for a camera has no box there: the crop then comes from another policy
//! camera, or the whole frame when none has one. Other columns are ignored.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use vip_data::LeRobotDataset;

use vip_core::fs::write_atomic;

use crate::{FlowError, Result};

/// One line of a box file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxRecord {
    /// Episode (its `episode_index`).
    pub episode_index: i64,
    /// Frame within the episode.
    pub frame_index: i64,
    /// Camera, short or full feature name.
    pub camera: String,
    /// Left edge, pixels.
    pub x1: f32,
    /// Top edge, pixels.
    pub y1: f32,
    /// Right edge, pixels.
    pub x2: f32,
    /// Bottom edge, pixels.
    pub y2: f32,
    /// Detector confidence, when a detector wrote the line.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score: Option<f32>,
}

/// Reads a box file.
pub fn read_box_file(path: &Path) -> Result<Vec<BoxRecord>> {
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .map_err(|e| csv_error(path, e))?;
    let mut out = Vec::new();
    for (i, rec) in reader.deserialize::<BoxRecord>().enumerate() {
        // Line numbers as an editor shows them: the header is line 1.
        let rec = rec.map_err(|e| {
            FlowError::Usage(format!("{}: line {}: {}", path.display(), i + 2, csv_message(&e)))
        })?;
        let finite = [rec.x1, rec.y1, rec.x2, rec.y2].iter().all(|v| v.is_finite());
        if !finite || rec.x2 <= rec.x1 || rec.y2 <= rec.y1 {
            return Err(FlowError::Usage(format!(
                "{}: line {}: box [{}, {}, {}, {}] is empty or not finite (want x1 < x2, y1 < y2, in pixels)",
                path.display(),
                i + 2,
                rec.x1,
                rec.y1,
                rec.x2,
                rec.y2
            )));
        }
        out.push(rec);
    }
    Ok(out)
}

/// Writes a box file ([`write_atomic`]: a partial file never takes the name).
pub fn write_box_file(path: &Path, records: &[BoxRecord]) -> Result<()> {
    let mut w = csv::Writer::from_writer(Vec::new());
    if records.is_empty() {
        w.write_record(["episode_index", "frame_index", "camera", "x1", "y1", "x2", "y2", "score"])
            .map_err(|e| csv_error(path, e))?;
    }
    for r in records {
        w.serialize(r).map_err(|e| csv_error(path, e))?;
    }
    let bytes = w.into_inner().map_err(|e| FlowError::io(path, e.into_error()))?;
    write_atomic(path, &bytes).map_err(|e| FlowError::io(path, e))
}

fn csv_message(e: &csv::Error) -> String {
    match e.kind() {
        csv::ErrorKind::Deserialize { err, .. } => match err.field() {
            Some(f) => format!("field {}: {}", f + 1, err.kind()),
            None => err.kind().to_string(),
        },
        _ => e.to_string(),
    }
}

fn csv_error(path: &Path, e: csv::Error) -> FlowError {
    match e.into_kind() {
        csv::ErrorKind::Io(io) => FlowError::io(path, io),
        other => FlowError::Usage(format!("{}: {:?}", path.display(), other)),
    }
}

/// The boxes of a box file laid out for one dataset: for each row, one normalised
/// `[x1, y1, x2, y2]` per policy camera (`[-1; 4]` where the file has none).
#[derive(Debug, Clone)]
pub struct BoxTable {
    cameras: usize,
    boxes: Vec<[f32; 4]>,
    /// Rows with a box for at least one policy camera.
    pub covered_rows: usize,
}

impl BoxTable {
    /// Matches `records` to the rows of `ds` for the policy `cameras` (full feature names).
    /// Lines for other cameras are skipped; lines naming an episode, frame or camera the
    /// dataset lacks are errors, and so is a file that covers no row.
    pub fn build(
        ds: &LeRobotDataset,
        cameras: &[String],
        records: &[BoxRecord],
        file: &Path,
    ) -> Result<Self> {
        let frame_index = ds.ints("frame_index").ok_or_else(|| {
            FlowError::Usage(format!("{}: no `frame_index` column", ds.root.display()))
        })?;
        let mut row_of: HashMap<(i64, i64), usize> = HashMap::with_capacity(ds.num_frames());
        for (row, &f) in frame_index.iter().enumerate() {
            row_of.insert((ds.episodes[ds.episode_of(row)].episode_index, f), row);
        }
        let mut sizes = Vec::new();
        for c in cameras {
            sizes.push(camera_size(ds, c)?);
        }
        let mut resolved: HashMap<&str, Option<usize>> = HashMap::new();
        let mut boxes = vec![[-1.0f32; 4]; ds.num_frames() * cameras.len()];
        for (i, r) in records.iter().enumerate() {
            let cam = match resolved.get(r.camera.as_str()) {
                Some(c) => *c,
                None => {
                    let full = ds.resolve_camera(&r.camera).ok_or_else(|| {
                        FlowError::Usage(format!(
                            "{}: line {}: the dataset has no camera `{}`",
                            file.display(),
                            i + 2,
                            r.camera
                        ))
                    })?;
                    let c = cameras.iter().position(|p| *p == full);
                    resolved.insert(r.camera.as_str(), c);
                    c
                }
            };
            let Some(cam) = cam else { continue };
            let row = *row_of.get(&(r.episode_index, r.frame_index)).ok_or_else(|| {
                FlowError::Usage(format!(
                    "{}: line {}: {} has no frame {} in episode {}",
                    file.display(),
                    i + 2,
                    ds.root.display(),
                    r.frame_index,
                    r.episode_index
                ))
            })?;
            let (w, h) = (sizes[cam].0 as f32, sizes[cam].1 as f32);
            let b = [
                (r.x1 / w).clamp(0.0, 1.0),
                (r.y1 / h).clamp(0.0, 1.0),
                (r.x2 / w).clamp(0.0, 1.0),
                (r.y2 / h).clamp(0.0, 1.0),
            ];
            if b[2] <= b[0] || b[3] <= b[1] {
                return Err(FlowError::Usage(format!(
                    "{}: line {}: box [{}, {}, {}, {}] lies outside the {w}x{h} image of `{}`",
                    file.display(),
                    i + 2,
                    r.x1,
                    r.y1,
                    r.x2,
                    r.y2,
                    r.camera
                )));
            }
            boxes[row * cameras.len() + cam] = b;
        }
        let covered_rows = boxes
            .chunks(cameras.len().max(1))
            .filter(|row| row.iter().any(|b| b[0] >= 0.0))
            .count();
        if covered_rows == 0 {
            return Err(FlowError::Usage(format!(
                "{}: no box for the policy cameras {cameras:?} of {} (the crop instruction needs boxes; check the camera names)",
                file.display(),
                ds.root.display()
            )));
        }
        Ok(Self { cameras: cameras.len(), boxes, covered_rows })
    }

    /// The boxes of `row`, one per policy camera.
    pub fn row(&self, row: usize) -> &[[f32; 4]] {
        &self.boxes[row * self.cameras..(row + 1) * self.cameras]
    }
}

/// `(width, height)` of a camera feature's images.
pub fn camera_size(ds: &LeRobotDataset, camera: &str) -> Result<(usize, usize)> {
    let spec =
        ds.info.features.get(camera).ok_or_else(|| {
            FlowError::Usage(format!("{}: no camera `{camera}`", ds.root.display()))
        })?;
    match spec.shape.as_slice() {
        [h, w, 3] => Ok((*w, *h)),
        other => Err(FlowError::Usage(format!(
            "{}: camera `{camera}` has shape {other:?}, expected [H, W, 3]",
            ds.root.display()
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_files_round_trip_and_replace_whole() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("boxes.csv");
        let rec = |frame: i64, score: Option<f32>| BoxRecord {
            episode_index: 0,
            frame_index: frame,
            camera: "front".into(),
            x1: 1.0,
            y1: 2.0,
            x2: 3.5,
            y2: 4.0,
            score,
        };
        let records = vec![rec(0, Some(0.25)), rec(1, Some(0.5))];
        write_box_file(&path, &records).unwrap();
        assert_eq!(read_box_file(&path).unwrap(), records);
        let unscored = vec![rec(2, None)];
        write_box_file(&path, &unscored).unwrap();
        assert_eq!(read_box_file(&path).unwrap(), unscored);
        // No boxes: a header alone, which reads back as none.
        write_box_file(&path, &[]).unwrap();
        assert!(std::fs::read_to_string(&path).unwrap().starts_with("episode_index,frame_index"));
        assert_eq!(read_box_file(&path).unwrap(), vec![]);
        let names: Vec<_> =
            std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from("boxes.csv")], "a temporary was left");
    }
}
