//! Episode videos: the policy cameras side by side with the instruction box drawn in, one
//! MP4 per recorded episode in `out_dir/videos/`.

use std::path::PathBuf;

use vip_data::media::{Mp4Writer, RgbImage};
use vip_sim::camera::CameraImage;
use vip_sim::env::CONTROL_HZ;

use super::config::EvalConfig;
use crate::error::Result;

/// The video of one episode, started at its first frame.
pub(super) struct EpisodeVideo {
    path: Option<PathBuf>,
    writer: Option<Mp4Writer>,
}

impl EpisodeVideo {
    /// The video of episode `k` (seed `seed`), in `cfg.out_dir/videos/`.
    pub fn new(cfg: &EvalConfig, k: usize, seed: u64) -> Self {
        let path = cfg.out_dir.as_ref().map(|d| {
            d.join("videos").join(format!("{}_episode{:04}_seed{seed}.mp4", cfg.task.name(), k))
        });
        Self { path, writer: None }
    }

    /// Appends a frame.
    pub fn frame(&mut self, tile: &RgbImage) -> Result<()> {
        let writer = match &mut self.writer {
            Some(w) => w,
            None => {
                let path = self.path.as_ref().expect("checked: out_dir set");
                self.writer.insert(Mp4Writer::create(path, tile.width, tile.height, CONTROL_HZ)?)
            }
        };
        writer.write_frame(&tile.data)?;
        Ok(())
    }

    /// Finishes the file; its path, if any frame was written.
    pub fn finish(self) -> Result<Option<String>> {
        match self.writer {
            Some(w) => {
                w.finish()?;
                Ok(self.path.map(|p| p.display().to_string()))
            }
            None => Ok(None),
        }
    }
}

/// The policy cameras side by side, with the instruction box drawn on the crop camera.
pub(super) fn draw_tiles(
    frames: &[CameraImage],
    (width, height): (usize, usize),
    crop_camera: usize,
    draw_box: bool,
    bbox: [f32; 4],
) -> RgbImage {
    let mut out = RgbImage::new(width * frames.len(), height);
    for (i, f) in frames.iter().enumerate() {
        out.blit(&f.rgb, width, height, i * width, 0);
    }
    if draw_box {
        let px = |v: f32, n: usize| ((v * n as f32) as usize).min(n - 1);
        let (x1, y1, x2, y2) =
            (px(bbox[0], width), px(bbox[1], height), px(bbox[2], width), px(bbox[3], height));
        let off = crop_camera * width;
        let mut put = |x: usize, y: usize| {
            let i = (y * out.width + off + x) * 3;
            out.data[i..i + 3].copy_from_slice(&[255, 255, 0]);
        };
        for x in x1..=x2 {
            put(x, y1);
            put(x, y2);
        }
        for y in y1..=y2 {
            put(x1, y);
            put(x2, y);
        }
    }
    out
}
