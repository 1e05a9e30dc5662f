//! The folders that are not datasets: a training run's curves, an evaluation's episodes and
//! videos, an experiment's report, and the files inside them that the page may show.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};
use std::sync::{Arc, Mutex};

use pulldown_cmark::{html, CowStr, Event, Options, Parser, Tag};
use serde::Serialize;
use serde_json::Value;
use vip_data::media::RgbImage;
use vip_data::video::{decode_frames, probe};
use vip_eval::plot::read_metrics;

use crate::{Result, ViewError};

/// A run's curves: for each numeric field of `metrics.jsonl`, its `(step, value)` points.
#[derive(Debug, Clone, Serialize)]
pub struct RunCurves {
    /// Points by field name (`loss`, `loss.l1`, `lr`, ...), in step order.
    pub fields: BTreeMap<String, Vec<(i64, f64)>>,
    /// `run.json`, when the run has one.
    pub run: Option<Value>,
}

/// The curves of the run at `dir`, read now (a run still training shows its latest steps).
/// Lines repeated after a resume replace the earlier values of their steps.
pub fn run_curves(dir: &Path) -> Result<RunCurves> {
    let metrics = dir.join("metrics.jsonl");
    let mut fields: BTreeMap<String, BTreeMap<i64, f64>> = BTreeMap::new();
    if metrics.is_file() {
        match read_metrics(&metrics) {
            Ok(rows) => {
                for (step, values) in rows {
                    for (name, value) in values {
                        fields.entry(name).or_default().insert(step, value);
                    }
                }
            }
            // A run that has not logged a step yet.
            Err(vip_eval::plot::PlotError::Metrics { .. }) => {}
            Err(e) => return Err(e.into()),
        }
    }
    let run = read_json(&dir.join("run.json")).ok();
    Ok(RunCurves {
        fields: fields.into_iter().map(|(k, v)| (k, v.into_iter().collect())).collect(),
        run,
    })
}

fn read_json(path: &Path) -> Result<Value> {
    let bytes = std::fs::read(path).map_err(|e| ViewError::io(path, e))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| ViewError::Usage(format!("{}: not JSON ({e})", path.display())))
}

/// An evaluation as the page shows it: `eval.json`, and for each episode the name of its
/// video in `videos/` (if recorded).
#[derive(Debug, Clone, Serialize)]
pub struct EvalView {
    /// `eval.json` as written by `vip eval`.
    pub report: Value,
    /// Video file name by episode position.
    pub videos: BTreeMap<usize, String>,
}

/// The evaluation at `dir`.
pub fn eval_view(dir: &Path) -> Result<EvalView> {
    let report = read_json(&dir.join("eval.json"))?;
    let mut videos = BTreeMap::new();
    if let Some(results) = report.get("results").and_then(Value::as_array) {
        for (k, r) in results.iter().enumerate() {
            let name = r
                .get("video")
                .and_then(Value::as_str)
                .and_then(|v| Path::new(v).file_name())
                .map(|n| n.to_string_lossy().to_string());
            if let Some(name) = name.filter(|n| dir.join("videos").join(n).is_file()) {
                videos.insert(k, name);
            }
        }
    }
    Ok(EvalView { report, videos })
}

/// A decoded video: width, height and its RGB frames end to end.
type Frames = Arc<(usize, usize, Vec<u8>)>;

/// The frames of the evaluation video decoded last (one episode per file).
#[derive(Default)]
pub struct VideoCache {
    held: Mutex<Option<(PathBuf, Frames)>>,
}

impl VideoCache {
    /// Frame `t` of the video at `path` as PNG (decoded on first use; past the end: the last).
    pub fn frame_png(&self, path: &Path, t: usize) -> Result<Vec<u8>> {
        let mut held = self.held.lock().unwrap_or_else(|e| e.into_inner());
        let video = match &*held {
            Some((p, v)) if p == path => v.clone(),
            _ => {
                let info = probe(path)?;
                let mut data = Vec::new();
                decode_frames(path, info.width, info.height, |f| {
                    data.extend_from_slice(f);
                    Ok(())
                })?;
                let v = Arc::new((info.width, info.height, data));
                *held = Some((path.to_path_buf(), v.clone()));
                v
            }
        };
        drop(held);
        let (w, h, data) = &*video;
        let n = w * h * 3;
        let frames = data.len() / n.max(1);
        if frames == 0 {
            return Err(ViewError::Usage(format!("{}: no frame decoded", path.display())));
        }
        let k = t.min(frames - 1);
        RgbImage { width: *w, height: *h, data: data[k * n..(k + 1) * n].to_vec() }
            .png_bytes()
            .map_err(|e| ViewError::Usage(format!("encoding a frame: {e}")))
    }
}

