//! Camera frames at training resolution, decoded once.
//!
//! Each video file is decoded front to back a single time (in parallel over files) into raw
//! RGB at the training size. With a cache folder the raw frames go to disk and are
//! memory-mapped, so a later run (or another process) starts instantly and the OS page cache
//! is shared; without one they stay in memory. PNG-stored cameras are decoded in parallel.

use std::collections::BTreeMap;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use rayon::prelude::*;
use vip_core::fs::{publish, temp_sibling, write_atomic};

use crate::arrow_io::decode_png;
use crate::error::{DataError, Result};
use crate::info::fill_template;
use crate::reader::LeRobotDataset;
use crate::video::{decode_frames, resize_rgb};

/// Largest gap (s) allowed between a row's time and the video frame it maps to.
pub const TIMESTAMP_TOLERANCE_S: f64 = 1e-4;

enum FrameBuf {
    Mapped(Mmap),
    Owned(Vec<u8>),
}

impl FrameBuf {
    fn bytes(&self) -> &[u8] {
        match self {
            FrameBuf::Mapped(m) => m,
            FrameBuf::Owned(v) => v,
        }
    }
}

struct CameraFrames {
    files: Vec<FrameBuf>,
    /// Row -> (file, frame within file).
    loc: Vec<(u32, u32)>,
}

/// Frames of the chosen cameras for every row of a dataset.
pub struct FrameStore {
    /// Frame width (pixels).
    pub width: usize,
    /// Frame height (pixels).
    pub height: usize,
    /// Camera feature names, in the order frames are indexed.
    pub cameras: Vec<String>,
    data: Vec<CameraFrames>,
    /// Frames decoded by this call (0 when everything came from the cache).
    pub frames_decoded: usize,
}

impl FrameStore {
    /// Decodes (or maps from `cache_dir`) every frame of `cameras` at `width` x `height`.
    pub fn build(
        ds: &LeRobotDataset,
        cameras: &[String],
        width: usize,
        height: usize,
        cache_dir: Option<&Path>,
    ) -> Result<Self> {
        let mut data = Vec::with_capacity(cameras.len());
        let mut decoded = 0;
        for key in cameras {
            let spec = ds.info.features.get(key).ok_or_else(|| {
                DataError::Usage(format!(
                    "camera '{key}' is not a feature of {}",
                    ds.root.display()
                ))
            })?;
            let (cam, n) = match spec.dtype.as_str() {
                "video" => video_camera(ds, key, width, height, cache_dir)?,
                "image" => (image_camera(ds, key, width, height)?, ds.num_frames()),
                other => {
                    return Err(DataError::Usage(format!(
                        "feature '{key}' is a {other}, not a camera"
                    )))
                }
            };
            decoded += n;
            data.push(cam);
        }
        Ok(Self { width, height, cameras: cameras.to_vec(), data, frames_decoded: decoded })
    }

    /// Bytes of one frame.
    pub fn frame_bytes(&self) -> usize {
        self.width * self.height * 3
    }

    /// RGB frame of camera `cam` (index into [`Self::cameras`]) at dataset row `row`.
    pub fn frame(&self, cam: usize, row: usize) -> &[u8] {
        let c = &self.data[cam];
        let (f, k) = c.loc[row];
        let n = self.frame_bytes();
        &c.files[f as usize].bytes()[k as usize * n..(k as usize + 1) * n]
    }
}

fn image_camera(
    ds: &LeRobotDataset,
    key: &str,
    width: usize,
    height: usize,
) -> Result<CameraFrames> {
    let images = ds.images(key).ok_or_else(|| {
        DataError::invalid(
            &ds.root.join("data"),
            format!("image camera '{key}' has no column in the data files"),
        )
    })?;
    let frames: Vec<Vec<u8>> = images
        .par_iter()
        .enumerate()
        .map(|(row, bytes)| {
            let (rgb, w, h) = decode_png(bytes).map_err(|e| {
                DataError::invalid(&ds.root.join("data"), format!("camera '{key}' row {row}: {e}"))
            })?;
            Ok(resize_rgb(&rgb, w, h, width, height))
        })
        .collect::<Result<_>>()?;
    let mut all = Vec::with_capacity(frames.len() * width * height * 3);
    for f in &frames {
        all.extend_from_slice(f);
    }
    Ok(CameraFrames {
        files: vec![FrameBuf::Owned(all)],
        loc: (0..images.len() as u32).map(|r| (0, r)).collect(),
    })
}

