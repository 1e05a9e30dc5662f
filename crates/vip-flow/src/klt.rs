//! Pyramidal Lucas–Kanade tracking (crate `optical-flow-lk`) chained frame to frame, with a
//! forward–backward round-trip check and a patch-correlation check against the query frame:
//! the round trip alone keeps points that an object slid over, correlation catches them.
//! A point that fails either check is invisible from then on.

use image::GrayImage;
use optical_flow_lk::{TrackParams, TrackStatus, TrackerContext, DEFAULT_MIN_EIGEN_THRESHOLD};

use crate::tracker::{Clip, Query, Tracker, Tracks};

/// Settings of the KLT tracker.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KltConfig {
    /// Search window side (odd, pixels).
    pub window: usize,
    /// Pyramid levels.
    pub levels: usize,
    /// Iterations per level.
    pub max_iterations: usize,
    /// Largest forward–backward round-trip error (pixels).
    pub fb_threshold: f32,
    /// Smallest normalised cross-correlation with the query patch.
    pub ncc_threshold: f32,
    /// Side of the correlation patch (odd, pixels).
    pub patch: usize,
}

impl Default for KltConfig {
    fn default() -> Self {
        Self {
            window: 15,
            levels: 3,
            max_iterations: 30,
            fb_threshold: 0.7,
            ncc_threshold: 0.8,
            patch: 9,
        }
    }
}

/// The KLT tracker.
pub struct KltTracker {
    /// Its settings.
    pub config: KltConfig,
    ctx: TrackerContext,
}

impl Default for KltTracker {
    fn default() -> Self {
        Self::new(KltConfig::default())
    }
}

impl KltTracker {
    /// A tracker with `config`.
    pub fn new(config: KltConfig) -> Self {
        Self { config, ctx: TrackerContext::new() }
    }
}

/// Luma of an RGB frame.
pub fn to_gray(rgb: &[u8], width: usize, height: usize) -> GrayImage {
    let mut g = GrayImage::new(width as u32, height as u32);
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        let y = (0.299 * px[0] as f32 + 0.587 * px[1] as f32 + 0.114 * px[2] as f32).round() as u8;
        g.as_mut()[i] = y;
    }
    g
}

fn sample(g: &GrayImage, x: f32, y: f32) -> f32 {
    let (w, h) = (g.width() as i64, g.height() as i64);
    let (x0, y0) = (x.floor() as i64, y.floor() as i64);
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let px = |xx: i64, yy: i64| {
        g.as_raw()[(yy.clamp(0, h - 1) * w + xx.clamp(0, w - 1)) as usize] as f32
    };
    px(x0, y0) * (1.0 - fx) * (1.0 - fy)
        + px(x0 + 1, y0) * fx * (1.0 - fy)
        + px(x0, y0 + 1) * (1.0 - fx) * fy
        + px(x0 + 1, y0 + 1) * fx * fy
}

/// Bilinear patch of side `n` centred on (x, y).
pub fn patch(g: &GrayImage, x: f32, y: f32, n: usize) -> Vec<f32> {
    let r = (n / 2) as f32;
    let mut out = Vec::with_capacity(n * n);
    for j in 0..n {
        for i in 0..n {
            out.push(sample(g, x - r + i as f32, y - r + j as f32));
        }
    }
    out
}

/// Normalised cross-correlation of two patches (1 for flat identical patches).
pub fn ncc(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len() as f32;
    let (ma, mb) = (a.iter().sum::<f32>() / n, b.iter().sum::<f32>() / n);
    let (mut num, mut da, mut db) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        num += (x - ma) * (y - mb);
        da += (x - ma) * (x - ma);
        db += (y - mb) * (y - mb);
    }
    if da < 1e-3 && db < 1e-3 {
        return if (ma - mb).abs() < 8.0 { 1.0 } else { 0.0 };
    }
    num / (da.sqrt() * db.sqrt()).max(1e-6)
}

impl Tracker for KltTracker {
    fn name(&self) -> String {
        "klt".into()
    }

    fn track(&mut self, clip: &Clip, queries: &[Query]) -> crate::Result<Tracks> {
        let cfg = self.config;
        let n_frames = clip.frames.len();
        let mut tracks = Tracks::new(n_frames, queries.len());
        if n_frames == 0 || queries.is_empty() {
            return Ok(tracks);
        }
        let gray: Vec<GrayImage> =
            clip.frames.iter().map(|f| to_gray(f, clip.width, clip.height)).collect();
        let params = TrackParams {
            window_size: cfg.window | 1,
            max_iterations: cfg.max_iterations,
            min_eigen_threshold: DEFAULT_MIN_EIGEN_THRESHOLD,
        };
        let (w, h) = (clip.width as f32, clip.height as f32);
        // Points join at their query frame; until then they are invisible.
        let mut pos: Vec<(f32, f32)> = queries.iter().map(|q| (q.x, q.y)).collect();
        let mut alive = vec![false; queries.len()];
        let mut templates: Vec<Vec<f32>> = vec![Vec::new(); queries.len()];
        for t in 0..n_frames {
            if t > 0 {
                self.ctx.prepare(&gray[t - 1], &gray[t], cfg.levels);
                let idx: Vec<usize> = (0..queries.len()).filter(|&i| alive[i]).collect();
                let pts: Vec<(f32, f32)> = idx.iter().map(|&i| pos[i]).collect();
                if !pts.is_empty() {
                    let res = self.ctx.track_fb(&pts, None, params, cfg.fb_threshold).to_vec();
                    for (k, &i) in idx.iter().enumerate() {
                        let r = res[k];
                        let inside = r.pos.0 >= 0.0
                            && r.pos.1 >= 0.0
                            && r.pos.0 <= w - 1.0
                            && r.pos.1 <= h - 1.0;
                        if r.status != TrackStatus::Tracked || !inside {
                            alive[i] = false;
                            continue;
                        }
                        pos[i] = r.pos;
                        if ncc(&templates[i], &patch(&gray[t], r.pos.0, r.pos.1, cfg.patch))
                            < cfg.ncc_threshold
                        {
                            alive[i] = false;
                        }
                    }
                }
            }
            for (i, q) in queries.iter().enumerate() {
                if q.t == t {
                    alive[i] = true;
                    pos[i] = (q.x, q.y);
                    templates[i] = patch(&gray[t], q.x, q.y, cfg.patch);
                }
                tracks.set(t, i, pos[i], alive[i] && t >= q.t);
            }
        }
        Ok(tracks)
    }
}
