//! Writing what the cameras see: PNG files, contact sheets (cameras side by side) and H.264
//! MP4 through the `ffmpeg` program (Debian's `ffmpeg`, installed by `make setup`).
//! Files are written under a temporary name and renamed when complete.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use crate::camera::Frames;
use crate::SimError;

fn output_err(path: &Path, reason: impl ToString) -> SimError {
    SimError::Output { path: path.display().to_string(), reason: reason.to_string() }
}

/// The temporary sibling a file is written to before it is renamed into place.
fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.partial"))
}

fn ensure_parent(path: &Path) -> Result<(), SimError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| output_err(path, e))?;
    }
    Ok(())
}

/// An RGB image, row-major, top row first.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Width (pixels).
    pub width: usize,
    /// Height (pixels).
    pub height: usize,
    /// `height * width * 3` bytes.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// A black image.
    pub fn new(width: usize, height: usize) -> Self {
        Self { width, height, data: vec![0; width * height * 3] }
    }

    /// Copies `src` (of `w` x `h`) with its top-left corner at (x, y), clipping at the edges.
    pub fn blit(&mut self, src: &[u8], w: usize, h: usize, x: usize, y: usize) {
        for row in 0..h.min(self.height.saturating_sub(y)) {
            let n = w.min(self.width.saturating_sub(x)) * 3;
            let d = ((y + row) * self.width + x) * 3;
            self.data[d..d + n].copy_from_slice(&src[row * w * 3..row * w * 3 + n]);
        }
    }

    /// Nearest-neighbour enlargement by an integer factor.
    pub fn upscale(&self, factor: usize) -> RgbImage {
        let f = factor.max(1);
        let mut out = RgbImage::new(self.width * f, self.height * f);
        for y in 0..out.height {
            for x in 0..out.width {
                let s = ((y / f) * self.width + x / f) * 3;
                let d = (y * out.width + x) * 3;
                out.data[d..d + 3].copy_from_slice(&self.data[s..s + 3]);
            }
        }
        out
    }

    /// Writes the image as PNG (atomically).
    pub fn save_png(&self, path: &Path) -> Result<(), SimError> {
        ensure_parent(path)?;
        let tmp = temp_path(path);
        let file = std::fs::File::create(&tmp).map_err(|e| output_err(path, e))?;
        let mut enc =
            png::Encoder::new(std::io::BufWriter::new(file), self.width as u32, self.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|e| output_err(path, e))?;
        w.write_image_data(&self.data).map_err(|e| output_err(path, e))?;
        w.finish().map_err(|e| output_err(path, e))?;
        std::fs::rename(&tmp, path).map_err(|e| output_err(path, e))
    }
}

/// Lays the cameras of one observation out on a grid `columns` wide, with a 2-pixel gap.
pub fn tile_frames(frames: &Frames, columns: usize) -> RgbImage {
    let n = frames.cameras.len();
    let cols = columns.clamp(1, n.max(1));
    let rows = n.div_ceil(cols);
    let gap = 2;
    let (w, h) = (frames.width, frames.height);
    let mut out = RgbImage::new(cols * w + (cols - 1) * gap, rows * h + (rows - 1) * gap);
    out.data.fill(255);
    for (i, cam) in frames.cameras.iter().enumerate() {
        let (c, r) = (i % cols, i / cols);
        out.blit(&cam.rgb, w, h, c * (w + gap), r * (h + gap));
    }
    out
}

/// Video codec of an MP4 written by [`Mp4Writer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VideoCodec {
    /// H.264 (libx264), what vip writes by default.
    #[default]
    H264,
    /// AV1 (libaom), as LeRobot's DROID port uses.
    Av1,
}

impl VideoCodec {
    /// LeRobot's name of the codec (`video.codec` in info.json).
    pub fn name(self) -> &'static str {
        match self {
            VideoCodec::H264 => "h264",
            VideoCodec::Av1 => "av1",
        }
    }

    fn encoder_args(self) -> &'static [&'static str] {
        match self {
            VideoCodec::H264 => &["-c:v", "libx264", "-preset", "veryfast", "-crf", "18"],
            VideoCodec::Av1 => {
                &["-c:v", "libaom-av1", "-cpu-used", "8", "-row-mt", "1", "-crf", "30", "-b:v", "0"]
            }
        }
    }
}

