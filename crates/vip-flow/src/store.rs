//! The `flows/` sidecar of a dataset, and the driver that fills it.
//!
//! ```text
//! flows/meta.json                      tracker, configuration, cameras, image size
//! flows/parts/episode-000042.parquet   one file per episode, written atomically
//! flows/complete.json                  written last, once every episode has its part
//! ```
//! Each part has one row per (clip start, camera): `index` (dataset row of frame t),
//! `episode_index`, `frame_index`, `camera`, `usable`, `moving`, `points`
//! (`[budget * time_samples * 3]`) and `valid` (`[budget]`, 0/1). Existing parts are kept,
//! so an interrupted run resumes; `--shard I/N` takes the episodes whose position is I mod N,
//! so many machines can share a large dataset, each writing its own parts.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use vip_core::fs::{publish, remove_temporaries, temp_sibling, write_atomic};
use vip_data::arrow_io::{
    bool_array, f32_vector_array, i64_array, read_columns, write_columns, Column,
};
use vip_data::frames::FrameStore;
use vip_data::LeRobotDataset;

use crate::extract::{extract_clip, sample_frames, ClipFlows, FlowConfig};
use crate::tracker::{clip_images, Clip, Tracker};
use crate::{FlowError, Result};

/// Contents of `flows/meta.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlowMeta {
    /// Layout version of the sidecar.
    pub format: u32,
    /// Tracker name (`klt`, `sim`, `onnx:…`).
    pub tracker: String,
    /// Camera features, in `camera` index order.
    pub cameras: Vec<String>,
    /// Frame width the flows were computed at (pixels).
    pub width: usize,
    /// Frame height.
    pub height: usize,
    /// Extraction settings.
    pub config: FlowConfig,
}

/// Flows of one clip start and camera, as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredClip {
    /// Dataset row of frame t.
    pub index: usize,
    /// Camera position in [`FlowMeta::cameras`].
    pub camera: usize,
    /// The flows.
    pub flows: ClipFlows,
}

/// Path of the sidecar folder of a dataset.
pub fn flows_dir(dataset: &Path) -> PathBuf {
    dataset.join("flows")
}

/// The flows part file of episode `episode_index` of `dataset`.
pub fn part_path(dataset: &Path, episode_index: i64) -> PathBuf {
    flows_dir(dataset).join("parts").join(format!("episode-{episode_index:06}.parquet"))
}

/// `flows/complete.json`, written last by the extraction that leaves every episode of the
/// dataset with its part: what `vip experiment` takes for "the flows stage is done".
pub const COMPLETE_FILE: &str = "complete.json";

/// The episode indices of `ds` that have no flows part yet (empty: the flows are complete).
pub fn missing_episodes(ds: &LeRobotDataset) -> Vec<i64> {
    ds.episodes
        .iter()
        .map(|e| e.episode_index)
        .filter(|&i| !part_path(&ds.root, i).exists())
        .collect()
}

/// Reads `flows/meta.json`.
pub fn load_meta(dataset: &Path) -> Result<FlowMeta> {
    let path = flows_dir(dataset).join("meta.json");
    let text = std::fs::read_to_string(&path).map_err(|e| {
        FlowError::Usage(format!(
            "{}: {e}; run `vip flows --dataset {}` first",
            path.display(),
            dataset.display()
        ))
    })?;
    serde_json::from_str(&text).map_err(|e| FlowError::Usage(format!("{}: {e}", path.display())))
}

/// Progress of an extraction run.
#[derive(Debug, Clone, Serialize)]
pub struct ExtractSummary {
    /// Episodes of this shard processed now.
    pub episodes_done: usize,
    /// Episodes of this shard already present (resumed).
    pub episodes_skipped: usize,
    /// Clips × cameras processed now.
    pub clips: usize,
    /// Of those, usable for pre-training.
    pub usable: usize,
    /// Episodes of the whole dataset with a part on disk.
    pub episodes_complete: usize,
    /// Episodes in the dataset.
    pub episodes_total: usize,
    /// Wall time (s).
    pub seconds: f64,
}

