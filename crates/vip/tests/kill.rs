//! Fault tests: `kill -9` at pseudo-random points of `vip collect`, `vip flows`, `vip pretrain`
//! and `vip experiment`, then the same command again until it finishes. The result must equal an
//! uninterrupted run's: datasets and flows byte-identical, training losses and final weights
//! identical, the experiment's success rates identical.
//!
//! The harness kills the child's whole process group (what a terminal or a batch scheduler does
//! to a job), from outside: nothing in the shipped binary knows it is being tested. The kill
//! times are fixed fractions of the uninterrupted run's wall time, drawn from a seeded generator,
//! so every run of the test tries the same points of the work (as closely as the machine's speed
//! allows).

mod common;

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::io::{Read, Seek};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{collect_move_box, losses, run_ok, vip};

/// How a command ended under [`run_killed_after`].
#[derive(Debug, PartialEq)]
enum Ended {
    Killed,
    /// Exited by itself: `Err(its stderr)` on failure.
    Exited(Result<(), String>),
}

/// Starts `vip ARGS` in a process group of its own and sends the group SIGKILL after `after`,
/// unless it exits first.
fn run_killed_after(args: &[OsString], after: Duration) -> Ended {
    let log = tempfile::tempfile().unwrap();
    let mut child = vip()
        .args(args)
        .process_group(0)
        .stdout(Stdio::null())
        .stderr(log.try_clone().unwrap())
        .spawn()
        .expect("vip starts");
    let t0 = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            let mut log = log;
            let mut text = String::new();
            log.seek(std::io::SeekFrom::Start(0)).unwrap();
            log.read_to_string(&mut text).unwrap();
            return Ended::Exited(status.success().then_some(()).ok_or(text));
        }
        if t0.elapsed() >= after {
            let group = format!("-{}", child.id());
            let killed = Command::new("kill").args(["-KILL", "--", &group]).status().unwrap();
            assert!(killed.success(), "kill -KILL {group}");
            child.wait().unwrap();
            return Ended::Killed;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Runs `vip ARGS` to completion; its wall time.
fn timed(args: &[OsString]) -> Duration {
    let t0 = Instant::now();
    run_ok(vip().args(args));
    t0.elapsed()
}

/// `n` kill times in (0.05, 0.95) of `span`, from a fixed-seed generator (SplitMix64). A
/// command that starts over from scratch takes the whole run as its span; one that keeps its
/// progress (flows, training, experiments) a share of it, so the attempts together still cover
/// the run instead of the first one finishing it.
fn kill_points(seed: u64, n: usize, span: Duration) -> Vec<Duration> {
    let mut state = seed;
    let mut v: Vec<Duration> = (0..n)
        .map(|_| {
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            let u = (z ^ (z >> 31)) as f64 / u64::MAX as f64;
            span.mul_f64(0.05 + 0.9 * u)
        })
        .collect();
    v.sort();
    v
}

/// Kills `args` at each of `points` (each attempt starting over from what the previous one
/// left), then runs `resume_args()` to completion. Returns how many attempts were killed.
fn kill_and_rerun(
    args: &[OsString],
    resume_args: &dyn Fn() -> Vec<OsString>,
    points: &[Duration],
) -> usize {
    let mut killed = 0;
    for (i, &p) in points.iter().enumerate() {
        let attempt = if i == 0 { args.to_vec() } else { resume_args() };
        match run_killed_after(&attempt, p) {
            Ended::Killed => killed += 1,
            Ended::Exited(Ok(())) => {}
            Ended::Exited(Err(log)) => panic!("{attempt:?} failed after a kill: {log}"),
        }
    }
    run_ok(vip().args(resume_args()));
    killed
}

/// Every file below `root` (relative path → bytes), leaving out the hidden temporaries a killed
/// writer may leave (`.NAME.tmpPID`, `.NAME.partial`), which no reader looks at.
fn tree(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') && (name.contains(".tmp") || name.ends_with(".partial")) {
                continue;
            }
            let path = e.path();
            if e.file_type().unwrap().is_dir() {
                walk(root, &path, out);
            } else {
                let rel = path.strip_prefix(root).unwrap().to_path_buf();
                out.insert(rel, std::fs::read(&path).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

/// Asserts two trees hold the same files with the same bytes, naming the first difference.
fn assert_same_tree(a: &Path, b: &Path) {
    let (ta, tb) = (tree(a), tree(b));
    let names = |t: &BTreeMap<PathBuf, Vec<u8>>| t.keys().cloned().collect::<Vec<_>>();
    assert_eq!(names(&ta), names(&tb), "{} and {} hold other files", a.display(), b.display());
    for (k, v) in &ta {
        assert!(&tb[k] == v, "{} differs between the runs", k.display());
    }
}

fn os(args: &[&str]) -> Vec<OsString> {
    args.iter().map(OsString::from).collect()
}

fn with_path(mut args: Vec<OsString>, flag: &str, path: &Path) -> Vec<OsString> {
    args.push(flag.into());
    args.push(path.into());
    args
}

const COLLECT: [&str; 10] = [
    "collect",
    "--task",
    "move_box",
    "--episodes",
    "3",
    "--image-size",
    "64x48",
    "--workers",
    "2",
    "--tail-seconds",
];

#[test]
fn killed_collections_finish_byte_identical() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let mut args = os(&COLLECT);
    args.push("0.5".into());
    let total = timed(&with_path(args.clone(), "--out", &a));
    let cmd = with_path(args, "--out", &b);
    let killed = kill_and_rerun(&cmd, &|| cmd.clone(), &kill_points(1, 4, total));
    assert!(killed >= 2, "only {killed} of 4 attempts were killed: the points missed the work");
    assert_same_tree(&a, &b);
    run_ok(vip().args(["dataset", "check"]).arg(&b));
    // Finished: the same command again has nothing to do; other settings are refused.
    run_ok(vip().args(&cmd));
    assert_same_tree(&a, &b);
    let other: Vec<OsString> =
        cmd.iter().map(|x| if x == "0.5" { "0.4".into() } else { x.clone() }).collect();
    let out = vip().args(&other).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("already exists"));
}

fn copy_tree(from: &Path, to: &Path) {
    for (rel, bytes) in tree(from) {
        let p = to.join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    }
}

#[test]
fn killed_flow_extractions_finish_byte_identical() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    collect_move_box(3, &a);
    copy_tree(&a, &b);
    let flows = |ds: &Path| {
        with_path(os(&["flows", "--tracker", "klt", "--workers", "1"]), "--dataset", ds)
    };
    let total = timed(&flows(&a));
    let cmd = flows(&b);
    let killed = kill_and_rerun(&cmd, &|| cmd.clone(), &kill_points(2, 4, total / 4));
    assert!(killed >= 2, "only {killed} of 4 attempts were killed");
    assert_same_tree(&a, &b);
    assert!(b.join("flows/complete.json").is_file());
}

