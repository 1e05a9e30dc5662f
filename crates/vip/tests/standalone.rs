//! The repository stands alone: no tracked file refers a reader to a document outside it (the
//! design notes live in docs/architecture.md).

use std::path::Path;
use std::process::Command;

#[test]
fn no_file_cites_a_document_outside_the_repository() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let files = Command::new("git").arg("-C").arg(&root).args(["ls-files", "-z"]).output();
    let Some(files) = files.ok().filter(|o| o.status.success()) else {
        eprintln!("not a git checkout: nothing to check");
        return;
    };
    // Spelled in pieces so this file does not match itself.
    let outside =
        [["DESIGN", ".md"].concat(), ["../", "shared"].concat(), ["DEVELOPERS", ".md"].concat()];
    let mut found = Vec::new();
    for name in String::from_utf8_lossy(&files.stdout).split('\0').filter(|n| !n.is_empty()) {
        let Ok(text) = std::fs::read_to_string(root.join(name)) else { continue }; // binary files
        for (i, line) in text.lines().enumerate() {
            if outside.iter().any(|o| line.contains(o.as_str())) {
                found.push(format!("{name}:{}: {}", i + 1, line.trim()));
            }
        }
    }
    assert!(found.is_empty(), "cite docs/architecture.md instead:\n{}", found.join("\n"));
}
