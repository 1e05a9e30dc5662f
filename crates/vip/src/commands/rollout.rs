//! `vip rollout`: drive the simulator through a running `vip serve` (the whole deployment path:
//! rendering, the wire protocol, the server's batching), reporting success like `vip eval` and
//! the round-trip latency distribution.

use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use serde::Serialize;
use vip_core::stats::quantile;
use vip_eval::eval::{evaluate, markdown, write_report, EvalConfig, EvalReport, DEFAULT_EVAL_SEED};
use vip_nn::checkpoint::DataSpec;
use vip_nn::policy::PolicyIo;
use vip_nn::runner::{PolicyBackend, RunnerInput, RunnerOutput};
use vip_serve::client::RemoteBackend;
use vip_sim::perturb::Perturbation;
use vip_sim::task::TaskKind;

use super::progress_bar;

/// Arguments of `vip rollout`.
#[derive(Args, Debug)]
pub struct RolloutArgs {
    /// Server address, e.g. ws://127.0.0.1:8000.
    #[arg(long)]
    server: String,
    /// Shared token of the server (or VIP_SERVE_TOKEN).
    #[arg(long)]
    token: Option<String>,
    /// Task (default: the one the served checkpoint was trained on).
    #[arg(long)]
    task: Option<TaskKind>,
    /// Episodes; episode k uses seed S + k (as in `vip eval`).
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Seed of episode 0.
    #[arg(long, default_value_t = DEFAULT_EVAL_SEED)]
    seed: u64,
    /// Camera perturbation: none, brightness[:FACTOR], noise[:SIGMA], blur.
    #[arg(long, default_value = "none")]
    perturb: Perturbation,
    /// Parallel simulators (each request still travels alone).
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Steps of each chunk to execute before re-planning (default: the whole chunk).
    #[arg(long)]
    execute_steps: Option<usize>,
    /// Folder for eval.json / eval.md (default: rollout-<task> in the current folder).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print one JSON object last.
    #[arg(long)]
    json: bool,
}

/// A remote policy that times every request.
struct Timed {
    inner: RemoteBackend,
    latencies_ms: Mutex<Vec<f64>>,
}

impl PolicyBackend for Timed {
    fn io(&self) -> &PolicyIo {
        self.inner.io()
    }
    fn spec(&self) -> &DataSpec {
        self.inner.spec()
    }
    fn kind(&self) -> &str {
        self.inner.kind()
    }
    fn stages(&self) -> usize {
        self.inner.stages()
    }
    fn infer(&self, inputs: &[RunnerInput]) -> vip_nn::Result<Vec<RunnerOutput>> {
        let mut out = Vec::with_capacity(inputs.len());
        for input in inputs {
            let t = Instant::now();
            out.extend(self.inner.infer(std::slice::from_ref(input))?);
            self.latencies_ms.lock().expect("not poisoned").push(t.elapsed().as_secs_f64() * 1e3);
        }
        Ok(out)
    }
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
    let token = a.token.clone().or_else(|| std::env::var("VIP_SERVE_TOKEN").ok());
    let remote = RemoteBackend::connect(&a.server, token.as_deref())
        .with_context(|| format!("connecting to {}", a.server))?;
    let backend = Timed { inner: remote, latencies_ms: Mutex::new(Vec::new()) };
    let task = match a.task {
        Some(t) => t,
        None => backend
            .spec()
            .task
            .clone()
            .context("the served checkpoint does not name its task: pass --task")?
            .parse::<TaskKind>()?,
    };
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from(format!("rollout-{}", task.name())));
    let mut cfg = EvalConfig::new(task, a.episodes);
    cfg.seed = a.seed;
    cfg.perturb = a.perturb;
    cfg.workers = a.workers;
    cfg.execute_steps = a.execute_steps;
    cfg.out_dir = Some(out.clone());
    let bar = progress_bar(a.episodes as u64, "rollout");
    let report = evaluate(&backend, &cfg, &|done, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    write_report(&out, &report, &a.server)?;
    let lat = backend.latencies_ms.lock().expect("not poisoned").clone();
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
                server: a.server.clone(),
                eval: report,
                latency
            })?
        );
    } else {
        print!("{}", markdown(&report, &a.server));
        println!(
            "\nround trip over {} requests: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
            latency.requests, latency.p50_ms, latency.p99_ms, latency.max_ms
        );
    }
    Ok(())
}
