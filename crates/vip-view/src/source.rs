//! What a path on `vip view`'s command line is, and the sources found under it.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::{Result, ViewError};

/// The kinds of folder the viewer shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceKind {
    /// A LeRobot v3 dataset (`meta/info.json`): ours, LeRobot's, DROID.
    Dataset,
    /// A training run (`run.json` or `metrics.jsonl`).
    Run,
    /// An evaluation (`eval.json`, videos in `videos/`).
    Eval,
    /// An experiment (`report.md` / `results.json`, with its datasets, runs and evaluations).
    Experiment,
}

impl SourceKind {
    /// The kind of folder `path` is, if any.
    pub fn of(path: &Path) -> Option<Self> {
        if path.join("meta/info.json").is_file() {
            Some(Self::Dataset)
        } else if path.join("eval.json").is_file() {
            Some(Self::Eval)
        } else if path.join("run.json").is_file() || path.join("metrics.jsonl").is_file() {
            Some(Self::Run)
        } else if path.join("report.md").is_file() || path.join("results.json").is_file() {
            Some(Self::Experiment)
        } else {
            None
        }
    }
}

/// One folder the viewer shows.
#[derive(Debug, Clone, Serialize)]
pub struct Source {
    /// Position in the list (the id in the page's URLs).
    pub id: usize,
    /// Its name: the path as given, or relative to the folder that holds it.
    pub name: String,
    /// The folder.
    pub path: PathBuf,
    /// What it is.
    pub kind: SourceKind,
}

/// How deep the viewer looks for sources inside a folder that is not one itself (or an
/// experiment: `datasets/T`, `runs/NAME`, `evals/NAME/T`).
const SEARCH_DEPTH: usize = 4;

/// The sources at or under `paths`, in command-line order, each folder's findings sorted; an
/// error names a path that does not exist or holds nothing the viewer shows.
pub fn discover(paths: &[PathBuf]) -> Result<Vec<Source>> {
    let mut found: Vec<(String, PathBuf, SourceKind)> = Vec::new();
    for root in paths {
        if !root.is_dir() {
            return Err(ViewError::Usage(format!("{}: no such folder", root.display())));
        }
        let before = found.len();
        let label = root.display().to_string();
        match SourceKind::of(root) {
            Some(SourceKind::Experiment) | None => {
                if let Some(kind) = SourceKind::of(root) {
                    found.push((label.clone(), root.clone(), kind));
                }
                let mut inner = Vec::new();
                walk(root, SEARCH_DEPTH, &mut inner);
                inner.sort();
                for dir in inner {
                    let Some(kind) = SourceKind::of(&dir) else { continue };
                    let rel = dir.strip_prefix(root).unwrap_or(&dir).display().to_string();
                    found.push((format!("{label}/{rel}"), dir, kind));
                }
            }
            Some(kind) => found.push((label, root.clone(), kind)),
        }
        if found.len() == before {
            return Err(ViewError::Usage(format!(
                "{}: not a LeRobot dataset (meta/info.json), a run (run.json), an evaluation \
                 (eval.json) or an experiment (report.md), and holds none",
                root.display()
            )));
        }
    }
    Ok(found
        .into_iter()
        .enumerate()
        .map(|(id, (name, path, kind))| Source { id, name, path, kind })
        .collect())
}

/// Sub-folders of `dir` (not `dir`) that are sources, not looking inside sources other than
/// experiments.
fn walk(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
    if depth == 0 {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        if !path.is_dir() || entry.file_name().to_string_lossy().starts_with('.') {
            continue;
        }
        match SourceKind::of(&path) {
            Some(SourceKind::Experiment) | None => {
                if SourceKind::of(&path).is_some() {
                    out.push(path.clone());
                }
                walk(&path, depth - 1, out);
            }
            Some(_) => out.push(path),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn touch(path: &Path) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, "{}").unwrap();
    }

    #[test]
    fn an_experiment_folder_lists_its_datasets_runs_and_evaluations() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("exp");
        touch(&root.join("report.md"));
        touch(&root.join("datasets/move_box/meta/info.json"));
        touch(&root.join("runs/virt-scratch/run.json"));
        touch(&root.join("evals/virt-scratch/move_box/eval.json"));
        let sources = discover(std::slice::from_ref(&root)).unwrap();
        let kinds: Vec<_> = sources.iter().map(|s| (s.name.clone(), s.kind)).collect();
        let r = root.display();
        assert_eq!(
            kinds,
            [
                (format!("{r}"), SourceKind::Experiment),
                (format!("{r}/datasets/move_box"), SourceKind::Dataset),
                (format!("{r}/evals/virt-scratch/move_box"), SourceKind::Eval),
                (format!("{r}/runs/virt-scratch"), SourceKind::Run),
            ]
        );
        assert_eq!(sources.iter().map(|s| s.id).collect::<Vec<_>>(), [0, 1, 2, 3]);
    }

    #[test]
    fn a_folder_with_nothing_to_show_is_refused_in_one_line() {
        let dir = tempfile::tempdir().unwrap();
        let err = discover(&[dir.path().to_path_buf()]).unwrap_err().to_string();
        assert!(err.contains("not a LeRobot dataset") && !err.contains('\n'), "{err}");
        let err = discover(&[dir.path().join("missing")]).unwrap_err().to_string();
        assert!(err.ends_with("no such folder"), "{err}");
    }
}
