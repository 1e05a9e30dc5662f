//! Video decoding through FFmpeg's command-line tools (Debian's `ffmpeg`, installed by
//! `make setup`): H.264 and AV1 (libdav1d) alike. A file is decoded once, front to back,
//! straight to raw RGB at the requested size.
//!
//! The tools run on files vip did not write, so every run has a wall-clock limit
//! ([`Watched`]): past it the program is killed and the error says so. The limits are
//! generous and grow with the file's size; [`TIMEOUT_ENV`] replaces them.

use std::ffi::OsStr;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::error::{DataError, Result};
use crate::info::MAX_CAMERA_SIDE;

/// Environment variable: seconds one ffmpeg/ffprobe run (one frame written, for an encoder)
/// may take before it is killed, replacing the defaults.
pub const TIMEOUT_ENV: &str = "VIP_MEDIA_TIMEOUT_S";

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

pub(crate) fn tool_missing(path: &Path, tool: &str) -> DataError {
    DataError::Video {
        path: path.to_path_buf(),
        msg: format!(
            "the `{tool}` program was not found; run `make setup` (installs Debian's ffmpeg)"
        ),
    }
}

/// Why `tool` could not be started on `path`: not installed (with the fix), or the OS's reason.
pub(crate) fn spawn_error(path: &Path, tool: &str, e: std::io::Error) -> DataError {
    if e.kind() == std::io::ErrorKind::NotFound {
        tool_missing(path, tool)
    } else {
        DataError::io(path, e)
    }
}

/// The limit of one run: [`TIMEOUT_ENV`] when it holds a positive number of seconds, else
/// `default`.
pub(crate) fn time_limit(default: Duration) -> Duration {
    std::env::var(TIMEOUT_ENV)
        .ok()
        .and_then(|v| v.trim().parse::<f64>().ok())
        .filter(|s| *s > 0.0)
        .and_then(|s| Duration::try_from_secs_f64(s).ok())
        .unwrap_or(default)
}

/// `base_s` seconds plus `per_mb_s` for each MB of `path`.
fn size_limit(path: &Path, base_s: u64, per_mb_s: u64) -> Duration {
    let mb = std::fs::metadata(path).map(|m| m.len() >> 20).unwrap_or(0);
    Duration::from_secs(base_s.saturating_add(mb.saturating_mul(per_mb_s)))
}

/// How long a tool may work on the video at `path`: `limit` if given, else 60 s + `per_mb_s`
/// per MB (or [`TIMEOUT_ENV`]); an error if the file is missing.
fn limit_for(path: &Path, limit: Option<Duration>, per_mb_s: u64) -> Result<Duration> {
    if !path.exists() {
        return Err(DataError::Video {
            path: path.to_path_buf(),
            msg: "video file is missing".into(),
        });
    }
    Ok(limit.unwrap_or_else(|| time_limit(size_limit(path, 60, per_mb_s))))
}

/// Most bytes of a tool's stderr kept for the message.
const STDERR_KEPT: usize = 8192;

/// What the watchdog thread and the owner of a [`Watched`] child share.
struct Watch {
    start: Instant,
    /// Milliseconds after `start` at which the child is killed; `u64::MAX`: none.
    deadline_ms: AtomicU64,
    /// The limit armed last (ms), for the message.
    limit_ms: AtomicU64,
    /// Set (before killing) when the deadline passed.
    killed: AtomicBool,
    /// Set when the owner is done with the child: the watchdog returns.
    done: AtomicBool,
}

impl Watch {
    fn now_ms(&self) -> u64 {
        u64::try_from(self.start.elapsed().as_millis()).unwrap_or(u64::MAX)
    }
}

/// A child process (ffmpeg, ffprobe) under a watchdog thread that kills it when the armed
/// deadline passes; its stderr is drained by another thread, so a chatty tool never blocks.
/// Dropping it kills a child still running.
pub(crate) struct Watched {
    child: Arc<Mutex<Child>>,
    watch: Arc<Watch>,
    watchdog: Option<JoinHandle<()>>,
    stderr: Option<JoinHandle<Vec<u8>>>,
    tool: &'static str,
    path: PathBuf,
    reaped: bool,
}