/// Streams RGB frames into an MP4 (constant frame rate, pts = k / fps, a key frame every
/// second) via `ffmpeg`.
pub struct Mp4Writer {
    child: Child,
    path: PathBuf,
    tmp: PathBuf,
    width: usize,
    height: usize,
    frames: usize,
}

impl Mp4Writer {
    /// Starts an H.264 encoder for `width` x `height` frames at `fps`. Odd sizes are padded
    /// by one pixel, as 4:2:0 chroma needs even sides.
    pub fn create(path: &Path, width: usize, height: usize, fps: f64) -> Result<Self, SimError> {
        Self::create_with(path, width, height, fps, VideoCodec::H264)
    }

    /// As [`Mp4Writer::create`] with a chosen codec.
    pub fn create_with(
        path: &Path,
        width: usize,
        height: usize,
        fps: f64,
        codec: VideoCodec,
    ) -> Result<Self, SimError> {
        ensure_parent(path)?;
        let tmp = temp_path(path).with_extension("partial.mp4");
        let child = Command::new("ffmpeg")
            .args(["-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s"])
            .arg(format!("{width}x{height}"))
            .arg("-r")
            .arg(format!("{fps}"))
            .args(["-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-pix_fmt", "yuv420p"])
            .args(codec.encoder_args())
            .arg("-g")
            .arg(format!("{}", fps.round().max(1.0)))
            .args(["-movflags", "+faststart"])
            .arg(&tmp)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| {
                if e.kind() == std::io::ErrorKind::NotFound {
                    output_err(path, "the `ffmpeg` program was not found; run `make setup` (installs Debian's ffmpeg)")
                } else {
                    output_err(path, e)
                }
            })?;
        Ok(Self { child, path: path.to_path_buf(), tmp, width, height, frames: 0 })
    }

    /// Appends one frame (`height * width * 3` RGB bytes).
    pub fn write_frame(&mut self, rgb: &[u8]) -> Result<(), SimError> {
        if rgb.len() != self.width * self.height * 3 {
            return Err(output_err(
                &self.path,
                format!("frame has {} bytes, expected {}", rgb.len(), self.width * self.height * 3),
            ));
        }
        let stdin =
            self.child.stdin.as_mut().ok_or_else(|| output_err(&self.path, "encoder closed"))?;
        stdin.write_all(rgb).map_err(|e| output_err(&self.path, format!("ffmpeg stopped: {e}")))?;
        self.frames += 1;
        Ok(())
    }

    /// Frames written so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Bytes of the partial file on disk so far (the encoder buffers a little).
    pub fn bytes_on_disk(&self) -> u64 {
        std::fs::metadata(&self.tmp).map(|m| m.len()).unwrap_or(0)
    }

    /// Finishes the file and moves it into place; returns the number of frames.
    pub fn finish(mut self) -> Result<usize, SimError> {
        drop(self.child.stdin.take());
        let out = self.child.wait_with_output().map_err(|e| output_err(&self.path, e))?;
        if !out.status.success() {
            let _ = std::fs::remove_file(&self.tmp);
            let msg = String::from_utf8_lossy(&out.stderr);
            return Err(output_err(
                &self.path,
                format!("ffmpeg failed: {}", msg.lines().next().unwrap_or("no message")),
            ));
        }
        std::fs::rename(&self.tmp, &self.path).map_err(|e| output_err(&self.path, e))?;
        Ok(self.frames)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::CameraImage;

    #[test]
    fn tiling_places_cameras_on_a_grid() {
        let cam = |v: u8| CameraImage { rgb: vec![v; 4 * 3 * 3], depth: None, segmentation: None };
        let frames =
            Frames { width: 4, height: 3, cameras: vec![cam(10), cam(20), cam(30), cam(40)] };
        let img = tile_frames(&frames, 2);
        assert_eq!((img.width, img.height), (10, 8));
        let px = |x: usize, y: usize| img.data[(y * img.width + x) * 3];
        assert_eq!(px(0, 0), 10);
        assert_eq!(px(6, 0), 20);
        assert_eq!(px(4, 0), 255, "gap");
        assert_eq!(px(0, 5), 30);
        assert_eq!(px(9, 7), 40);
    }
}
