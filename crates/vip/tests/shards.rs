//! Data preparation across machines: `vip flows --shard I/N` run as separate processes at the
//! same time on one shared dataset folder leaves exactly the flows an unsharded run writes.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};

use common::{collect_move_box, run_ok, vip};

/// Every file under `dir`, by path relative to it.
fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().display().to_string();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn flow_shards_in_separate_processes_equal_one_unsharded_run() {
    let tmp = tempfile::tempdir().unwrap();
    let (whole, sharded) = (tmp.path().join("whole"), tmp.path().join("sharded"));
    collect_move_box(4, &whole);
    assert!(Command::new("cp").arg("-r").arg(&whole).arg(&sharded).status().unwrap().success());
    let flows = |ds: &Path, shard: &str| {
        let mut c = vip();
        c.args(["flows", "--tracker", "klt", "--workers", "1", "--shard", shard, "--dataset"])
            .arg(ds);
        c
    };
    run_ok(&mut flows(&whole, "0/1"));
    // Three "machines" at once on the shared folder, each writing its own episodes' parts.
    let mut children: Vec<_> = (0..3)
        .map(|i| flows(&sharded, &format!("{i}/3")).stdout(Stdio::null()).spawn().unwrap())
        .collect();
    for c in &mut children {
        assert!(c.wait().unwrap().success());
    }
    let (a, b) = (files(&whole.join("flows")), files(&sharded.join("flows")));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    assert!(a.keys().filter(|k| k.starts_with("parts/")).count() == 4, "{:?}", a.keys());
    assert!(a.contains_key("complete.json"), "the last shard marks the sidecar complete");
    for (k, v) in &a {
        assert!(b[k] == *v, "{k} differs between the sharded and the unsharded run");
    }
}