fn pretrain_args(ds: &Path, run: &Path, checkpoint_every: &str) -> Vec<OsString> {
    let mut args =
        with_path(os(&["pretrain", "--no-flows", "--preset", "virt-tiny"]), "--dataset", ds);
    args.extend(os(&["--steps", "30", "--batch-size", "4", "--log-every", "1", "--lr", "1e-3"]));
    args.extend(os(&["--checkpoint-every", checkpoint_every, "--workers", "1"]));
    with_path(args, "--out", run)
}

#[test]
fn killed_pretraining_finishes_with_the_uninterrupted_losses_and_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    collect_move_box(3, &ds);
    let (a, b, c) = (tmp.path().join("a"), tmp.path().join("b"), tmp.path().join("c"));
    let total = timed(&pretrain_args(&ds, &a, "5"));
    let reference = losses(&a);
    assert_eq!(reference.len(), 30);
    let weights =
        |run: &Path| std::fs::read(run.join("checkpoints/last/model.safetensors")).unwrap();

    // Kills at random points, then what `vip experiment` does: `--resume` once run.json exists
    // (with or without a checkpoint), else the same command.
    let cmd = pretrain_args(&ds, &b, "5");
    let resume = || {
        if b.join("run.json").exists() {
            with_path(os(&["pretrain", "--resume"]), "--out", &b)
        } else {
            cmd.clone()
        }
    };
    let killed = kill_and_rerun(&cmd, &resume, &kill_points(3, 5, total / 5));
    assert!(killed >= 3, "only {killed} of 5 attempts were killed");
    assert_eq!(losses(&b), reference, "the killed run's losses differ");
    assert!(weights(&b) == weights(&a), "the killed run's weights differ");

    // Killed before its first checkpoint (run.json written, no checkpoint): the same command
    // starts it again and gives the same run.
    let cmd = pretrain_args(&ds, &c, "30");
    let mut child = vip().args(&cmd).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let t0 = Instant::now();
    while !c.join("run.json").exists() {
        assert!(t0.elapsed() < Duration::from_secs(120), "run.json never appeared");
        std::thread::sleep(Duration::from_millis(1));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!c.join("checkpoints/last").exists(), "the kill came after the only checkpoint");
    run_ok(vip().args(&cmd));
    assert_eq!(losses(&c), reference);
    assert!(weights(&c) == weights(&a), "the restarted run's weights differ");
    // Other settings on that folder are refused while it has no checkpoint, and with one.
    let other = pretrain_args(&ds, &c, "10");
    let out = vip().args(&other).output().unwrap();
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--resume"));
}

const SPEC: &str = r#"name = "kill"
title = "kill -9 test"
policies = ["virt"]
pretrain = [true]
tasks = ["move_box"]

[sizes.cpu]
presets = { virt = "virt-tiny" }
image_size = "64x48"
finetune_episodes = 2
pretrain_episodes = 2
pretrain_task = "pretrain_mix"
flow_tracker = "klt"
pretrain_steps = 12
finetune_steps = 12
batch_size = 4
lr = 1e-3
eval_episodes = 2
train_args = ["--checkpoint-every", "4", "--log-every", "1"]
"#;

#[test]
fn a_killed_experiment_finishes_with_the_uninterrupted_results() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tmp.path().join("kill.toml");
    std::fs::write(&spec, SPEC).unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let experiment = |out: &Path| {
        let args =
            with_path(os(&["experiment", "--size", "cpu", "--workers", "1"]), "--spec", &spec);
        with_path(args, "--out", out)
    };
    let total = timed(&experiment(&a));
    let cmd = experiment(&b);
    let killed = kill_and_rerun(&cmd, &|| cmd.clone(), &kill_points(4, 6, total / 6));
    assert!(killed >= 3, "only {killed} of 6 attempts were killed");
    assert_same_tree(&a.join("data"), &b.join("data"));
    for run in ["pretrain-virt", "virt-vip-move_box"] {
        assert_eq!(losses(&a.join("runs").join(run)), losses(&b.join("runs").join(run)), "{run}");
    }
    let cells = |out: &Path| -> Vec<(String, f64, u64)> {
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
        v["cells"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| {
                let task = c["task"].as_str().unwrap().to_string();
                (task, c["success_rate"].as_f64().unwrap(), c["episodes"].as_u64().unwrap())
            })
            .collect()
    };
    assert_eq!(cells(&a), cells(&b));
    assert!(b.join("report.md").is_file());
}