impl Watched {
    /// Starts `cmd` (stderr piped here); returns it with its stdin and stdout when piped.
    /// No deadline is armed yet.
    pub(crate) fn spawn(
        cmd: &mut Command,
        tool: &'static str,
        path: &Path,
    ) -> Result<(Self, Option<ChildStdin>, Option<ChildStdout>)> {
        let mut child =
            cmd.stderr(Stdio::piped()).spawn().map_err(|e| spawn_error(path, tool, e))?;
        let stdin = child.stdin.take();
        let stdout = child.stdout.take();
        let stderr_pipe = child.stderr.take();
        let child = Arc::new(Mutex::new(child));
        let watch = Arc::new(Watch {
            start: Instant::now(),
            deadline_ms: AtomicU64::new(u64::MAX),
            limit_ms: AtomicU64::new(0),
            killed: AtomicBool::new(false),
            done: AtomicBool::new(false),
        });
        // Built field by field so that a failure below still kills the child (Drop).
        let mut watched = Self {
            child: child.clone(),
            watch: watch.clone(),
            watchdog: None,
            stderr: None,
            tool,
            path: path.to_path_buf(),
            reaped: false,
        };
        let thread_err = |e| DataError::io(path, e);
        watched.watchdog = Some(
            std::thread::Builder::new()
                .name(format!("{tool}-watchdog"))
                .spawn(move || watchdog(&child, &watch))
                .map_err(thread_err)?,
        );
        if let Some(mut pipe) = stderr_pipe {
            watched.stderr = Some(
                std::thread::Builder::new()
                    .name(format!("{tool}-stderr"))
                    .spawn(move || {
                        let mut kept = Vec::new();
                        let mut buf = [0u8; 4096];
                        while let Ok(n) = pipe.read(&mut buf) {
                            if n == 0 {
                                break;
                            }
                            let room = STDERR_KEPT.saturating_sub(kept.len());
                            kept.extend_from_slice(&buf[..n.min(room)]);
                        }
                        kept
                    })
                    .map_err(thread_err)?,
            );
        }
        Ok((watched, stdin, stdout))
    }

    /// Kills the child unless it is done within `limit` from now (replacing any earlier
    /// deadline).
    pub(crate) fn arm(&self, limit: Duration) {
        let ms = u64::try_from(limit.as_millis()).unwrap_or(u64::MAX);
        self.watch.limit_ms.store(ms, Ordering::SeqCst);
        self.watch.deadline_ms.store(self.watch.now_ms().saturating_add(ms), Ordering::SeqCst);
        if let Some(t) = &self.watchdog {
            t.thread().unpark();
        }
    }

    /// No deadline until the next [`Watched::arm`] (an encoder waiting for its next frame).
    pub(crate) fn disarm(&self) {
        self.watch.deadline_ms.store(u64::MAX, Ordering::SeqCst);
    }

    /// The error to report when the watchdog killed the child.
    pub(crate) fn timed_out(&self) -> Option<DataError> {
        if !self.watch.killed.load(Ordering::SeqCst) {
            return None;
        }
        let secs = self.watch.limit_ms.load(Ordering::SeqCst) as f64 / 1000.0;
        Some(DataError::Video {
            path: self.path.clone(),
            msg: format!(
                "{} was still running after {secs} s and was stopped (an unreadable or hostile file?); set {TIMEOUT_ENV}=SECONDS to allow longer",
                self.tool
            ),
        })
    }

    /// Waits for the child to exit (the armed deadline still applies); returns its status and
    /// the start of its stderr, or the timeout error when it was killed.
    pub(crate) fn wait(mut self) -> Result<(ExitStatus, String)> {
        let status = loop {
            if let Some(e) = self.timed_out() {
                return Err(e); // Drop reaps it.
            }
            let polled = lock(&self.child).try_wait();
            match polled {
                Ok(Some(status)) => break status,
                Ok(None) => std::thread::sleep(Duration::from_millis(5)),
                Err(e) => return Err(DataError::io(&self.path, e)),
            }
        };
        self.reaped = true;
        if let Some(e) = self.timed_out() {
            return Err(e);
        }
        let stderr = self.stderr.take().and_then(|t| t.join().ok()).unwrap_or_default();
        Ok((status, String::from_utf8_lossy(&stderr).into_owned()))
    }
}

impl Drop for Watched {
    fn drop(&mut self) {
        self.watch.done.store(true, Ordering::SeqCst);
        if let Some(t) = self.watchdog.take() {
            t.thread().unpark();
            let _ = t.join();
        }
        if !self.reaped {
            let mut child = lock(&self.child);
            let _ = child.kill();
            let _ = child.wait();
        }
        // The stderr thread ends when the pipe closes; it is not waited for here.
    }
}