fn video_camera(
    ds: &LeRobotDataset,
    key: &str,
    width: usize,
    height: usize,
    cache_dir: Option<&Path>,
) -> Result<(CameraFrames, usize)> {
    let template = ds.info.video_path.clone().ok_or_else(|| {
        DataError::invalid(&ds.root.join("meta/info.json"), "video features but video_path is null")
    })?;
    // Distinct files of this camera, in order.
    let mut files: BTreeMap<(usize, usize), u32> = BTreeMap::new();
    for e in &ds.episodes {
        let r = e.videos.get(key).ok_or_else(|| {
            DataError::invalid(
                &ds.root.join("meta/episodes"),
                format!("episode {} has no video entry for '{key}'", e.episode_index),
            )
        })?;
        let next = files.len() as u32;
        files.entry((r.chunk, r.file)).or_insert(next);
    }
    let file_list: Vec<(usize, usize)> = files.keys().copied().collect();
    let decoded: Vec<(FrameBuf, usize, usize)> = file_list
        .par_iter()
        .map(|&(chunk, file)| {
            let src = ds.root.join(fill_template(&template, key, chunk, file));
            load_video(&src, key, chunk, file, width, height, cache_dir)
        })
        .collect::<Result<_>>()?;
    let fps = ds.info.fps as f64;
    let mut loc = vec![(0u32, 0u32); ds.num_frames()];
    for e in &ds.episodes {
        let r = &e.videos[key];
        let fi = files[&(r.chunk, r.file)];
        let nframes = decoded[fi as usize].1;
        let rows = e.from_index..e.to_index;
        for (row, slot) in rows.clone().zip(&mut loc[rows]) {
            let t = r.from_timestamp + ds.timestamp(row);
            let k = (t * fps).round();
            if (k / fps - t).abs() > TIMESTAMP_TOLERANCE_S || k < 0.0 || k as usize >= nframes {
                let path = ds.root.join(fill_template(&template, key, r.chunk, r.file));
                return Err(DataError::Video {
                    path,
                    msg: format!("row {row} (episode {}) at {t:.5} s has no frame among {nframes} at {fps} fps", e.episode_index),
                });
            }
            *slot = (fi, k as u32);
        }
    }
    let total_decoded = decoded.iter().map(|d| d.2).sum();
    Ok((CameraFrames { files: decoded.into_iter().map(|d| d.0).collect(), loc }, total_decoded))
}

/// Decodes one video (or maps its cached decode): (frames, frame count, frames decoded now).
fn load_video(
    src: &Path,
    key: &str,
    chunk: usize,
    file: usize,
    width: usize,
    height: usize,
    cache_dir: Option<&Path>,
) -> Result<(FrameBuf, usize, usize)> {
    let frame_bytes = width * height * 3;
    let Some(dir) = cache_dir else {
        let mut buf = Vec::new();
        let n = decode_frames(src, width, height, |f| {
            buf.extend_from_slice(f);
            Ok(())
        })?;
        return Ok((FrameBuf::Owned(buf), n, n));
    };
    let meta = std::fs::metadata(src).map_err(|e| DataError::Video {
        path: src.to_path_buf(),
        msg: format!("video file is missing ({e})"),
    })?;
    let stamp = format!(
        "{}:{}",
        meta.len(),
        meta.modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map(|d| d.as_nanos())
            .unwrap_or(0)
    );
    let base: PathBuf =
        dir.join(key).join(format!("chunk-{chunk:03}-file-{file:03}.{width}x{height}"));
    let raw = base.with_extension(format!("{width}x{height}.rgb"));
    let sidecar = base.with_extension(format!("{width}x{height}.json"));
    if let (Ok(text), Ok(m)) = (std::fs::read_to_string(&sidecar), std::fs::metadata(&raw)) {
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) {
            let n = v["frames"].as_u64().unwrap_or(0) as usize;
            if v["source"] == stamp.as_str() && m.len() as usize == n * frame_bytes {
                let f = std::fs::File::open(&raw).map_err(|e| DataError::io(&raw, e))?;
                // SAFETY: the cache file is only ever replaced by rename, never written in place.
                let map = unsafe { Mmap::map(&f) }.map_err(|e| DataError::io(&raw, e))?;
                return Ok((FrameBuf::Mapped(map), n, 0));
            }
        }
    }
    std::fs::create_dir_all(raw.parent().expect("cache folder"))
        .map_err(|e| DataError::io(&raw, e))?;
    let tmp = temp_sibling(&raw);
    let mut out = BufWriter::new(std::fs::File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?);
    let n = decode_frames(src, width, height, |f| {
        out.write_all(f).map_err(|e| DataError::io(&tmp, e))
    })?;
    let file = out.into_inner().map_err(|e| DataError::io(&tmp, e.into_error()))?;
    file.sync_all().map_err(|e| DataError::io(&tmp, e))?;
    drop(file);
    publish(&tmp, &raw).map_err(|e| DataError::io(&raw, e))?;
    let stamp_json =
        serde_json::json!({"source": stamp, "frames": n, "width": width, "height": height});
    write_atomic(&sidecar, stamp_json.to_string().as_bytes())
        .map_err(|e| DataError::io(&sidecar, e))?;
    let f = std::fs::File::open(&raw).map_err(|e| DataError::io(&raw, e))?;
    // SAFETY: as above.
    let map = unsafe { Mmap::map(&f) }.map_err(|e| DataError::io(&raw, e))?;
    Ok((FrameBuf::Mapped(map), n, n))
}
