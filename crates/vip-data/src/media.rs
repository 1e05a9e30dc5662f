//! Writing images and videos: PNG files, contact sheets (images side by side) and H.264 or AV1
//! MP4 through the `ffmpeg` program (Debian's `ffmpeg`, installed by `make setup`); reading
//! them back is [`crate::video`]. Files are written under [`temp_sibling`] names and
//! [`publish`]ed when complete.

use std::ffi::OsStr;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{ChildStdin, Command, Stdio};
use std::time::Duration;

use vip_core::fs::{publish, temp_sibling, write_atomic};

use crate::error::{DataError, Result};
use crate::video::{time_limit, Watched};

fn video_err(path: &Path, msg: impl ToString) -> DataError {
    DataError::Video { path: path.to_path_buf(), msg: msg.to_string() }
}

fn ensure_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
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

    /// The image as PNG bytes.
    pub fn png_bytes(&self) -> std::result::Result<Vec<u8>, png::EncodingError> {
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header()?;
        w.write_image_data(&self.data)?;
        w.finish()?;
        Ok(out)
    }

    /// Writes the image as PNG ([`write_atomic`]), creating its folder.
    pub fn save_png(&self, path: &Path) -> Result<()> {
        ensure_parent(path)?;
        let bytes = self.png_bytes().map_err(|e| DataError::io(path, e.into()))?;
        write_atomic(path, &bytes).map_err(|e| DataError::io(path, e))
    }

    /// Lays out `images` (each `width` x `height` RGB) on a grid `columns` wide, with a
    /// 2-pixel white gap: a contact sheet of cameras.
    pub fn tile(images: &[&[u8]], width: usize, height: usize, columns: usize) -> RgbImage {
        let n = images.len();
        let cols = columns.clamp(1, n.max(1));
        let rows = n.div_ceil(cols);
        let gap = 2;
        let (w, h) = (width, height);
        let mut out = RgbImage::new(cols * w + (cols - 1) * gap, rows * h + (rows - 1) * gap);
        out.data.fill(255);
        for (i, rgb) in images.iter().enumerate() {
            let (c, r) = (i % cols, i / cols);
            out.blit(rgb, w, h, c * (w + gap), r * (h + gap));
        }
        out
    }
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
/// second) via `ffmpeg`. ffmpeg must take each frame within 60 s and finish within 60 s +
/// 0.1 s per frame ([`crate::video::TIMEOUT_ENV`] replaces both), or it is killed and the
/// call fails; the time between frames is the caller's and is not limited.
pub struct Mp4Writer {
    child: Watched,
    stdin: Option<ChildStdin>,
    path: PathBuf,
    tmp: PathBuf,
    width: usize,
    height: usize,
    frames: usize,
    /// Replaces both limits (tests).
    limit: Option<Duration>,
}

/// How [`Mp4Writer::spawn`] starts the encoder.
#[derive(Debug, Clone, Copy, Default)]
struct Spawn {
    /// Replaces both watchdog limits (tests).
    limit: Option<Duration>,
    /// A process group of its own (see [`Mp4Writer::create_with`]).
    own_group: bool,
}

impl Mp4Writer {
    /// Starts an H.264 encoder for `width` x `height` frames at `fps`. Odd sizes are padded
    /// by one pixel, as 4:2:0 chroma needs even sides.
    pub fn create(path: &Path, width: usize, height: usize, fps: f64) -> Result<Self> {
        Self::create_with(path, width, height, fps, VideoCodec::H264, false)
    }

    /// As [`Mp4Writer::create`] with a chosen codec; `own_group` starts the encoder in a
    /// process group of its own, so that a terminal's Ctrl+C reaches only the program writing
    /// (which finishes the file), not ffmpeg. For interactive sessions; a batch job wants
    /// `false`, so that killing its group leaves no encoder behind.
    pub fn create_with(
        path: &Path,
        width: usize,
        height: usize,
        fps: f64,
        codec: VideoCodec,
        own_group: bool,
    ) -> Result<Self> {
        let spawn = Spawn { own_group, ..Spawn::default() };
        Self::spawn(OsStr::new("ffmpeg"), path, width, height, fps, codec, spawn)
    }

    fn spawn(
        program: &OsStr,
        path: &Path,
        width: usize,
        height: usize,
        fps: f64,
        codec: VideoCodec,
        spawn: Spawn,
    ) -> Result<Self> {
        let limit = spawn.limit;
        ensure_parent(path)?;
        // The temporary name does not end in .mp4: the container is named (`-f mp4`).
        let tmp = temp_sibling(path);
        let mut cmd = Command::new(program);
        cmd.args(["-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s"])
            .arg(format!("{width}x{height}"))
            .arg("-r")
            .arg(format!("{fps}"))
            .args(["-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-pix_fmt", "yuv420p"])
            .args(codec.encoder_args())
            .arg("-g")
            .arg(format!("{}", fps.round().max(1.0)))
            .args(["-movflags", "+faststart", "-f", "mp4"])
            .arg(&tmp)
            .stdin(Stdio::piped())
            .stdout(Stdio::null());
        if spawn.own_group {
            std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
        }
        let (child, stdin, _) = Watched::spawn(&mut cmd, "ffmpeg", path)?;
        Ok(Self { child, stdin, path: path.to_path_buf(), tmp, width, height, frames: 0, limit })
    }