fn lock(child: &Mutex<Child>) -> std::sync::MutexGuard<'_, Child> {
    child.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The watchdog: kills the child once the deadline passes, returns when the owner is done.
fn watchdog(child: &Mutex<Child>, watch: &Watch) {
    while !watch.done.load(Ordering::SeqCst) {
        let now = watch.now_ms();
        let deadline = watch.deadline_ms.load(Ordering::SeqCst);
        if now >= deadline {
            watch.killed.store(true, Ordering::SeqCst);
            let _ = lock(child).kill();
            return;
        }
        std::thread::park_timeout(Duration::from_millis((deadline - now).min(100)));
    }
}

/// The first line of a tool's stderr, or `fallback`.
fn first_line(stderr: &str, fallback: &str) -> String {
    stderr.lines().find(|l| !l.trim().is_empty()).unwrap_or(fallback).to_string()
}

/// Bytes of one `width` x `height` RGB frame; an error for sizes no camera has (a zero-size
/// frame would make the decoding loop read nothing forever).
fn frame_size(path: &Path, width: usize, height: usize) -> Result<usize> {
    let ok = |v: usize| (1..=MAX_CAMERA_SIDE).contains(&v);
    if !ok(width) || !ok(height) {
        return Err(DataError::Video {
            path: path.to_path_buf(),
            msg: format!(
                "cannot decode to {width}x{height} frames: width and height must be in 1..={MAX_CAMERA_SIDE}"
            ),
        });
    }
    Ok(width * height * 3)
}

/// Probes a video file (killed past 60 s + 1 s per MB, or [`TIMEOUT_ENV`]).
pub fn probe(path: &Path) -> Result<VideoProbe> {
    probe_with(OsStr::new("ffprobe"), path, None)
}