/// `report.md` of the experiment at `dir` as HTML, its images pointed at `file_url` + their
/// path (the page fetches them through [`folder_file`]).
pub fn report_html(dir: &Path, file_url: &str) -> Result<String> {
    let path = dir.join("report.md");
    let text = std::fs::read_to_string(&path).map_err(|e| ViewError::io(&path, e))?;
    let parser = Parser::new_ext(&text, Options::ENABLE_TABLES).map(|event| match event {
        Event::Start(Tag::Image { link_type, dest_url, title, id })
            if !dest_url.contains("://") && !dest_url.starts_with('/') =>
        {
            let dest_url = CowStr::from(format!("{file_url}{dest_url}"));
            Event::Start(Tag::Image { link_type, dest_url, title, id })
        }
        // Only plain links: no `javascript:` or other script URLs.
        Event::Start(Tag::Link { link_type, dest_url, title, id })
            if dest_url.contains(':') && !dest_url.starts_with("http") =>
        {
            Event::Start(Tag::Link { link_type, dest_url: CowStr::from("#"), title, id })
        }
        // Raw HTML in a report is shown as text, never run.
        Event::Html(h) | Event::InlineHtml(h) => Event::Text(h),
        other => other,
    });
    let mut out = String::new();
    html::push_html(&mut out, parser);
    Ok(out)
}

/// File types the page may fetch from inside a source folder.
const SHOWN_FILES: [(&str, &str); 7] = [
    ("png", "image/png"),
    ("jpg", "image/jpeg"),
    ("json", "application/json"),
    ("jsonl", "text/plain; charset=utf-8"),
    ("md", "text/plain; charset=utf-8"),
    ("csv", "text/plain; charset=utf-8"),
    ("txt", "text/plain; charset=utf-8"),
];

/// The file `rel` inside `dir` and its MIME type: only plain relative paths (no `..`, no root)
/// to the file types above, so the page cannot read anything else on the machine.
pub fn folder_file(dir: &Path, rel: &str) -> Result<(Vec<u8>, &'static str)> {
    let rel_path = Path::new(rel);
    let plain = rel_path.components().all(|c| matches!(c, Component::Normal(_)));
    let mime = rel_path
        .extension()
        .and_then(|e| e.to_str())
        .and_then(|e| SHOWN_FILES.iter().find(|(x, _)| x.eq_ignore_ascii_case(e)))
        .map(|(_, m)| *m);
    let (true, Some(mime)) = (plain && !rel.is_empty(), mime) else {
        return Err(ViewError::Usage(format!("'{rel}' is not a file the viewer shows")));
    };
    let path = dir.join(rel_path);
    // A link inside the folder that points out of it is not followed.
    let (real_dir, real) =
        (dir.canonicalize(), path.canonicalize().map_err(|e| ViewError::io(&path, e))?);
    if !real_dir.is_ok_and(|d| real.starts_with(d)) {
        return Err(ViewError::Usage(format!("'{rel}' is not a file the viewer shows")));
    }
    let bytes = std::fs::read(&real).map_err(|e| ViewError::io(&path, e))?;
    Ok((bytes, mime))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_plain_paths_to_shown_file_types_are_served() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a.png"), [1, 2, 3]).unwrap();
        std::fs::write(dir.path().join("secret.key"), "no").unwrap();
        assert_eq!(folder_file(dir.path(), "a.png").unwrap(), (vec![1, 2, 3], "image/png"));
        #[cfg(unix)]
        std::os::unix::fs::symlink("/etc/hostname", dir.path().join("link.txt")).unwrap();
        #[cfg(unix)]
        assert!(folder_file(dir.path(), "link.txt")
            .unwrap_err()
            .to_string()
            .contains("not a file the viewer shows"));
        for bad in ["../a.png", "/etc/passwd.txt", "secret.key", "", "sub/../../a.png"] {
            let err = folder_file(dir.path(), bad).unwrap_err().to_string();
            assert!(err.contains("not a file the viewer shows"), "{bad}: {err}");
        }
    }

    /// A new folder holding one file.
    fn folder_with(name: &str, contents: &str) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(name), contents).unwrap();
        dir
    }

    #[test]
    fn report_images_point_at_the_source_and_raw_html_is_text() {
        let report = "# T\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n![chart](chart.png)\n\n<script>x()</script>\n";
        let dir = folder_with("report.md", report);
        let html = report_html(dir.path(), "api/sources/3/file/").unwrap();
        assert!(html.contains("<table>"), "{html}");
        assert!(html.contains("src=\"api/sources/3/file/chart.png\""), "{html}");
        assert!(!html.contains("<script>"), "{html}");
    }

    #[test]
    fn run_curves_keep_the_last_value_of_a_repeated_step() {
        // The last line is cut off, as while a run is writing it.
        let metrics = "{\"step\":1,\"loss\":2.0}\n{\"step\":2,\"loss\":1.5}\n{\"step\":2,\"loss\":1.0}\n{\"step\":3,";
        let dir = folder_with("metrics.jsonl", metrics);
        let curves = run_curves(dir.path()).unwrap();
        assert_eq!(curves.fields["loss"], [(1, 2.0), (2, 1.0)]);
        assert!(curves.run.is_none());
    }
}