    /// Appends one frame (`height * width * 3` RGB bytes).
    pub fn write_frame(&mut self, rgb: &[u8]) -> Result<()> {
        if rgb.len() != self.width * self.height * 3 {
            return Err(video_err(
                &self.path,
                format!("frame has {} bytes, expected {}", rgb.len(), self.width * self.height * 3),
            ));
        }
        let stdin = self.stdin.as_mut().ok_or_else(|| video_err(&self.path, "encoder closed"))?;
        self.child.arm(self.limit.unwrap_or_else(|| time_limit(Duration::from_secs(60))));
        let written = stdin.write_all(rgb);
        self.child.disarm();
        if let Some(e) = self.child.timed_out() {
            return Err(e);
        }
        written.map_err(|e| video_err(&self.path, format!("ffmpeg stopped: {e}")))?;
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

    /// Finishes the file, syncs it and [`publish`]es it; returns the number of frames.
    pub fn finish(mut self) -> Result<usize> {
        drop(self.stdin.take());
        let default = Duration::from_secs(60 + self.frames as u64 / 10);
        self.child.arm(self.limit.unwrap_or_else(|| time_limit(default)));
        let waited = self.child.wait();
        let (status, stderr) = waited.inspect_err(|_| {
            let _ = std::fs::remove_file(&self.tmp);
        })?;
        if !status.success() {
            let _ = std::fs::remove_file(&self.tmp);
            return Err(video_err(
                &self.path,
                format!("ffmpeg failed: {}", stderr.lines().next().unwrap_or("no message")),
            ));
        }
        let synced = std::fs::File::open(&self.tmp).and_then(|f| f.sync_all());
        synced.and_then(|()| publish(&self.tmp, &self.path)).map_err(|e| {
            let _ = std::fs::remove_file(&self.tmp);
            DataError::io(&self.path, e)
        })?;
        Ok(self.frames)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiling_places_cameras_on_a_grid() {
        let cams: Vec<Vec<u8>> = [10, 20, 30, 40].map(|v| vec![v; 4 * 3 * 3]).into();
        let images: Vec<&[u8]> = cams.iter().map(Vec::as_slice).collect();
        let img = RgbImage::tile(&images, 4, 3, 2);
        assert_eq!((img.width, img.height), (10, 8));
        let px = |x: usize, y: usize| img.data[(y * img.width + x) * 3];
        assert_eq!(px(0, 0), 10);
        assert_eq!(px(6, 0), 20);
        assert_eq!(px(4, 0), 255, "gap");
        assert_eq!(px(0, 5), 30);
        assert_eq!(px(9, 7), 40);
    }

    #[test]
    fn files_appear_whole_under_their_name_and_nothing_else_is_left() {
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("sub/a.png");
        let mut img = RgbImage::new(5, 3);
        img.data[0] = 200;
        img.save_png(&png).unwrap();
        let (rgb, w, h) = crate::arrow_io::decode_png(&std::fs::read(&png).unwrap()).unwrap();
        assert_eq!((rgb, w, h), (img.data.clone(), 5, 3));
        let mp4 = dir.path().join("v.mp4");
        let mut video = Mp4Writer::create(&mp4, 6, 4, 30.0).unwrap();
        for v in [0u8, 128, 255] {
            video.write_frame(&[v; 6 * 4 * 3]).unwrap();
        }
        assert!(!mp4.exists(), "the name appears only when the video is complete");
        assert_eq!(video.finish().unwrap(), 3);
        let probe = crate::video::probe(&mp4).unwrap();
        assert_eq!((probe.codec.as_str(), probe.frames), ("h264", 3));
        let mut names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        names.sort();
        assert_eq!(names, ["sub", "v.mp4"]);
    }

    #[test]
    fn a_hanging_encoder_is_killed_at_its_limit_and_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let tool = crate::video::tests::hanging_tool(dir.path());
        let limit = Some(Duration::from_millis(300));
        let start = std::time::Instant::now();
        // A frame that fits the pipe is taken; finishing waits for the encoder: killed.
        let mp4 = dir.path().join("a.mp4");
        let mut w = Mp4Writer::spawn(
            tool.as_os_str(),
            &mp4,
            6,
            4,
            30.0,
            VideoCodec::H264,
            Spawn { limit, own_group: false },
        )
        .unwrap();
        w.write_frame(&[0; 6 * 4 * 3]).unwrap();
        let e = w.finish().unwrap_err().to_string();
        assert!(e.contains("a.mp4") && e.contains("ffmpeg was still running after 0.3 s"), "{e}");
        // A frame larger than the pipe blocks the write: killed there.
        let mp4 = dir.path().join("b.mp4");
        let (width, height) = (256, 256);
        let mut w = Mp4Writer::spawn(
            tool.as_os_str(),
            &mp4,
            width,
            height,
            30.0,
            VideoCodec::H264,
            Spawn { limit, own_group: false },
        )
        .unwrap();
        let e = w.write_frame(&vec![0; width * height * 3]).unwrap_err().to_string();
        assert!(e.contains("b.mp4") && e.contains("still running after 0.3 s"), "{e}");
        drop(w);
        assert!(start.elapsed() < Duration::from_secs(5), "{:?}", start.elapsed());
        assert!(!dir.path().join("a.mp4").exists() && !mp4.exists());
    }
}