fn probe_with(program: &OsStr, path: &Path, limit: Option<Duration>) -> Result<VideoProbe> {
    let limit = limit_for(path, limit, 1)?;
    let mut cmd = Command::new(program);
    cmd.args([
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
    .stdin(Stdio::null())
    .stdout(Stdio::piped());
    let (child, _, stdout) = Watched::spawn(&mut cmd, "ffprobe", path)?;
    child.arm(limit);
    let mut out = Vec::new();
    if let Some(stdout) = stdout {
        // One line is expected; the rest of a flood is not kept.
        let read = stdout.take(64 << 10).read_to_end(&mut out);
        if let Err(e) = read {
            return Err(child.timed_out().unwrap_or_else(|| DataError::io(path, e)));
        }
    }
    let (status, stderr) = child.wait()?;
    let text = String::from_utf8_lossy(&out);
    let bad = || DataError::Video {
        path: path.to_path_buf(),
        msg: format!("not a readable video ({})", first_line(&stderr, "no video stream")),
    };
    if !status.success() {
        return Err(bad());
    }
    let parts: Vec<&str> = text.trim().split(',').collect();
    let [codec, width, height, frames, ..] = parts.as_slice() else { return Err(bad()) };
    Ok(VideoProbe {
        codec: codec.to_string(),
        width: width.parse().map_err(|_| bad())?,
        height: height.parse().map_err(|_| bad())?,
        frames: frames.parse().map_err(|_| bad())?,
    })
}

/// Decodes every frame of `path` to RGB at `width` x `height` (area-averaged when
/// shrinking), calling `on_frame` with each frame in order. Returns the frame count. Sides
/// outside 1..=[`MAX_CAMERA_SIDE`] are refused; ffmpeg is killed past 60 s + 10 s per MB of
/// the file (or [`TIMEOUT_ENV`]).
pub fn decode_frames(
    path: &Path,
    width: usize,
    height: usize,
    on_frame: impl FnMut(&[u8]) -> Result<()>,
) -> Result<usize> {
    decode_with(OsStr::new("ffmpeg"), path, width, height, None, None, on_frame)
}

/// Part of a video: `frames` frames from the one shown at `from_s` seconds, at `fps`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// Time of the first frame (s), e.g. an episode's `from_timestamp`.
    pub from_s: f64,
    /// Frames wanted.
    pub frames: usize,
    /// The video's frame rate.
    pub fps: f64,
}

/// Decodes only `segment` of `path` (one episode of a file that holds many), like
/// [`decode_frames`]: ffmpeg seeks to the nearest key frame before it, so the cost is the
/// segment's, not the file's. Returns the frame count (less than asked at the end of the file).
pub fn decode_segment(
    path: &Path,
    segment: Segment,
    width: usize,
    height: usize,
    on_frame: impl FnMut(&[u8]) -> Result<()>,
) -> Result<usize> {
    decode_with(OsStr::new("ffmpeg"), path, width, height, None, Some(segment), on_frame)
}

fn decode_with(
    program: &OsStr,
    path: &Path,
    width: usize,
    height: usize,
    limit: Option<Duration>,
    segment: Option<Segment>,
    mut on_frame: impl FnMut(&[u8]) -> Result<()>,
) -> Result<usize> {
    let frame_bytes = frame_size(path, width, height)?;
    let limit = limit_for(path, limit, 10)?;
    let mut cmd = Command::new(program);
    cmd.args(["-v", "error", "-nostdin", "-threads", "1"]);
    if let Some(seg) = segment {
        // Half a frame early: the first frame kept is the one at `from_s` whatever the
        // rounding of its timestamp.
        let fps = if seg.fps > 0.0 { seg.fps } else { 30.0 };
        cmd.arg("-ss").arg(format!("{:.6}", (seg.from_s - 0.5 / fps).max(0.0)));
    }
    cmd.arg("-i").arg(path).args(["-map", "0:v:0", "-vsync", "passthrough"]);
    if let Some(seg) = segment {
        cmd.arg("-frames:v").arg(seg.frames.to_string());
    }
    cmd.arg("-vf")
        .arg(format!("scale={width}:{height}:flags=area"))
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped());
    let (child, _, stdout) = Watched::spawn(&mut cmd, "ffmpeg", path)?;
    child.arm(limit);
    let mut stdout =
        stdout.ok_or_else(|| DataError::io(path, std::io::ErrorKind::BrokenPipe.into()))?;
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
    let (status, stderr) = child.wait()?;
    result?;
    if !status.success() {
        return Err(DataError::Video {
            path: path.to_path_buf(),
            msg: format!("decoding failed: {}", first_line(&stderr, "ffmpeg error")),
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

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A stand-in for ffmpeg/ffprobe that never answers (`exec`, so killing the child kills
    /// the sleeping program itself).
    pub(crate) fn hanging_tool(dir: &Path) -> PathBuf {
        use std::os::unix::fs::PermissionsExt;
        let p = dir.join("hang");
        std::fs::write(&p, "#!/bin/sh\nexec sleep 30\n").unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
        p
    }

    #[test]
    fn a_hanging_ffprobe_or_ffmpeg_is_killed_at_its_limit() {
        let dir = tempfile::tempdir().unwrap();
        let tool = hanging_tool(dir.path());
        let video = dir.path().join("v.mp4");
        std::fs::write(&video, b"not a video").unwrap();
        let limit = Some(Duration::from_millis(300));
        let start = Instant::now();
        let e = probe_with(tool.as_os_str(), &video, limit).unwrap_err().to_string();
        assert!(e.contains("v.mp4") && e.contains("ffprobe was still running after 0.3 s"), "{e}");
        assert!(e.contains(TIMEOUT_ENV) && e.lines().count() == 1, "{e}");
        let e = decode_with(tool.as_os_str(), &video, 4, 4, limit, None, |_| Ok(()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("ffmpeg was still running after 0.3 s"), "{e}");
        assert!(start.elapsed() < Duration::from_secs(5), "{:?}", start.elapsed());
    }

    #[test]
    fn frames_of_no_pixels_are_refused() {
        let p = Path::new("v.mp4");
        assert_eq!(frame_size(p, 4, 3).unwrap(), 36);
        for (w, h) in [(0, 0), (0, 3), (4, 0), (MAX_CAMERA_SIDE + 1, 3)] {
            let e = frame_size(p, w, h).unwrap_err().to_string();
            assert!(e.contains(&format!("{w}x{h}")), "{e}");
        }
    }

    #[test]
    fn the_limit_can_be_set_from_the_environment() {
        // Only this test reads the variable in this process with a value set.
        let default = Duration::from_secs(60);
        std::env::set_var(TIMEOUT_ENV, "2.5");
        assert_eq!(time_limit(default), Duration::from_millis(2500));
        for bad in ["0", "-1", "x", "1e400"] {
            std::env::set_var(TIMEOUT_ENV, bad);
            assert_eq!(time_limit(default), default, "{bad}");
        }
        std::env::remove_var(TIMEOUT_ENV);
    }
}
