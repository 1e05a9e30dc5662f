//! `vip serve`: serve a policy checkpoint to robots over openpi's WebSocket protocol, and
//! `vip bench serve`: load-test such a server with concurrent clients on loopback.

use std::net::IpAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{ArgGroup, Args};
use serde::Serialize;
use vip_nn::runner::{PolicyBackend, PolicyRunner};
use vip_serve::load::{self, LoadConfig, LoadReport};
use vip_serve::{Server, ServerConfig, ServerStats};

use super::args::{parse_image_size, resolve_checkpoint, DeviceArgs, ServerTarget, TOKEN_ENV};

/// Arguments of `vip serve`.
#[derive(Args, Debug)]
#[command(after_long_help = "\
Protocol: openpi's WebSocket policy protocol (PyPI `openpi-client`, WebsocketClientPolicy):
on connect the server sends a metadata map (policy kind, expected observation keys with shapes
and dtypes under `observation`, instruction forms, action shape, control rate); each binary
msgpack-numpy message from the client is an observation, answered by a map with `actions`
float32 [chunk, action_dim] in robot units (plus `sigma`, `stage`, `instruction_box`,
`server_timing`). A bad request is answered with a one-line text frame (openpi-client raises
RuntimeError) and the connection stays usable. See README.md, section Deployment.")]
pub struct ServeArgs {
    /// Policy: a model.safetensors file, a checkpoint folder or a run folder (its last checkpoint).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Address to listen on; the default serves this machine only. Use 0.0.0.0 to serve a
    /// robot on the network (set a --token then).
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// TCP port.
    #[arg(long, default_value_t = 8000)]
    port: u16,
    #[command(flatten)]
    device: DeviceArgs,
    /// Shared secret clients must send as `Authorization: Bearer T` (openpi-client: `api_key=T`,
    /// sent as `Api-Key T`, is accepted too). Default: the VIP_SERVE_TOKEN environment
    /// variable, which keeps the token out of the process list; none: no authentication.
    #[arg(long)]
    token: Option<String>,
    /// Most requests (from different clients) answered by one forward pass.
    #[arg(long, default_value_t = 8)]
    max_batch: usize,
    /// Largest message accepted, in bytes; a larger one is answered with an error and its
    /// connection closed (code 1009).
    #[arg(long, default_value_t = 64 << 20)]
    max_message_bytes: usize,
    /// Authenticated connections served at once; more are refused with HTTP 503. Sockets still
    /// in their handshake do not count (see --max-pending).
    #[arg(long, default_value_t = 64)]
    max_clients: usize,
    /// Sockets accepted but not yet through their handshake (upgrade and token check); when
    /// that many are, the oldest is closed to make room if it has waited a second, else the
    /// new one is closed at once.
    #[arg(long, default_value_t = 32)]
    max_pending: usize,
    /// Seconds a new socket has to send its upgrade request and be authenticated.
    #[arg(long, default_value_t = 5.0)]
    handshake_timeout_s: f64,
    /// Checked requests that may wait for the policy (back-pressure beyond that).
    #[arg(long, default_value_t = 32)]
    queue: usize,
    /// After the first request of a batch, wait this many milliseconds for more (0: batch
    /// only what is already waiting, which adds no latency).
    #[arg(long, default_value_t = 0.0)]
    batch_wait_ms: f64,
}

fn server_config(
    max_batch: usize,
    max_message_bytes: usize,
    max_clients: usize,
    queue: usize,
    batch_wait_ms: f64,
    token: Option<String>,
) -> Result<ServerConfig> {
    if !(batch_wait_ms.is_finite() && (0.0..=1000.0).contains(&batch_wait_ms)) {
        bail!("--batch-wait-ms must be between 0 and 1000");
    }
    Ok(ServerConfig {
        max_batch,
        max_message_bytes,
        max_clients,
        queue,
        token: token.filter(|t| !t.is_empty()),
        batch_wait: Duration::from_secs_f64(batch_wait_ms / 1e3),
        ..ServerConfig::default()
    })
}

fn load_runner(checkpoint: &Path, device: DeviceArgs) -> Result<Arc<PolicyRunner>> {
    let path = resolve_checkpoint(checkpoint)?;
    let runner = PolicyRunner::load(&path, &device.device()?)
        .with_context(|| format!("loading checkpoint {}", path.display()))?;
    Ok(Arc::new(runner))
}

