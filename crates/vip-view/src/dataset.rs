//! Episodes of a LeRobot v3 dataset as the page shows them: the list, one episode's curves
//! and overlays, and its frames. Frames are decoded when the page asks for an episode's
//! camera (that episode's part of the video only) and kept for the few episodes seen last,
//! never for the whole dataset.

use std::collections::{BTreeMap, VecDeque};
use std::path::Path;
use std::sync::{Arc, Mutex, OnceLock};

use serde::Serialize;
use serde_json::Value;
use vip_collect::observe::camera_index;
use vip_data::media::RgbImage;
use vip_data::video::{decode_segment, Segment};
use vip_data::LeRobotDataset;
use vip_flow::extract::{sample_frames, ClipFlows};
use vip_flow::store::{load_episode_flows, load_meta, part_path, FlowMeta};

use crate::{Result, ViewError};

/// Columns that are bookkeeping, not curves.
const NOT_CURVES: [&str; 6] =
    ["index", "frame_index", "episode_index", "task_index", "timestamp", "next.done"];
/// Ground-truth columns too wide to plot (poses of every object and camera, boxes per camera).
const NOT_PLOTTED: [&str; 4] =
    ["sim.object_poses", "sim.camera_poses", "sim.target_bbox", "sim.target_object"];
/// Columns drawn together in the "progress" panel.
const PROGRESS: [&str; 3] = ["next.reward", "next.success", "sim.stage"];
/// Widest vector drawn as curves.
const MAX_CURVE_DIM: usize = 32;
/// Decoded (episode, camera) pairs kept: four cameras of the two episodes seen last.
const CACHED_CAMERAS: usize = 8;

/// One camera of the dataset.
#[derive(Debug, Clone, Serialize)]
pub struct Camera {
    /// Feature name (`observation.images.front`).
    pub key: String,
    /// Its last part (`front`).
    pub name: String,
    /// Width (pixels).
    pub width: usize,
    /// Height (pixels).
    pub height: usize,
}

/// One line of the episode list.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeSummary {
    /// Position in the dataset (what the page's URLs use).
    pub position: usize,
    /// `episode_index`.
    pub index: i64,
    /// Task strings.
    pub tasks: Vec<String>,
    /// Frames.
    pub length: usize,
    /// Whether its last frame is a success (`next.success`), where the dataset says.
    pub success: Option<bool>,
}

/// A curve of one dimension over the episode's frames.
#[derive(Debug, Clone, Serialize)]
pub struct Line {
    /// Dimension name (`x`, `gripper`, `joint_3`, ...).
    pub name: String,
    /// One value per frame.
    pub values: Vec<f32>,
}

/// A panel of curves: one feature, or the progress signals together.
#[derive(Debug, Clone, Serialize)]
pub struct Panel {
    /// Feature name.
    pub name: String,
    /// Its dimensions.
    pub lines: Vec<Line>,
}

/// Everything the page draws for one episode, but the frames and the flows.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeDetail {
    /// The list's line.
    #[serde(flatten)]
    pub summary: EpisodeSummary,
    /// Frames per second.
    pub fps: u32,
    /// Cameras.
    pub cameras: Vec<Camera>,
    /// Curves.
    pub panels: Vec<Panel>,
    /// Target box per frame by camera key (`x1, y1, x2, y2` normalised; `-1`s where not
    /// visible), from `sim.target_bbox`.
    pub boxes: BTreeMap<String, Vec<[f32; 4]>>,
    /// Sub-task stage per frame (`sim.stage`), if recorded.
    pub stage: Option<Vec<i64>>,
    /// Whether the dataset has point flows for this episode.
    pub flows: bool,
}

/// The flows of the clip that holds a frame, per camera.
#[derive(Debug, Clone, Serialize)]
pub struct FlowsAt {
    /// Frame (within the episode) where the clip starts.
    pub start: usize,
    /// Frames from the clip's start to its end (the future frame).
    pub future_offset: usize,
    /// Frames between clip starts: frames `start..start + clip_stride` share these flows.
    pub clip_stride: usize,
    /// The frames (within the episode) of the trajectories' time samples.
    pub frames: Vec<usize>,
    /// Per camera key: the real trajectories, each `[x, y, visible]` per time sample
    /// (normalised coordinates).
    pub cameras: BTreeMap<String, ClipView>,
}