/// What [`extract_dataset`] does: with which settings and tracker, which shard, how many workers.
#[derive(Debug, Clone, Copy)]
pub struct ExtractPlan<'a> {
    /// Flow settings (recorded in `meta.json`; a resumed extraction must use the same).
    pub config: &'a FlowConfig,
    /// The tracker's name (recorded in `meta.json`).
    pub tracker: &'a str,
    /// Shard `(I, N)`: the episodes whose position modulo N is I.
    pub shard: (usize, usize),
    /// Episodes processed in parallel, each worker with its own tracker.
    pub workers: usize,
}

/// Extracts flows for the episodes of the plan's shard, each worker with its own tracker from
/// `make_tracker` (called on the worker's thread).
pub fn extract_dataset(
    ds: Arc<LeRobotDataset>,
    frames: Arc<FrameStore>,
    plan: &ExtractPlan,
    make_tracker: &(dyn Fn() -> Result<Box<dyn Tracker>> + Sync),
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<ExtractSummary> {
    let ExtractPlan { config: cfg, tracker: tracker_name, shard, workers } = *plan;
    let t0 = std::time::Instant::now();
    let (si, sn) = shard;
    if sn == 0 || si >= sn {
        return Err(FlowError::Usage(format!("--shard {si}/{sn}: expected I/N with 0 <= I < N")));
    }
    if cfg.future_offset == 0
        || cfg.time_samples < 2
        || cfg.budget == 0
        || cfg.grid == 0
        || cfg.clip_stride == 0
    {
        return Err(FlowError::Usage("flow settings: future offset, budget, grid and stride must be positive, time samples at least 2".into()));
    }
    let root = ds.root.clone();
    let meta = FlowMeta {
        format: 1,
        tracker: tracker_name.into(),
        cameras: frames.cameras.clone(),
        width: frames.width,
        height: frames.height,
        config: cfg.clone(),
    };
    std::fs::create_dir_all(flows_dir(&root).join("parts"))
        .map_err(|e| FlowError::Usage(format!("{}: {e}", flows_dir(&root).display())))?;
    let meta_path = flows_dir(&root).join("meta.json");
    match load_meta(&root) {
        Ok(existing) if existing != meta => {
            return Err(FlowError::Usage(format!(
                "{} was made with other settings (tracker {}, {} cameras, {}x{}); remove {} to start over",
                meta_path.display(),
                existing.tracker,
                existing.cameras.len(),
                existing.width,
                existing.height,
                flows_dir(&root).display()
            )))
        }
        Ok(_) => {}
        Err(_) => {
            let text = serde_json::to_string_pretty(&meta).expect("meta serialises");
            write_atomic(&meta_path, text.as_bytes())
                .map_err(|e| FlowError::Usage(format!("{}: {e}", meta_path.display())))?;
        }
    }
    let mine: Vec<usize> = (0..ds.episodes.len()).filter(|e| e % sn == si).collect();
    let todo: Vec<usize> = mine
        .iter()
        .copied()
        .filter(|&e| !part_path(&root, ds.episodes[e].episode_index).exists())
        .collect();
    let skipped = mine.len() - todo.len();
    let marker = flows_dir(&root).join(COMPLETE_FILE);
    if !todo.is_empty() {
        remove_file_if_any(&marker)?;
    }
    if sn == 1 {
        // One writer: what an earlier, killed run left half-written can go (with shards, another
        // machine may be writing its own temporaries into the same folder).
        remove_temporaries(&flows_dir(&root).join("parts"));
    }
    let done = AtomicUsize::new(0);
    let clips = AtomicUsize::new(0);
    let usable = AtomicUsize::new(0);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(workers.max(1))
        .build()
        .map_err(|e| FlowError::Usage(e.to_string()))?;
    pool.install(|| {
        todo.par_iter()
            .map_init(make_tracker, |tracker, &e| -> Result<()> {
                let tracker = tracker.as_mut().map_err(|err| FlowError::Usage(err.to_string()))?;
                let out = extract_episode(&ds, &frames, tracker.as_mut(), cfg, e)?;
                clips.fetch_add(out.len(), Ordering::Relaxed);
                usable.fetch_add(out.iter().filter(|c| c.flows.usable).count(), Ordering::Relaxed);
                write_part(&root, &ds, e, &out, cfg)?;
                let d = done.fetch_add(1, Ordering::Relaxed) + 1;
                progress(d, todo.len());
                Ok(())
            })
            .collect::<Result<Vec<()>>>()
    })?;
    let complete = ds.episodes.len() - missing_episodes(&ds).len();
    if complete == ds.episodes.len() {
        let text = format!("{{\"episodes\": {complete}}}\n");
        write_atomic(&marker, text.as_bytes())
            .map_err(|e| FlowError::Usage(format!("{}: {e}", marker.display())))?;
    }
    Ok(ExtractSummary {
        episodes_done: todo.len(),
        episodes_skipped: skipped,
        clips: clips.into_inner(),
        usable: usable.into_inner(),
        episodes_complete: complete,
        episodes_total: ds.episodes.len(),
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// Flows of every clip start and camera of one episode (position `e` in `ds.episodes`).
pub fn extract_episode(
    ds: &LeRobotDataset,
    frames: &FrameStore,
    tracker: &mut dyn Tracker,
    cfg: &FlowConfig,
    e: usize,
) -> Result<Vec<StoredClip>> {
    let ep = &ds.episodes[e];
    let mut rng = ChaCha8Rng::seed_from_u64(ep.episode_index as u64 ^ 0xF10E);
    let mut out = Vec::new();
    for start in (ep.from_index..ep.to_index).step_by(cfg.clip_stride) {
        let end = (start + cfg.future_offset).min(ep.to_index - 1);
        let all: Vec<usize> = (start..=end).collect();
        let sampled_rel = sample_frames(all.len(), cfg.time_samples);
        let (rows, sampled): (Vec<usize>, Vec<usize>) = if tracker.chains() {
            (all.clone(), sampled_rel.clone())
        } else {
            (sampled_rel.iter().map(|&k| all[k]).collect(), (0..sampled_rel.len()).collect())
        };
        for cam in 0..frames.cameras.len() {
            let imgs = clip_images(frames, cam, &rows);
            let clip = Clip::of(frames, &imgs, &rows, cam);
            let flows = if rows.len() < 2 {
                ClipFlows {
                    usable: false,
                    moving: 0,
                    points: vec![0.0; cfg.budget * cfg.time_samples * 3],
                    valid: vec![false; cfg.budget],
                }
            } else {
                extract_clip(tracker, &clip, &sampled, cfg, &mut rng)?
            };
            out.push(StoredClip { index: start, camera: cam, flows });
        }
    }
    Ok(out)
}

fn write_part(
    root: &Path,
    ds: &LeRobotDataset,
    e: usize,
    clips: &[StoredClip],
    cfg: &FlowConfig,
) -> Result<()> {
    let ep = &ds.episodes[e];
    let path = part_path(root, ep.episode_index);
    let tmp = temp_sibling(&path);
    let n = clips.len();
    let points: Vec<f32> = clips.iter().flat_map(|c| c.flows.points.iter().copied()).collect();
    let valid: Vec<f32> =
        clips.iter().flat_map(|c| c.flows.valid.iter().map(|&v| f32::from(u8::from(v)))).collect();
    let cols = vec![
        ("index".to_string(), i64_array(&clips.iter().map(|c| c.index as i64).collect::<Vec<_>>())),
        ("episode_index".to_string(), i64_array(&vec![ep.episode_index; n])),
        (
            "frame_index".to_string(),
            i64_array(&clips.iter().map(|c| (c.index - ep.from_index) as i64).collect::<Vec<_>>()),
        ),
        (
            "camera".to_string(),
            i64_array(&clips.iter().map(|c| c.camera as i64).collect::<Vec<_>>()),
        ),
        (
            "usable".to_string(),
            bool_array(&clips.iter().map(|c| c.flows.usable).collect::<Vec<_>>()),
        ),
        (
            "moving".to_string(),
            i64_array(&clips.iter().map(|c| c.flows.moving as i64).collect::<Vec<_>>()),
        ),
        ("points".to_string(), f32_vector_array(&points, cfg.budget * cfg.time_samples * 3)),
        ("valid".to_string(), f32_vector_array(&valid, cfg.budget)),
    ];
    // write_columns syncs the file; readers list `*.parquet` only, so never see the temporary.
    write_columns(&tmp, cols, Default::default())?;
    publish(&tmp, &path).map_err(|err| FlowError::Usage(format!("{}: {err}", path.display())))
}

/// All stored flows of a dataset, by (dataset row of frame t, camera).
pub struct FlowSidecar {
    /// The meta file.
    pub meta: FlowMeta,
    /// Clips by (row, camera).
    pub clips: BTreeMap<(usize, usize), ClipFlows>,
}

impl FlowSidecar {
    /// Loads every part under `dataset/flows/`.
    pub fn open(dataset: &Path) -> Result<Self> {
        let meta = load_meta(dataset)?;
        let dir = flows_dir(dataset).join("parts");
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .map_err(|e| FlowError::Usage(format!("{}: {e}", dir.display())))?
            .flatten()
            .map(|d| d.path())
            .filter(|p| p.extension().is_some_and(|e| e == "parquet"))
            .collect();
        files.sort();
        let mut clips = BTreeMap::new();
        for f in files {
            read_part(&f, &meta, &mut clips)?;
        }
        Ok(Self { meta, clips })
    }

    /// Dataset rows whose clip is usable in at least one camera (the pre-training rows).
    pub fn usable_rows(&self) -> Vec<usize> {
        let mut rows: Vec<usize> =
            self.clips.iter().filter(|(_, c)| c.usable).map(|((r, _), _)| *r).collect();
        rows.dedup();
        rows
    }
}

/// The flows of one episode (its part file), by (dataset row of frame t, camera); `None` when
/// the episode has no part yet. What a viewer reads for the episode in view.
pub fn load_episode_flows(
    dataset: &Path,
    meta: &FlowMeta,
    episode_index: i64,
) -> Result<Option<BTreeMap<(usize, usize), ClipFlows>>> {
    let path = part_path(dataset, episode_index);
    if !path.is_file() {
        return Ok(None);
    }
    let mut clips = BTreeMap::new();
    read_part(&path, meta, &mut clips)?;
    Ok(Some(clips))
}

/// Adds the clips of the part file `f` to `clips`.
fn read_part(
    f: &Path,
    meta: &FlowMeta,
    clips: &mut BTreeMap<(usize, usize), ClipFlows>,
) -> Result<()> {
    let (b, s) = (meta.config.budget, meta.config.time_samples);
    let (cols, _) = read_columns(f)?;
    let get = |n: &str| cols.iter().find(|(k, _)| k == n).map(|(_, c)| c);
    let bad = || {
        FlowError::Usage(format!(
            "{}: not a flows part (columns missing or mis-sized)",
            f.display()
        ))
    };
    let (
        Some(Column::I64(index)),
        Some(Column::I64(camera)),
        Some(Column::Bool(usable)),
        Some(Column::I64(moving)),
    ) = (get("index"), get("camera"), get("usable"), get("moving"))
    else {
        return Err(bad());
    };
    let (
        Some(Column::F32 { dim: pd, values: points }),
        Some(Column::F32 { dim: vd, values: valid }),
    ) = (get("points"), get("valid"))
    else {
        return Err(bad());
    };
    if *pd != b * s * 3 || *vd != b {
        return Err(bad());
    }
    for r in 0..index.len() {
        clips.insert(
            (index[r] as usize, camera[r] as usize),
            ClipFlows {
                usable: usable[r],
                moving: moving[r] as usize,
                points: points[r * pd..(r + 1) * pd].to_vec(),
                valid: valid[r * vd..(r + 1) * vd].iter().map(|&v| v > 0.5).collect(),
            },
        );
    }
    Ok(())
}

fn remove_file_if_any(path: &Path) -> Result<()> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            Err(FlowError::Usage(format!("{}: {e}", path.display())))
        }
        _ => Ok(()),
    }
}
