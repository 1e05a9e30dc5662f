//! `vip rollout`: drive the simulator through a running `vip serve` (the whole deployment path:
//! rendering, the wire protocol, the server's batching), reporting success like `vip eval` and
//! the round-trip latency distribution.

use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{ArgGroup, Args};
use serde::Serialize;
use vip_core::stats::quantile;
use vip_eval::eval::{evaluate, markdown, write_report, EvalReport};
use vip_nn::runner::{Intercept, PolicyBackend, RunnerInput, RunnerOutput};
use vip_serve::client::RemoteBackend;

use super::args::{EpisodeArgs, ServerTarget};
use super::progress_bar;

/// Arguments of `vip rollout`.
#[derive(Args, Debug)]
#[command(group(ArgGroup::new("target").required(true).args(["server"])))]
pub struct RolloutArgs {
    #[command(flatten)]
    target: ServerTarget,
    #[command(flatten)]
    episodes: EpisodeArgs,
    /// Folder for eval.json / eval.md (default: rollout-<task> in the current folder).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print one JSON object last.
    #[arg(long)]
    json: bool,
}

/// A remote policy that times every request.
type Timed = Intercept<RemoteBackend, Mutex<Vec<f64>>>;

/// Sends the batch one request at a time, keeping each round trip's latency (ms).
fn timed(
    inner: &RemoteBackend,
    latencies_ms: &Mutex<Vec<f64>>,
    inputs: &[RunnerInput],
) -> vip_nn::Result<Vec<RunnerOutput>> {
    let mut out = Vec::with_capacity(inputs.len());
    for input in inputs {
        let t = Instant::now();
        out.extend(inner.infer(std::slice::from_ref(input))?);
        latencies_ms.lock().expect("not poisoned").push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(out)
}

/// Round-trip latency of the requests (ms).
#[derive(Debug, Serialize)]
struct Latency {
    requests: usize,
    p50_ms: f64,
    p99_ms: f64,
    mean_ms: f64,
    max_ms: f64,
}

#[derive(Debug, Serialize)]
struct RolloutReport {
    server: String,
    #[serde(flatten)]
    eval: EvalReport,
    latency: Latency,
}

/// Runs `vip rollout`.
pub fn run(a: RolloutArgs) -> Result<()> {
    let server = a.target.server.clone().context("give --server ws://HOST:PORT")?;
    let remote = RemoteBackend::connect(&server, a.target.token().as_deref())
        .with_context(|| format!("connecting to {server}"))?;
    let backend: Timed = Intercept { inner: remote, state: Mutex::new(Vec::new()), call: timed };
    let task = a.episodes.task(&backend)?;
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from(format!("rollout-{}", task.name())));
    let cfg = a.episodes.config(task, out.clone())?;
    let bar = progress_bar(cfg.episodes as u64, "rollout");
    let report = evaluate(&backend, &cfg, &|done, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    write_report(&out, &report, &server)?;
    let lat = backend.state.lock().expect("not poisoned").clone();
    let latency = Latency {
        requests: lat.len(),
        // No requests: NaN, written as null.
        p50_ms: quantile(&lat, 0.5).unwrap_or(f64::NAN),
        p99_ms: quantile(&lat, 0.99).unwrap_or(f64::NAN),
        mean_ms: lat.iter().sum::<f64>() / lat.len().max(1) as f64,
        max_ms: lat.iter().copied().fold(0.0, f64::max),
    };
    if a.json {
        println!(
            "{}",
            serde_json::to_string(&RolloutReport {
                server: server.clone(),
                eval: report,
                latency
            })?
        );
    } else {
        print!("{}", markdown(&report, &server));
        println!(
            "\nround trip over {} requests: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
            latency.requests, latency.p50_ms, latency.p99_ms, latency.max_ms
        );
    }
    Ok(())
}