/// One camera's flows of a clip.
#[derive(Debug, Clone, Serialize)]
pub struct ClipView {
    /// Enough moving points for pre-training.
    pub usable: bool,
    /// Trajectories.
    pub tracks: Vec<Vec<[f32; 3]>>,
}

type Decoded = Arc<OnceLock<std::result::Result<Arc<Vec<u8>>, String>>>;
/// One episode's flows by (clip, camera).
type EpisodeFlows = Arc<BTreeMap<(usize, usize), ClipFlows>>;

/// An opened dataset and the frames decoded lately.
pub struct DatasetView {
    ds: LeRobotDataset,
    cameras: Vec<Camera>,
    flow_meta: Option<FlowMeta>,
    decoded: Mutex<VecDeque<((usize, usize), Decoded)>>,
    flows: Mutex<Option<(usize, EpisodeFlows)>>,
}

impl DatasetView {
    /// Opens the dataset at `root` (metadata and non-camera columns; no frame is decoded).
    pub fn open(root: &Path) -> Result<Self> {
        let ds = LeRobotDataset::open(root)?;
        let cameras = ds
            .info
            .features
            .cameras()
            .map(|(key, spec)| {
                let (width, height) = spec.camera_size().unwrap_or((0, 0));
                let name = key.rsplit('.').next().unwrap_or(key).to_string();
                Camera { key: key.to_string(), name, width, height }
            })
            .collect();
        let flow_meta = load_meta(root).ok();
        Ok(Self { ds, cameras, flow_meta, decoded: Mutex::default(), flows: Mutex::default() })
    }

    /// The dataset.
    pub fn dataset(&self) -> &LeRobotDataset {
        &self.ds
    }

    fn summary(&self, position: usize) -> EpisodeSummary {
        let ep = &self.ds.episodes[position];
        let success =
            self.ds.flags("next.success").filter(|_| ep.length > 0).map(|f| f[ep.to_index - 1]);
        EpisodeSummary {
            position,
            index: ep.episode_index,
            tasks: ep.tasks.clone(),
            length: ep.length,
            success,
        }
    }

    /// The episode list.
    pub fn episodes(&self) -> Vec<EpisodeSummary> {
        (0..self.ds.episodes.len()).map(|p| self.summary(p)).collect()
    }

    fn position(&self, position: usize) -> Result<&vip_data::reader::EpisodeMeta> {
        self.ds.episodes.get(position).ok_or_else(|| {
            ViewError::Usage(format!(
                "no episode at position {position} (the dataset has {})",
                self.ds.episodes.len()
            ))
        })
    }

