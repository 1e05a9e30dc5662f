//! A load tester: N clients on their own connections send the same valid observation as fast
//! as the server answers, for a bounded time and request count, and report latency
//! percentiles and throughput (what `vip bench serve` prints).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use serde::Serialize;
use vip_core::stats::quantile_sorted;
use vip_nn::checkpoint::InstructionMode;
use vip_nn::preprocess::{ImageRef, InstructionInput};
use vip_nn::runner::RunnerInput;

use crate::client::Connection;
use crate::error::{Result, ServeError};
use crate::protocol::{self, PolicyInfo};

/// Most clients one load test may start.
pub const MAX_CLIENTS: usize = 256;
/// Longest a load test may run.
pub const MAX_DURATION: Duration = Duration::from_secs(600);

/// What to run.
#[derive(Debug, Clone)]
pub struct LoadConfig {
    /// Server to load (`ws://127.0.0.1:8000`).
    pub url: String,
    /// Shared token, if the server wants one.
    pub token: Option<String>,
    /// Concurrent clients, each on its own connection (1..=[`MAX_CLIENTS`]).
    pub clients: usize,
    /// Stop sending after this long (at most [`MAX_DURATION`]).
    pub duration: Duration,
    /// Stop after this many requests in all (0: no limit but the duration).
    pub max_requests: usize,
    /// Camera image size sent, `(width, height)`; default the policy's input size.
    pub image_size: Option<(usize, usize)>,
    /// Seed of the random camera images.
    pub seed: u64,
}

/// Latency figures in milliseconds, measured at the client (send to reply decoded).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Latency {
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Slowest.
    pub max: f64,
    /// Mean.
    pub mean: f64,
}

/// What a load test measured.
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    /// The server's policy kind.
    pub kind: String,
    /// Concurrent clients.
    pub clients: usize,
    /// Camera images sent, `WIDTHxHEIGHT`, and how many per request.
    pub image: String,
    /// Cameras per request.
    pub cameras: usize,
    /// Bytes of one request message.
    pub request_bytes: usize,
    /// Requests answered with actions.
    pub requests: usize,
    /// Requests answered with an error (or lost with their connection).
    pub errors: usize,
    /// Wall time from the first send to the last reply, seconds.
    pub duration_s: f64,
    /// Answered requests per second.
    pub throughput_rps: f64,
    /// Client-side latency.
    pub latency_ms: Latency,
    /// Mean forward-pass time the server reported.
    pub server_infer_ms_mean: f64,
    /// Mean time requests waited in the server's queue.
    pub server_queue_ms_mean: f64,
    /// Mean number of requests per forward pass, as the server reported.
    pub mean_batch_size: f64,
}

/// A valid observation message for the server described by `info`: random camera images of
/// `size` (default the policy input size), zero state, a box in the middle of the crop camera.
pub fn sample_request(
    info: &PolicyInfo,
    size: Option<(usize, usize)>,
    seed: u64,
) -> Result<Vec<u8>> {
    let (w, h) = size.unwrap_or((info.io.image_width, info.io.image_height));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let frames: Vec<Vec<u8>> =
        (0..info.spec.cameras.len()).map(|_| (0..w * h * 3).map(|_| rng.gen()).collect()).collect();
    let cameras =
        frames.iter().map(|f| ImageRef::new(f, w, h)).collect::<vip_nn::Result<Vec<_>>>()?;
    let instruction = match info.spec.instruction {
        InstructionMode::None => InstructionInput::Blank,
        InstructionMode::Text => InstructionInput::Prompt("put the red box in the container"),
        _ => InstructionInput::Crop {
            image: cameras[info.spec.crop_camera],
            bbox: [0.4, 0.4, 0.6, 0.6],
            expand: info.spec.crop_expand,
        },
    };
    let input = RunnerInput {
        cameras: cameras.clone(),
        proprio: vec![0.0; info.io.history * info.io.proprio_dim],
        instruction,
    };
    protocol::encode_request(&input, &info.io, &info.spec)
}

struct ClientResult {
    latencies_ms: Vec<f64>,
    infer_ms: Vec<f64>,
    queue_ms: Vec<f64>,
    batch_sizes: Vec<usize>,
    errors: usize,
    last_reply: Instant,
}

