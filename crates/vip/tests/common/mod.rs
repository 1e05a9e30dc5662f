//! What the binary's end-to-end tests share: running `vip`, and the tiny datasets they train on.

#![allow(dead_code)] // each test binary uses its own part

pub mod browser;

use std::path::Path;
use std::process::Command;

/// The `vip` binary under test.
pub fn vip() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vip"))
}

/// Runs `cmd`, asserts it succeeded (printing its output if not), returns its stdout.
pub fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("vip runs");
    assert!(
        out.status.success(),
        "{:?} failed: {}\n{}",
        cmd,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

/// `vip collect`: `episodes` move_box episodes at 64x48 stored as PNG, into `out`.
pub fn collect_move_box(episodes: usize, out: &Path) {
    run_ok(
        vip()
            .args(["collect", "--task", "move_box", "--image-size", "64x48", "--storage", "image"])
            .args(["--episodes", &episodes.to_string(), "--out"])
            .arg(out),
    );
}

/// `vip finetune --from-scratch` of virt-tiny on `dataset` for `steps` steps into `out`, with
/// `extra` flags; not run yet, so a test can add flags or read the failure.
pub fn finetune_tiny(dataset: &Path, steps: usize, out: &Path, extra: &[&str]) -> Command {
    let mut cmd = vip();
    cmd.args(["finetune", "--from-scratch", "--preset", "virt-tiny"])
        .args(["--steps", &steps.to_string()])
        .args(extra)
        .arg("--dataset")
        .arg(dataset)
        .arg("--out")
        .arg(out);
    cmd
}

/// The `(step, loss)` lines of a run's metrics.
pub fn losses(run: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap())
        })
        .collect()
}

/// A `vip serve --checkpoint CHECKPOINT EXTRA…` on a free loopback port, up and answering;
/// killed when dropped.
pub struct Server {
    child: std::process::Child,
    /// `ws://127.0.0.1:PORT`.
    pub url: String,
}

impl Server {
    pub fn start(checkpoint: &Path, extra: &[&str]) -> Server {
        use std::time::{Duration, Instant};
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let child = vip()
            .arg("serve")
            .arg("--checkpoint")
            .arg(checkpoint)
            .args(["--port", &port.to_string()])
            .args(extra)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let server = Server { child, url: format!("ws://127.0.0.1:{port}") };
        let t0 = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(t0.elapsed() < Duration::from_secs(120), "server did not start");
            std::thread::sleep(Duration::from_millis(100));
        }
        server
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