    /// Curves, boxes and stages of the episode at `position`.
    pub fn episode(&self, position: usize) -> Result<EpisodeDetail> {
        let ep = self.position(position)?;
        let rows = ep.from_index..ep.to_index;
        let mut panels = Vec::new();
        let mut progress = Panel { name: "progress".into(), lines: Vec::new() };
        for name in self.ds.column_names() {
            if NOT_CURVES.contains(&name) || NOT_PLOTTED.contains(&name) {
                continue;
            }
            let lines: Vec<Line> = if let Some((v, dim)) = self.ds.vector(name) {
                if dim > MAX_CURVE_DIM {
                    continue;
                }
                let names = dim_names(self.ds.info.features.get(name).map(|f| &f.names), dim);
                (0..dim)
                    .map(|d| Line {
                        name: if dim == 1 { name.to_string() } else { names[d].clone() },
                        values: rows.clone().map(|r| v[r * dim + d]).collect(),
                    })
                    .collect()
            } else if let Some(v) = self.ds.ints(name) {
                vec![Line {
                    name: name.into(),
                    values: v[rows.clone()].iter().map(|&x| x as f32).collect(),
                }]
            } else if let Some(v) = self.ds.flags(name) {
                vec![Line {
                    name: name.into(),
                    values: v[rows.clone()].iter().map(|&x| f32::from(u8::from(x))).collect(),
                }]
            } else {
                continue;
            };
            if PROGRESS.contains(&name) {
                progress.lines.extend(lines);
            } else {
                panels.push(Panel { name: name.into(), lines });
            }
        }
        if !progress.lines.is_empty() {
            panels.push(progress);
        }
        let mut boxes = BTreeMap::new();
        if let Some((v, dim)) = self.ds.vector("sim.target_bbox") {
            for cam in &self.cameras {
                let Some(ci) = camera_index(&cam.key).filter(|ci| (ci + 1) * 4 <= dim) else {
                    continue;
                };
                let per_frame = rows
                    .clone()
                    .map(|r| {
                        let b = &v[r * dim + ci * 4..r * dim + ci * 4 + 4];
                        [b[0], b[1], b[2], b[3]]
                    })
                    .collect();
                boxes.insert(cam.key.clone(), per_frame);
            }
        }
        let stage = self.ds.ints("sim.stage").map(|v| v[rows.clone()].to_vec());
        let flows =
            self.flow_meta.is_some() && part_path(&self.ds.root, ep.episode_index).is_file();
        Ok(EpisodeDetail {
            summary: self.summary(position),
            fps: self.ds.info.fps,
            cameras: self.cameras.clone(),
            panels,
            boxes,
            stage,
            flows,
        })
    }

    fn camera(&self, camera: &str) -> Result<&Camera> {
        self.cameras
            .iter()
            .find(|c| c.key == camera || c.name == camera)
            .ok_or_else(|| ViewError::Usage(format!("no camera '{camera}' in the dataset")))
    }

    /// Frame `t` of the episode at `position` from `camera` (key or short name), as an image
    /// file: PNG (or the stored encoding of an image-stored camera) and its MIME type.
    pub fn frame(
        &self,
        position: usize,
        camera: &str,
        t: usize,
    ) -> Result<(Vec<u8>, &'static str)> {
        let ep = self.position(position)?;
        let cam = self.camera(camera)?.clone();
        if t >= ep.length {
            return Err(ViewError::Usage(format!(
                "frame {t} is past the episode's end ({} frames)",
                ep.length
            )));
        }
        if let Some(images) = self.ds.images(&cam.key) {
            let bytes = images[ep.from_index + t].clone();
            let mime = if bytes.starts_with(&[0xff, 0xd8]) { "image/jpeg" } else { "image/png" };
            return Ok((bytes, mime));
        }
        let ci = self.cameras.iter().position(|c| c.key == cam.key).unwrap_or(0);
        let frames = self.decoded(position, ci)?;
        let n = cam.width * cam.height * 3;
        let available = frames.len() / n.max(1);
        if available == 0 {
            return Err(ViewError::Usage(format!("camera '{}' decoded no frame", cam.key)));
        }
        // A video a little shorter than its episode shows its last frame for the rest.
        let k = t.min(available - 1);
        let image = RgbImage {
            width: cam.width,
            height: cam.height,
            data: frames[k * n..(k + 1) * n].to_vec(),
        };
        let png =
            image.png_bytes().map_err(|e| ViewError::Usage(format!("encoding a frame: {e}")))?;
        Ok((png, "image/png"))
    }

    /// The decoded frames of camera `ci` of the episode at `position` (decoded on first use,
    /// once however many requests ask at the same time).
    fn decoded(&self, position: usize, ci: usize) -> Result<Arc<Vec<u8>>> {
        let slot = {
            let mut cache = self.decoded.lock().unwrap_or_else(|e| e.into_inner());
            match cache.iter().find(|(k, _)| *k == (position, ci)) {
                Some((_, slot)) => slot.clone(),
                None => {
                    let slot: Decoded = Arc::default();
                    cache.push_back(((position, ci), slot.clone()));
                    while cache.len() > CACHED_CAMERAS {
                        cache.pop_front();
                    }
                    slot
                }
            }
        };
        slot.get_or_init(|| self.decode(position, ci).map(Arc::new).map_err(|e| e.to_string()))
            .clone()
            .map_err(ViewError::Usage)
    }

