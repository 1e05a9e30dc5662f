//! The two-stage extraction of sparse moving-point flows for one clip (frame t to t+K).
//!
//! 1. Track a uniform grid from frame t; a flow *moves* when it is visible on at least
//!    `min_visible_fraction` of the frames and its largest displacement from the start is at
//!    least `min_motion_px`. Fewer than `min_moving` moving flows: the clip is unusable.
//! 2. Sample `extra_per_point` points within `extra_radius_px` of each moving start point,
//!    track them too, and keep up to `budget` moving flows (grid ones first), padded with a
//!    validity mask. Trajectories are stored at `time_samples` frames spread over the clip.

use rand::seq::SliceRandom;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::tracker::{Clip, Query, Tracker, Tracks};
use crate::Result;

/// Settings of flow extraction (recorded in the sidecar's meta file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlowConfig {
    /// K: frames from the current to the future frame.
    pub future_offset: usize,
    /// Frames of each stored trajectory (spread evenly over t..t+K, both ends included).
    pub time_samples: usize,
    /// Grid points per side (grid² queries).
    pub grid: usize,
    /// Displacement (pixels) a flow must reach to count as moving.
    pub min_motion_px: f32,
    /// Fraction of frames a flow must be visible on.
    pub min_visible_fraction: f32,
    /// Fewest moving flows for a usable clip.
    pub min_moving: usize,
    /// Extra points sampled around each moving point.
    pub extra_per_point: usize,
    /// Radius (pixels) of the extra points.
    pub extra_radius_px: f32,
    /// Points kept per clip and camera.
    pub budget: usize,
    /// A clip starts every `clip_stride` frames.
    pub clip_stride: usize,
}

impl Default for FlowConfig {
    fn default() -> Self {
        Self {
            future_offset: 30,
            time_samples: 8,
            grid: 12,
            min_motion_px: 2.0,
            min_visible_fraction: 0.6,
            min_moving: 3,
            extra_per_point: 3,
            extra_radius_px: 4.0,
            budget: 64,
            clip_stride: 5,
        }
    }
}

/// Flows of one clip and camera.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipFlows {
    /// At least `min_moving` moving flows were found.
    pub usable: bool,
    /// Moving flows found (before the budget).
    pub moving: usize,
    /// `[budget, time_samples, 3]`: x / width, y / height, visibility (0 or 1).
    pub points: Vec<f32>,
    /// `[budget]`: which of the points are real.
    pub valid: Vec<bool>,
}

/// Frames (clip-relative) at which trajectories are stored.
pub fn sample_frames(clip_len: usize, samples: usize) -> Vec<usize> {
    let last = clip_len.saturating_sub(1);
    if samples <= 1 {
        return vec![0];
    }
    (0..samples).map(|s| ((s * last) as f32 / (samples - 1) as f32).round() as usize).collect()
}

/// Is flow `p` moving under `cfg`? Returns the largest displacement when it is.
pub fn is_moving(tracks: &Tracks, p: usize, cfg: &FlowConfig) -> bool {
    let (x0, y0) = tracks.pos(0, p);
    if !tracks.vis(0, p) {
        return false;
    }
    let mut visible = 0;
    let mut max_d = 0.0f32;
    for t in 0..tracks.frames {
        if tracks.vis(t, p) {
            visible += 1;
            let (x, y) = tracks.pos(t, p);
            max_d = max_d.max(((x - x0).powi(2) + (y - y0).powi(2)).sqrt());
        }
    }
    visible as f32 >= cfg.min_visible_fraction * tracks.frames as f32 && max_d >= cfg.min_motion_px
}

/// Border (pixels) kept free of grid points: a KLT window must fit around them.
pub const GRID_MARGIN_PX: f32 = 8.0;

/// Uniform grid (cell centres) over the image inset by [`GRID_MARGIN_PX`].
pub fn grid_queries(width: usize, height: usize, n: usize) -> Vec<Query> {
    let m = GRID_MARGIN_PX.min(width as f32 / 4.0).min(height as f32 / 4.0);
    let (sw, sh) = ((width as f32 - 2.0 * m) / n as f32, (height as f32 - 2.0 * m) / n as f32);
    let mut q = Vec::with_capacity(n * n);
    for j in 0..n {
        for i in 0..n {
            q.push(Query {
                t: 0,
                x: m + (i as f32 + 0.5) * sw - 0.5,
                y: m + (j as f32 + 0.5) * sh - 0.5,
            });
        }
    }
    q
}

/// Extracts the flows of one clip. `clip.frames` are the frames the tracker needs: every
/// frame t..=t+K for chaining trackers, or just the sampled ones (see `sample_frames`) for
/// trackers that do not chain; `sampled` maps the stored samples onto `clip.frames`.
pub fn extract_clip(
    tracker: &mut dyn Tracker,
    clip: &Clip,
    sampled: &[usize],
    cfg: &FlowConfig,
    rng: &mut impl Rng,
) -> Result<ClipFlows> {
    let grid = grid_queries(clip.width, clip.height, cfg.grid);
    let tracks = tracker.track(clip, &grid)?;
    let moving: Vec<usize> = (0..grid.len()).filter(|&p| is_moving(&tracks, p, cfg)).collect();
    let n_pts = cfg.budget * cfg.time_samples * 3;
    if moving.len() < cfg.min_moving {
        return Ok(ClipFlows {
            usable: false,
            moving: moving.len(),
            points: vec![0.0; n_pts],
            valid: vec![false; cfg.budget],
        });
    }
    // Stage two: extra points around the moving ones.
    let mut extra = Vec::with_capacity(moving.len() * cfg.extra_per_point);
    for &p in &moving {
        let q = grid[p];
        for _ in 0..cfg.extra_per_point {
            let a = rng.gen_range(0.0..std::f32::consts::TAU);
            let r = cfg.extra_radius_px * rng.gen_range(0.0f32..1.0).sqrt();
            let x = (q.x + r * a.cos()).clamp(0.0, clip.width as f32 - 1.0);
            let y = (q.y + r * a.sin()).clamp(0.0, clip.height as f32 - 1.0);
            extra.push(Query { t: 0, x, y });
        }
    }
    let extra_tracks = if extra.is_empty() { None } else { Some(tracker.track(clip, &extra)?) };
    let mut kept: Vec<(&Tracks, usize)> = moving.iter().map(|&p| (&tracks, p)).collect();
    let mut extras: Vec<(&Tracks, usize)> = match &extra_tracks {
        Some(t) => (0..extra.len()).filter(|&p| is_moving(t, p, cfg)).map(|p| (t, p)).collect(),
        None => Vec::new(),
    };
    let total_moving = kept.len() + extras.len();
    if kept.len() > cfg.budget {
        kept.shuffle(rng);
        kept.truncate(cfg.budget);
    } else {
        extras.shuffle(rng);
        extras.truncate(cfg.budget - kept.len());
        kept.extend(extras);
    }
    let mut points = vec![0.0; n_pts];
    let mut valid = vec![false; cfg.budget];
    for (k, (t, p)) in kept.iter().enumerate() {
        valid[k] = true;
        for (s, &f) in sampled.iter().enumerate() {
            let (x, y) = t.pos(f, *p);
            let o = (k * cfg.time_samples + s) * 3;
            points[o] = (x + 0.5) / clip.width as f32;
            points[o + 1] = (y + 0.5) / clip.height as f32;
            points[o + 2] = f32::from(u8::from(t.vis(f, *p)));
        }
    }
    Ok(ClipFlows { usable: true, moving: total_moving, points, valid })
}