/// Runs the load test.
pub fn run(config: &LoadConfig) -> Result<LoadReport> {
    if config.clients == 0 || config.clients > MAX_CLIENTS {
        return Err(ServeError::Config(format!(
            "clients must be 1..={MAX_CLIENTS}, not {}",
            config.clients
        )));
    }
    if config.duration.is_zero() || config.duration > MAX_DURATION {
        return Err(ServeError::Config(format!(
            "duration must be above 0 and at most {} s",
            MAX_DURATION.as_secs()
        )));
    }
    let mut connections = (0..config.clients)
        .map(|_| Connection::open(&config.url, config.token.as_deref()))
        .collect::<Result<Vec<_>>>()?;
    let info = connections[0].info().clone();
    let message = sample_request(&info, config.image_size, config.seed)?;
    for c in &mut connections {
        c.set_timeout(Some(Duration::from_secs(60)))?;
    }
    let budget = Arc::new(AtomicUsize::new(if config.max_requests == 0 {
        usize::MAX
    } else {
        config.max_requests
    }));
    let start = Instant::now();
    let deadline = start + config.duration;
    let handles: Vec<_> = connections
        .into_iter()
        .map(|mut connection| {
            let (message, budget) = (message.clone(), budget.clone());
            std::thread::spawn(move || {
                let mut r = ClientResult {
                    latencies_ms: Vec::new(),
                    infer_ms: Vec::new(),
                    queue_ms: Vec::new(),
                    batch_sizes: Vec::new(),
                    errors: 0,
                    last_reply: Instant::now(),
                };
                while Instant::now() < deadline
                    && budget
                        .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1))
                        .is_ok()
                {
                    let sent = Instant::now();
                    let reply = connection
                        .call_raw(message.clone())
                        .and_then(|bytes| protocol::parse_reply(&bytes, &connection.info().io));
                    r.last_reply = Instant::now();
                    match reply {
                        Ok((_, timing)) => {
                            r.latencies_ms.push(sent.elapsed().as_secs_f64() * 1e3);
                            r.infer_ms.push(timing.infer_ms);
                            r.queue_ms.push(timing.queue_ms);
                            r.batch_sizes.push(timing.batch_size);
                        }
                        Err(ServeError::Remote(_)) => r.errors += 1,
                        Err(_) => {
                            r.errors += 1;
                            break;
                        }
                    }
                }
                r
            })
        })
        .collect();
    let results: Vec<ClientResult> = handles
        .into_iter()
        .map(|h| h.join().map_err(|_| ServeError::Protocol("a load client panicked".into())))
        .collect::<Result<_>>()?;
    let end = results.iter().map(|r| r.last_reply).max().unwrap_or(start);
    let duration_s = end.duration_since(start).as_secs_f64().max(1e-9);
    let mut latencies: Vec<f64> =
        results.iter().flat_map(|r| r.latencies_ms.iter().copied()).collect();
    latencies.sort_by(f64::total_cmp);
    let mean = |v: &[f64]| if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 };
    let infer: Vec<f64> = results.iter().flat_map(|r| r.infer_ms.iter().copied()).collect();
    let queue: Vec<f64> = results.iter().flat_map(|r| r.queue_ms.iter().copied()).collect();
    let batches: Vec<f64> =
        results.iter().flat_map(|r| r.batch_sizes.iter().map(|&b| b as f64)).collect();
    let (w, h) = config.image_size.unwrap_or((info.io.image_width, info.io.image_height));
    Ok(LoadReport {
        kind: info.kind.clone(),
        clients: config.clients,
        image: format!("{w}x{h}"),
        cameras: info.spec.cameras.len(),
        request_bytes: message.len(),
        requests: latencies.len(),
        errors: results.iter().map(|r| r.errors).sum(),
        duration_s,
        throughput_rps: latencies.len() as f64 / duration_s,
        latency_ms: Latency {
            p50: quantile_sorted(&latencies, 0.50).unwrap_or(0.0),
            p90: quantile_sorted(&latencies, 0.90).unwrap_or(0.0),
            p99: quantile_sorted(&latencies, 0.99).unwrap_or(0.0),
            max: latencies.last().copied().unwrap_or(0.0),
            mean: mean(&latencies),
        },
        server_infer_ms_mean: mean(&infer),
        server_queue_ms_mean: mean(&queue),
        mean_batch_size: mean(&batches),
    })
}