    fn decode(&self, position: usize, ci: usize) -> Result<Vec<u8>> {
        let ep = &self.ds.episodes[position];
        let cam = &self.cameras[ci];
        let (Some(path), Some(video)) =
            (self.ds.video_path(&cam.key, position), ep.videos.get(&cam.key))
        else {
            return Err(ViewError::Usage(format!(
                "episode {} has no video for camera '{}'",
                ep.episode_index, cam.key
            )));
        };
        let segment = Segment {
            from_s: video.from_timestamp,
            frames: ep.length,
            fps: self.ds.info.fps as f64,
        };
        let mut out = Vec::with_capacity(ep.length * cam.width * cam.height * 3);
        decode_segment(&path, segment, cam.width, cam.height, |f| {
            out.extend_from_slice(f);
            Ok(())
        })?;
        Ok(out)
    }

    /// The flows of the clip holding frame `t` of the episode at `position`, per camera;
    /// `None` when the dataset has no flows for it.
    pub fn flows_at(&self, position: usize, t: usize) -> Result<Option<FlowsAt>> {
        let ep = self.position(position)?;
        let Some(meta) = &self.flow_meta else { return Ok(None) };
        let clips = {
            let mut held = self.flows.lock().unwrap_or_else(|e| e.into_inner());
            match &*held {
                Some((p, clips)) if *p == position => clips.clone(),
                _ => {
                    let Some(clips) = load_episode_flows(&self.ds.root, meta, ep.episode_index)?
                    else {
                        return Ok(None);
                    };
                    let clips = Arc::new(clips);
                    *held = Some((position, clips.clone()));
                    clips
                }
            }
        };
        let stride = meta.config.clip_stride.max(1);
        let start = (t.min(ep.length.saturating_sub(1)) / stride) * stride;
        let samples = meta.config.time_samples;
        let end = (start + meta.config.future_offset).min(ep.length.saturating_sub(1));
        let frames =
            sample_frames(end - start + 1, samples).into_iter().map(|k| start + k).collect();
        let mut cameras = BTreeMap::new();
        for (c, key) in meta.cameras.iter().enumerate() {
            let Some(clip) = clips.get(&(ep.from_index + start, c)) else { continue };
            let tracks = clip
                .valid
                .iter()
                .enumerate()
                .filter(|(_, v)| **v)
                .map(|(p, _)| {
                    (0..samples)
                        .map(|s| {
                            let o = (p * samples + s) * 3;
                            [clip.points[o], clip.points[o + 1], clip.points[o + 2]]
                        })
                        .collect()
                })
                .collect();
            cameras.insert(key.clone(), ClipView { usable: clip.usable, tracks });
        }
        Ok(Some(FlowsAt {
            start,
            future_offset: meta.config.future_offset,
            clip_stride: stride,
            frames,
            cameras,
        }))
    }
}

/// Names of a feature's `dim` dimensions from its `names` (a list, or a dict of one list, as
/// LeRobot and DROID write them); `0`, `1`, ... where they are missing.
fn dim_names(names: Option<&Value>, dim: usize) -> Vec<String> {
    let list = match names {
        Some(Value::Array(a)) => Some(a),
        Some(Value::Object(o)) => o.values().find_map(Value::as_array),
        _ => None,
    };
    let list: Vec<String> = list
        .map(|a| {
            a.iter()
                .map(|v| v.as_str().map(str::to_string).unwrap_or_else(|| v.to_string()))
                .collect()
        })
        .unwrap_or_default();
    if list.len() == dim {
        list
    } else {
        (0..dim).map(|d| d.to_string()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dimension_names_come_from_lists_or_dicts_and_fall_back_to_numbers() {
        let list = serde_json::json!(["x", "y"]);
        assert_eq!(dim_names(Some(&list), 2), ["x", "y"]);
        let dict = serde_json::json!({"motors": ["a", "b", "c"]});
        assert_eq!(dim_names(Some(&dict), 3), ["a", "b", "c"]);
        assert_eq!(dim_names(Some(&list), 3), ["0", "1", "2"]);
        assert_eq!(dim_names(None, 1), ["0"]);
    }
}
