//! Video decoding through FFmpeg's command-line tools (Debian's `ffmpeg`, installed by
//! `make setup`): H.264 and AV1 (libdav1d) alike. A file is decoded once, front to back,
//! straight to raw RGB at the requested size.

use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};

use crate::error::{DataError, Result};

/// What `ffprobe` says about a video's first stream.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoProbe {
    /// Codec name (`h264`, `av1`, ...).
    pub codec: String,
    /// Width (pixels).
    pub width: usize,
    /// Height (pixels).
    pub height: usize,
    /// Number of packets (= frames for these codecs).
    pub frames: usize,
}

/// The error of running `tool` on `path`: a missing program says how to install it.
pub(crate) fn tool_error(path: &Path, tool: &str, error: std::io::Error) -> DataError {
    if error.kind() != std::io::ErrorKind::NotFound {
        return DataError::io(path, error);
    }
    DataError::Video {
        path: path.to_path_buf(),
        msg: format!(
            "the `{tool}` program was not found; run `make setup` (installs Debian's ffmpeg)"
        ),
    }
}

/// Probes a video file.
pub fn probe(path: &Path) -> Result<VideoProbe> {
    if !path.exists() {
        return Err(DataError::Video {
            path: path.to_path_buf(),
            msg: "video file is missing".into(),
        });
    }
    let out = Command::new("ffprobe")
        .args([
            "-v",
            "error",
            "-select_streams",
            "v:0",
            "-count_packets",
            "-show_entries",
            "stream=codec_name,width,height,nb_read_packets",
            "-of",
            "csv=p=0",
        ])
        .arg(path)
        .output()
        .map_err(|e| tool_error(path, "ffprobe", e))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let bad = || DataError::Video {
        path: path.to_path_buf(),
        msg: format!(
            "not a readable video ({})",
            String::from_utf8_lossy(&out.stderr).lines().next().unwrap_or("no video stream")
        ),
    };
    if !out.status.success() {
        return Err(bad());
    }
    let parts: Vec<&str> = text.trim().split(',').collect();
    if parts.len() < 4 {
        return Err(bad());
    }
    Ok(VideoProbe {
        codec: parts[0].to_string(),
        width: parts[1].parse().map_err(|_| bad())?,
        height: parts[2].parse().map_err(|_| bad())?,
        frames: parts[3].parse().map_err(|_| bad())?,
    })
}

/// Decodes every frame of `path` to RGB at `width` x `height` (area-averaged when
/// shrinking), calling `on_frame` with each frame in order. Returns the frame count.
pub fn decode_frames(
    path: &Path,
    width: usize,
    height: usize,
    mut on_frame: impl FnMut(&[u8]) -> Result<()>,
) -> Result<usize> {
    if !path.exists() {
        return Err(DataError::Video {
            path: path.to_path_buf(),
            msg: "video file is missing".into(),
        });
    }
    let mut child = Command::new("ffmpeg")
        .args(["-v", "error", "-nostdin", "-threads", "1", "-i"])
        .arg(path)
        .args(["-map", "0:v:0", "-vsync", "passthrough", "-vf"])
        .arg(format!("scale={width}:{height}:flags=area"))
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| tool_error(path, "ffmpeg", e))?;
    let mut stdout = child.stdout.take().expect("piped");
    let frame_bytes = width * height * 3;
    let mut buf = vec![0u8; frame_bytes];
    let mut n = 0;
    let mut result = Ok(());
    loop {
        match read_full(&mut stdout, &mut buf) {
            Ok(true) => {
                if let Err(e) = on_frame(&buf) {
                    result = Err(e);
                    break;
                }
                n += 1;
            }
            Ok(false) => break,
            Err(e) => {
                result = Err(DataError::io(path, e));
                break;
            }
        }
    }
    drop(stdout);
    let out = child.wait_with_output().map_err(|e| DataError::io(path, e))?;
    result?;
    if !out.status.success() {
        return Err(DataError::Video {
            path: path.to_path_buf(),
            msg: format!(
                "decoding failed: {}",
                String::from_utf8_lossy(&out.stderr).lines().next().unwrap_or("ffmpeg error")
            ),
        });
    }
    Ok(n)
}

/// Fills `buf` completely; `Ok(false)` at a clean end of stream.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<bool> {
    let mut filled = 0;
    while filled < buf.len() {
        let k = r.read(&mut buf[filled..])?;
        if k == 0 {
            return if filled == 0 {
                Ok(false)
            } else {
                Err(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "truncated frame"))
            };
        }
        filled += k;
    }
    Ok(true)
}

/// Bilinear resize of an RGB image (used for PNG-stored cameras).
pub fn resize_rgb(src: &[u8], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<u8> {
    if sw == dw && sh == dh {
        return src.to_vec();
    }
    let mut out = vec![0u8; dw * dh * 3];
    let sx = sw as f32 / dw as f32;
    let sy = sh as f32 / dh as f32;
    for y in 0..dh {
        let fy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (sh - 1) as f32);
        let (y0, wy) = (fy.floor() as usize, fy.fract());
        let y1 = (y0 + 1).min(sh - 1);
        for x in 0..dw {
            let fx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (sw - 1) as f32);
            let (x0, wx) = (fx.floor() as usize, fx.fract());
            let x1 = (x0 + 1).min(sw - 1);
            for c in 0..3 {
                let p = |xx: usize, yy: usize| src[(yy * sw + xx) * 3 + c] as f32;
                let v = p(x0, y0) * (1.0 - wx) * (1.0 - wy)
                    + p(x1, y0) * wx * (1.0 - wy)
                    + p(x0, y1) * (1.0 - wx) * wy
                    + p(x1, y1) * wx * wy;
                out[(y * dw + x) * 3 + c] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}
