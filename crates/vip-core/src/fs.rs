//! Crash-safe writes: a file (or folder) is written under a temporary sibling name, synced, and
//! renamed over its final name, so a reader sees the old content or the new, never a part.
//!
//! Every write-then-rename in the workspace goes through [`temp_sibling`] (one naming scheme)
//! and [`publish`] (rename, then sync the parent folder so the rename itself survives a crash).

use std::fs::File;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// The temporary name `path` is written under first: `.NAME.tmpPID` in the same folder (same
/// filesystem, so the rename is atomic; hidden, so globbing readers skip it; the process id keeps
/// two writers apart).
pub fn temp_sibling(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    parent(path).join(format!(".{name}.tmp{}", std::process::id()))
}

/// Renames the finished `tmp` (already synced by its writer) to `path` and syncs the parent
/// folder. Works for files and folders.
pub fn publish(tmp: &Path, path: &Path) -> io::Result<()> {
    std::fs::rename(tmp, path)?;
    if let Ok(d) = File::open(parent(path)) {
        // Not every filesystem can sync a folder; the rename has happened either way.
        let _ = d.sync_all();
    }
    Ok(())
}

/// Writes `bytes` to `path` atomically: [`temp_sibling`], fsync, [`publish`]. On error the
/// temporary file is removed and `path` is untouched.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let tmp = temp_sibling(path);
    let result = (|| {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        publish(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Removes the [`temp_sibling`] files in `dir` (any process id) that a killed writer left;
/// only for a folder this process is the one writer of. Best effort: a file that cannot be
/// removed stays (every reader skips hidden names).
pub fn remove_temporaries(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let temporary = is_temporary(&e.file_name().to_string_lossy());
        if temporary && e.file_type().is_ok_and(|t| t.is_file()) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// Whether a file name is a [`temp_sibling`] name (`.NAME.tmpPID`).
pub fn is_temporary(name: &str) -> bool {
    name.starts_with('.')
        && name
            .rsplit_once(".tmp")
            .is_some_and(|(_, pid)| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
}

fn parent(path: &Path) -> &Path {
    path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."))
}

/// sha256 of a file's bytes, lower-case hex, read in 1 MiB blocks.
pub fn sha256_file(path: &Path) -> io::Result<String> {
    use sha2::Digest;
    use std::io::Read;
    let mut file = File::open(path)?;
    let mut hasher = sha2::Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buf)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_replace_whole_files_and_leave_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.json");
        write_atomic(&path, b"first").unwrap();
        write_atomic(&path, b"second").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        let names: Vec<_> =
            std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from("a.json")]);
    }

    #[test]
    fn temporaries_of_killed_writers_are_removed_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["a.parquet", ".a.parquet.tmp123", ".b.tmp", ".hidden", "c.tmp9"] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        remove_temporaries(dir.path());
        let mut names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        names.sort();
        assert_eq!(names, [".b.tmp", ".hidden", "a.parquet", "c.tmp9"]);
    }

    #[test]
    fn a_failed_write_leaves_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a");
        write_atomic(&path, b"old").unwrap();
        // A folder in the way of the final name: the rename fails, the temporary goes.
        let blocked = dir.path().join("sub");
        std::fs::create_dir(&blocked).unwrap();
        std::fs::write(blocked.join("x"), b"").unwrap();
        assert!(write_atomic(&blocked, b"new").is_err());
        assert!(!temp_sibling(&blocked).exists());
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
    }

    #[test]
    fn the_temporary_is_a_hidden_sibling() {
        let t = temp_sibling(Path::new("out/run/last"));
        assert_eq!(t.parent(), Some(Path::new("out/run")));
        assert!(t.file_name().unwrap().to_string_lossy().starts_with(".last.tmp"));
        assert_eq!(temp_sibling(Path::new("x")).parent(), Some(Path::new(".")));
    }
}
