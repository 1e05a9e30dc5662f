//! Agreement of a tracker with ground truth (the simulator's exact flows) on a dataset's
//! clips: median position error where both see the point, and precision/recall of the
//! "moving" decision that selects flows for pre-training.

use serde::Serialize;
use vip_data::frames::FrameStore;
use vip_data::LeRobotDataset;

use crate::extract::{grid_queries, is_moving, sample_frames, FlowConfig};
use crate::tracker::{clip_images, Clip, Tracker};
use crate::Result;

/// Agreement figures.
#[derive(Debug, Clone, Serialize)]
pub struct Agreement {
    /// Clips × cameras compared.
    pub clips: usize,
    /// Grid points compared.
    pub points: usize,
    /// Median distance (px) between the two tracks at the stored frames, both visible.
    pub median_error_px: f64,
    /// The same over the flows ground truth calls moving (static points agree trivially).
    pub median_error_moving_px: f64,
    /// Of the flows the tracker calls moving, the fraction ground truth calls moving.
    pub moving_precision: f64,
    /// Of the flows ground truth calls moving, the fraction the tracker finds.
    pub moving_recall: f64,
}

/// Compares `tracker` with `truth` on every clip start of the first `episodes` episodes.
pub fn compare(
    ds: &LeRobotDataset,
    frames: &FrameStore,
    tracker: &mut dyn Tracker,
    truth: &mut dyn Tracker,
    cfg: &FlowConfig,
    episodes: usize,
) -> Result<Agreement> {
    let (mut errors, mut moving_errors, mut tp, mut fp, mut fnn, mut clips, mut points) =
        (Vec::new(), Vec::new(), 0usize, 0usize, 0usize, 0usize, 0usize);
    let grid = grid_queries(frames.width, frames.height, cfg.grid);
    for ep in ds.episodes.iter().take(episodes) {
        for start in (ep.from_index..ep.to_index).step_by(cfg.clip_stride) {
            let end = (start + cfg.future_offset).min(ep.to_index - 1);
            if end <= start {
                continue;
            }
            let all: Vec<usize> = (start..=end).collect();
            let sampled = sample_frames(all.len(), cfg.time_samples);
            for cam in 0..frames.cameras.len() {
                let imgs = clip_images(frames, cam, &all);
                let clip = Clip::of(frames, &imgs, &all, cam);
                let a = tracker.track(&clip, &grid)?;
                let b = truth.track(&clip, &grid)?;
                clips += 1;
                for p in 0..grid.len() {
                    points += 1;
                    let truth_moving = is_moving(&b, p, cfg);
                    match (is_moving(&a, p, cfg), truth_moving) {
                        (true, true) => tp += 1,
                        (true, false) => fp += 1,
                        (false, true) => fnn += 1,
                        _ => {}
                    }
                    for &f in &sampled {
                        if a.vis(f, p) && b.vis(f, p) {
                            let ((x0, y0), (x1, y1)) = (a.pos(f, p), b.pos(f, p));
                            let e = (((x0 - x1).powi(2) + (y0 - y1).powi(2)) as f64).sqrt();
                            errors.push(e);
                            if truth_moving {
                                moving_errors.push(e);
                            }
                        }
                    }
                }
            }
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(|x, y| x.partial_cmp(y).expect("finite"));
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let ratio = |a: usize, b: usize| if a + b == 0 { f64::NAN } else { a as f64 / (a + b) as f64 };
    Ok(Agreement {
        clips,
        points,
        median_error_px: median(&mut errors),
        median_error_moving_px: median(&mut moving_errors),
        moving_precision: ratio(tp, fp),
        moving_recall: ratio(tp, fnn),
    })
}