/// Runs `vip serve` (until the process is stopped).
pub fn run(args: ServeArgs) -> Result<()> {
    let token = args.token.clone().or_else(|| std::env::var(TOKEN_ENV).ok());
    let config = server_config(
        args.max_batch,
        args.max_message_bytes,
        args.max_clients,
        args.queue,
        args.batch_wait_ms,
        token,
    )?;
    if !(args.handshake_timeout_s.is_finite() && (0.1..=300.0).contains(&args.handshake_timeout_s))
    {
        bail!("--handshake-timeout-s must be between 0.1 and 300");
    }
    let config = ServerConfig {
        max_pending: args.max_pending,
        handshake_timeout: Duration::from_secs_f64(args.handshake_timeout_s),
        ..config
    };
    let loopback =
        args.host.parse::<IpAddr>().map(|ip| ip.is_loopback()).unwrap_or(args.host == "localhost");
    if !loopback && config.token.is_none() {
        eprintln!("warning: serving on {} without a token: anyone who can reach the port can drive the robot (set --token or {TOKEN_ENV})", args.host);
    }
    let runner = load_runner(&args.checkpoint, args.device)?;
    let server = Server::bind((args.host.as_str(), args.port), runner, config)
        .with_context(|| format!("starting the server on {}:{}", args.host, args.port))?;
    let info = server.info();
    eprintln!(
        "serving {} policy {} on ws://{} ({} cameras: {}; state [{}, {}]; actions [{}, {}] at {} Hz; instruction {}); stop with Ctrl-C",
        info.kind,
        args.checkpoint.display(),
        server.local_addr(),
        info.spec.cameras.len(),
        info.spec.cameras.join(", "),
        info.io.history,
        info.io.proprio_dim,
        info.io.chunk,
        info.io.action_dim,
        info.spec.fps,
        info.spec.instruction,
    );
    server.run()?;
    Ok(())
}

/// Arguments of `vip bench serve`.
#[derive(Args, Debug)]
#[command(group(ArgGroup::new("policy").required(true).args(["checkpoint", "server"])))]
pub struct ServeBenchArgs {
    /// Policy to serve in this process on a free loopback port for the test: a
    /// model.safetensors file, a checkpoint folder or a run folder.
    #[arg(long, conflicts_with = "server")]
    checkpoint: Option<PathBuf>,
    /// Or: an already running server to load.
    #[command(flatten)]
    target: ServerTarget,
    /// Concurrent client counts, one run each (e.g. `1,4,16`; at most 256).
    #[arg(long, value_delimiter = ',', default_value = "1")]
    clients: Vec<usize>,
    /// Seconds each run lasts (at most 600).
    #[arg(long, default_value_t = 10.0)]
    duration_s: f64,
    /// Requests per run at most (0: only the duration bounds it).
    #[arg(long, default_value_t = 0)]
    max_requests: usize,
    /// Camera image size sent, WIDTHxHEIGHT (default: the policy's input size).
    #[arg(long, value_parser = parse_image_size)]
    image_size: Option<(usize, usize)>,
    /// With --checkpoint: most requests per forward pass.
    #[arg(long, default_value_t = 8)]
    max_batch: usize,
    /// With --checkpoint: where the policy runs.
    #[command(flatten)]
    device: DeviceArgs,
    /// Print one JSON object last instead of the human summary.
    #[arg(long)]
    json: bool,
}

/// What `vip bench serve --json` prints.
#[derive(Serialize, Debug)]
struct ServeBenchReport {
    server: String,
    threads: usize,
    max_batch: Option<usize>,
    runs: Vec<LoadReport>,
    server_stats: Option<ServerStats>,
}

/// Runs `vip bench serve`.
pub fn bench(a: ServeBenchArgs) -> Result<()> {
    if !(a.duration_s.is_finite()
        && a.duration_s > 0.0
        && a.duration_s <= load::MAX_DURATION.as_secs_f64())
    {
        bail!("--duration-s must be above 0 and at most {}", load::MAX_DURATION.as_secs());
    }
    let token = a.target.token();
    let (url, handle) = match (&a.target.server, &a.checkpoint) {
        (Some(url), _) => (url.clone(), None),
        (None, Some(checkpoint)) => {
            let runner: Arc<dyn PolicyBackend> = load_runner(checkpoint, a.device)?;
            let config = server_config(
                a.max_batch,
                64 << 20,
                load::MAX_CLIENTS + 1,
                4 * a.max_batch.max(1),
                0.0,
                token.clone(),
            )?;
            let handle =
                Server::bind("127.0.0.1:0", runner, config).context("starting the server")?.spawn();
            (handle.url(), Some(handle))
        }
        (None, None) => bail!("give --checkpoint or --server"),
    };
    let mut runs = Vec::new();
    for &clients in &a.clients {
        let config = LoadConfig {
            url: url.clone(),
            token: token.clone(),
            clients,
            duration: Duration::from_secs_f64(a.duration_s),
            max_requests: a.max_requests,
            image_size: a.image_size,
            seed: 0,
        };
        let report = load::run(&config)
            .with_context(|| format!("load test with {clients} clients against {url}"))?;
        if !a.json {
            println!(
                "{} clients: {} requests ({} errors) in {:.1} s = {:.1} req/s; latency p50 {:.1} ms, p99 {:.1} ms; server infer {:.1} ms, batch {:.2}",
                clients,
                report.requests,
                report.errors,
                report.duration_s,
                report.throughput_rps,
                report.latency_ms.p50,
                report.latency_ms.p99,
                report.server_infer_ms_mean,
                report.mean_batch_size
            );
        }
        runs.push(report);
    }
    let report = ServeBenchReport {
        server: url,
        threads: rayon::current_num_threads(),
        max_batch: handle.as_ref().map(|_| a.max_batch),
        server_stats: handle.as_ref().map(|h| h.stats()),
        runs,
    };
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    if let Some(handle) = handle {
        handle.shutdown()?;
    }
    Ok(())
}
