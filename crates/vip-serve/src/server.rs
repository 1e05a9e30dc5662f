//! The policy server: one loaded policy, many WebSocket clients.
//!
//! Threads: one accepts connections; one per connection reads, decodes and checks that
//! client's requests and writes its replies (so a slow or dead client only holds its own
//! thread); one runs the policy. Checked requests wait in a bounded queue; the policy thread
//! takes whatever is waiting (up to `max_batch`) and answers it with one
//! [`PolicyBackend::infer`] call. A connection has at most one request in flight, so a full
//! queue stops its reader, and TCP pushes back on the client.

use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, SendTimeoutError, Sender};
use tungstenite::handshake::server::{
    ErrorResponse, Request as HttpRequest, Response as HttpResponse,
};
use tungstenite::http::StatusCode;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::{Error as WsError, Message, WebSocket};
use vip_nn::checkpoint::InstructionMode;
use vip_nn::runner::{OwnedImage, OwnedInstruction, OwnedRunnerInput, PolicyBackend, RunnerOutput};

use crate::error::{Result, ServeError};
use crate::msgpack;
use crate::protocol::{self, PolicyInfo, ServerTiming};

/// How often an idle connection is pinged (a dead peer then fails a write and is dropped).
const PING_INTERVAL: Duration = Duration::from_secs(20);

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Most requests answered by one forward pass.
    pub max_batch: usize,
    /// Largest message (and frame) read from a client, in bytes; a larger one gets an error
    /// and the connection is closed with code 1009.
    pub max_message_bytes: usize,
    /// Checked requests that may wait for the policy; when full, readers wait (back-pressure)
    /// up to `queue_timeout`, then answer "server busy".
    pub queue: usize,
    /// How long a request may wait for room in the queue.
    pub queue_timeout: Duration,
    /// Connections served at once; more are refused with HTTP 503.
    pub max_clients: usize,
    /// Shared secret clients must send (`Authorization: Bearer T` or `Api-Key T`).
    pub token: Option<String>,
    /// After the first request of a batch, wait this long for more (0: take what is waiting).
    pub batch_wait: Duration,
    /// A client that does not take a reply (or finish its handshake) in this time is dropped.
    pub io_timeout: Duration,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            max_batch: 8,
            max_message_bytes: 64 << 20,
            queue: 32,
            queue_timeout: Duration::from_secs(30),
            max_clients: 64,
            token: None,
            batch_wait: Duration::ZERO,
            io_timeout: Duration::from_secs(30),
        }
    }
}

/// Counters of a running server.
#[derive(Debug, Default)]
struct Counters {
    connections: AtomicU64,
    active: AtomicUsize,
    requests: AtomicU64,
    bad_requests: AtomicU64,
    batches: AtomicU64,
    largest_batch: AtomicUsize,
    refused: AtomicU64,
}

/// A snapshot of the server's counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct ServerStats {
    /// Connections accepted (handshake done) since start.
    pub connections: u64,
    /// Connections open now.
    pub active: usize,
    /// Requests answered with actions.
    pub requests: u64,
    /// Requests answered with an error.
    pub bad_requests: u64,
    /// Forward passes run (excluding the warm-up).
    pub batches: u64,
    /// Largest batch run.
    pub largest_batch: usize,
    /// Handshakes refused (bad token, too many clients).
    pub refused: u64,
}

struct Job {
    request: OwnedRunnerInput,
    enqueued: Instant,
    reply: Sender<std::result::Result<(RunnerOutput, ServerTiming), String>>,
}

struct Shared {
    info: PolicyInfo,
    metadata: Vec<u8>,
    config: ServerConfig,
    counters: Arc<Counters>,
    jobs: Sender<Job>,
    stop: AtomicBool,
}

/// A bound server, not yet accepting.
pub struct Server {
    listener: TcpListener,
    shared: Arc<Shared>,
}

/// A server running on its own thread.
pub struct ServerHandle {
    addr: SocketAddr,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<Result<()>>>,
}

fn warm_up_request(info: &PolicyInfo) -> OwnedRunnerInput {
    let io = &info.io;
    let frame = OwnedImage {
        rgb: vec![128; io.image_width * io.image_height * 3],
        width: io.image_width,
        height: io.image_height,
    };
    OwnedRunnerInput {
        cameras: vec![frame; io.cameras],
        proprio: vec![0.0; io.history * io.proprio_dim],
        instruction: match info.spec.instruction {
            InstructionMode::None => OwnedInstruction::Blank,
            _ => OwnedInstruction::Crop {
                camera: info.spec.crop_camera,
                bbox: [0.25, 0.25, 0.75, 0.75],
                expand: info.spec.crop_expand,
            },
        },
    }
}

impl Server {
    /// Binds `addr` for `backend`: checks the policy's description, runs one warm-up
    /// inference (which also tells whether replies carry `sigma` and `stage`) and starts the
    /// policy thread.
    pub fn bind(
        addr: impl ToSocketAddrs,
        backend: Arc<dyn PolicyBackend>,
        config: ServerConfig,
    ) -> Result<Server> {
        if config.max_batch == 0
            || config.queue == 0
            || config.max_clients == 0
            || config.max_message_bytes == 0
        {
            return Err(ServeError::Config(
                "max batch, queue, max clients and max message bytes must be at least 1".into(),
            ));
        }
        let (io, spec) = (backend.io().clone(), backend.spec().clone());
        if spec.cameras.len() != io.cameras {
            return Err(ServeError::Config(format!(
                "the checkpoint names {} cameras but the policy takes {}",
                spec.cameras.len(),
                io.cameras
            )));
        }
        if spec.instruction != InstructionMode::None && spec.crop_camera >= spec.cameras.len() {
            return Err(ServeError::Config(format!(
                "the checkpoint's crop camera {} is not one of its {} cameras",
                spec.crop_camera, io.cameras
            )));
        }
        let mut info = PolicyInfo {
            kind: backend.kind().to_string(),
            stages: backend.stages(),
            io,
            spec,
            has_sigma: false,
            has_stage: false,
            max_batch: config.max_batch,
            max_message_bytes: config.max_message_bytes,
        };
        let warm = warm_up_request(&info);
        let out = backend.infer(&[warm.input()])?;
        let first = out.first().ok_or_else(|| {
            ServeError::Protocol("the policy answered the warm-up with nothing".into())
        })?;
        info.has_sigma = first.sigma.is_some();
        info.has_stage = first.stage.is_some();
        let listener = TcpListener::bind(addr)
            .map_err(|e| ServeError::Config(format!("cannot listen: {e}")))?;
        let counters = Arc::new(Counters::default());
        let (jobs, queue) = bounded(config.queue);
        let (policy_counters, max_batch, batch_wait) =
            (counters.clone(), config.max_batch, config.batch_wait);
        std::thread::Builder::new()
            .name("vip-serve-policy".into())
            .spawn(move || run_policy(backend, queue, policy_counters, max_batch, batch_wait))
            .map_err(|e| ServeError::Config(format!("cannot start the policy thread: {e}")))?;
        let metadata = msgpack::encode(&protocol::metadata(&info));
        Ok(Server {
            listener,
            shared: Arc::new(Shared {
                info,
                metadata,
                config,
                counters,
                jobs,
                stop: AtomicBool::new(false),
            }),
        })
    }

    /// The address it listens on (useful after binding port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.listener.local_addr().expect("a bound listener has an address")
    }

    /// What clients are told on connect.
    pub fn info(&self) -> &PolicyInfo {
        &self.shared.info
    }

    /// Accepts and serves clients until the process ends (or [`ServerHandle::shutdown`]).
    pub fn run(self) -> Result<()> {
        accept_loop(self.listener, self.shared)
    }

    /// Runs the server on a thread of its own.
    pub fn spawn(self) -> ServerHandle {
        let addr = self.local_addr();
        let shared = self.shared.clone();
        let thread = std::thread::Builder::new()
            .name("vip-serve-accept".into())
            .spawn(move || self.run())
            .expect("spawning the accept thread");
        ServerHandle { addr, shared, thread: Some(thread) }
    }
}

impl ServerHandle {
    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `ws://ADDR`, what clients connect to.
    pub fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }

    /// The counters now.
    pub fn stats(&self) -> ServerStats {
        snapshot(&self.shared.counters)
    }

    /// Stops accepting connections (open ones are served until their clients leave).
    pub fn shutdown(mut self) -> Result<()> {
        self.stop_accepting();
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(result)) => result,
            Some(Err(_)) => Err(ServeError::Protocol("the accept thread panicked".into())),
            None => Ok(()),
        }
    }

    fn stop_accepting(&self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        // Wake the blocking accept.
        let _ = TcpStream::connect_timeout(&self.addr, Duration::from_secs(1));
    }
}

impl Drop for ServerHandle {
    fn drop(&mut self) {
        if self.thread.is_some() {
            self.stop_accepting();
        }
    }
}

fn snapshot(c: &Counters) -> ServerStats {
    ServerStats {
        connections: c.connections.load(Ordering::Relaxed),
        active: c.active.load(Ordering::Relaxed),
        requests: c.requests.load(Ordering::Relaxed),
        bad_requests: c.bad_requests.load(Ordering::Relaxed),
        batches: c.batches.load(Ordering::Relaxed),
        largest_batch: c.largest_batch.load(Ordering::Relaxed),
        refused: c.refused.load(Ordering::Relaxed),
    }
}

fn accept_loop(listener: TcpListener, shared: Arc<Shared>) -> Result<()> {
    for stream in listener.incoming() {
        if shared.stop.load(Ordering::SeqCst) {
            break;
        }
        let stream = match stream {
            Ok(s) => s,
            Err(e) => {
                // Out of file descriptors and the like: back off instead of spinning.
                tracing::warn!("accept failed: {e}");
                std::thread::sleep(Duration::from_millis(50));
                continue;
            }
        };
        let shared = shared.clone();
        let spawned = std::thread::Builder::new()
            .name("vip-serve-conn".into())
            .spawn(move || serve_connection(stream, shared));
        if let Err(e) = spawned {
            tracing::warn!("cannot start a connection thread: {e}");
        }
    }
    Ok(())
}

/// Compares in time independent of where the strings differ.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Whether a request carries the token (`Authorization: Bearer T` or `Api-Key T`).
fn authorised(request: &HttpRequest, token: &str) -> bool {
    let Some(value) = request.headers().get("authorization").and_then(|v| v.to_str().ok()) else {
        return false;
    };
    let Some((scheme, given)) = value.trim().split_once(' ') else { return false };
    (scheme.eq_ignore_ascii_case("bearer") || scheme.eq_ignore_ascii_case("api-key"))
        && same_secret(given.trim().as_bytes(), token.as_bytes())
}

fn refusal(status: StatusCode, text: &str) -> ErrorResponse {
    let mut response = ErrorResponse::new(Some(format!("{text}\n")));
    *response.status_mut() = status;
    response
}

/// Releases a connection slot when the connection ends, however it ends.
struct Slot<'a>(&'a Counters);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.active.fetch_sub(1, Ordering::SeqCst);
    }
}

fn serve_connection(stream: TcpStream, shared: Arc<Shared>) {
    let counters = &shared.counters;
    let config = &shared.config;
    let over_limit = counters.active.fetch_add(1, Ordering::SeqCst) >= config.max_clients;
    let _slot = Slot(counters);
    let peer = stream.peer_addr().map_or_else(|_| "?".to_string(), |a| a.to_string());
    let _ = stream.set_nodelay(true);
    let _ = stream.set_read_timeout(Some(config.io_timeout));
    let _ = stream.set_write_timeout(Some(config.io_timeout));
    let ws_config = WebSocketConfig::default()
        .max_message_size(Some(config.max_message_bytes))
        .max_frame_size(Some(config.max_message_bytes))
        .write_buffer_size(0);
    let callback = |request: &HttpRequest, response: HttpResponse| {
        if let Some(token) = &config.token {
            if !authorised(request, token) {
                counters.refused.fetch_add(1, Ordering::Relaxed);
                return Err(refusal(StatusCode::UNAUTHORIZED, "missing or wrong token: send `Authorization: Bearer <token>` (openpi-client: api_key=<token>)"));
            }
        }
        if over_limit {
            counters.refused.fetch_add(1, Ordering::Relaxed);
            return Err(refusal(
                StatusCode::SERVICE_UNAVAILABLE,
                "too many clients; try again later",
            ));
        }
        Ok(response)
    };
    let mut ws = match tungstenite::accept_hdr_with_config(stream, callback, Some(ws_config)) {
        Ok(ws) => ws,
        Err(e) => {
            tracing::debug!("{peer}: handshake failed: {e}");
            return;
        }
    };
    counters.connections.fetch_add(1, Ordering::Relaxed);
    tracing::info!("{peer}: connected");
    let _ = ws.get_ref().set_read_timeout(Some(PING_INTERVAL));
    if ws.send(Message::binary(shared.metadata.clone())).is_err() {
        return;
    }
    let mut prev_total_ms = None;
    loop {
        let message = match ws.read() {
            Ok(m) => m,
            Err(WsError::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                // Idle: ping, so a vanished peer shows up as a failed write.
                if ws.send(Message::Ping(Default::default())).is_err() {
                    break;
                }
                continue;
            }
            Err(WsError::Capacity(e)) => {
                // The rest of the oversized frame is still on the wire: say why, then close.
                counters.bad_requests.fetch_add(1, Ordering::Relaxed);
                let text = format!(
                    "bad request: {e} (limit {} bytes, `--max-message-bytes`); closing",
                    config.max_message_bytes
                );
                let _ = ws.send(Message::text(text));
                close(&mut ws, CloseCode::Size, "message too big");
                drain(ws.get_mut(), config.max_message_bytes);
                break;
            }
            Err(WsError::ConnectionClosed | WsError::AlreadyClosed) => break,
            Err(e) => {
                tracing::debug!("{peer}: {e}");
                close(&mut ws, CloseCode::Protocol, "protocol error");
                break;
            }
        };
        let reply = match message {
            Message::Binary(bytes) => {
                let start = Instant::now();
                let reply = answer(&shared, &bytes, prev_total_ms);
                let ok = ws.send(reply).is_ok();
                prev_total_ms = Some(start.elapsed().as_secs_f64() * 1e3);
                if !ok {
                    break;
                }
                continue;
            }
            Message::Text(_) => {
                counters.bad_requests.fetch_add(1, Ordering::Relaxed);
                Message::text("bad request: send observations as binary MessagePack frames (openpi-client's msgpack_numpy), not text")
            }
            // Pings are answered by tungstenite; a close is completed by the next read.
            _ => continue,
        };
        if ws.send(reply).is_err() {
            break;
        }
    }
    tracing::info!("{peer}: disconnected");
}

fn close(ws: &mut WebSocket<TcpStream>, code: CloseCode, reason: &str) {
    let _ = ws.close(Some(CloseFrame { code, reason: reason.to_string().into() }));
    let _ = ws.flush();
}

/// Reads and drops what the client still sends (the rest of an oversized message) for a
/// moment: closing a socket with unread input resets it, and the client could lose the error.
fn drain(stream: &mut TcpStream, limit: usize) {
    use std::io::Read;
    let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
    let deadline = Instant::now() + Duration::from_secs(2);
    let (mut buf, mut total) = (vec![0u8; 64 * 1024], 0usize);
    while Instant::now() < deadline && total <= limit.saturating_mul(4) {
        match stream.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => total += n,
        }
    }
    let _ = stream.shutdown(std::net::Shutdown::Both);
}

/// The reply to one binary message: the action map, or a one-line error as text.
fn answer(shared: &Shared, bytes: &[u8], prev_total_ms: Option<f64>) -> Message {
    let counters = &shared.counters;
    let fail = |text: String| {
        counters.bad_requests.fetch_add(1, Ordering::Relaxed);
        Message::text(text)
    };
    let request = match protocol::parse_request(bytes, &shared.info.io, &shared.info.spec) {
        Ok(r) => r,
        Err(e) => return fail(e.to_string()),
    };
    let (reply, answered) = bounded(1);
    let job = Job { request, enqueued: Instant::now(), reply };
    match shared.jobs.send_timeout(job, shared.config.queue_timeout) {
        Ok(()) => {}
        Err(SendTimeoutError::Timeout(_)) => {
            return fail("server busy: the request queue stayed full; try again".into())
        }
        Err(SendTimeoutError::Disconnected(_)) => {
            return fail("server error: the policy thread has stopped".into())
        }
    }
    match answered.recv() {
        Ok(Ok((out, mut timing))) => {
            counters.requests.fetch_add(1, Ordering::Relaxed);
            timing.prev_total_ms = prev_total_ms;
            Message::binary(protocol::encode_reply(&out, &shared.info.io, &timing))
        }
        Ok(Err(e)) => fail(e),
        Err(_) => fail("server error: the policy failed on this request".into()),
    }
}

fn infer_guarded(
    backend: &dyn PolicyBackend,
    jobs: &[Job],
) -> std::result::Result<Vec<RunnerOutput>, String> {
    let inputs: Vec<_> = jobs.iter().map(|j| j.request.input()).collect();
    match catch_unwind(AssertUnwindSafe(|| backend.infer(&inputs))) {
        Ok(Ok(out)) if out.len() == jobs.len() => Ok(out),
        Ok(Ok(out)) => Err(format!(
            "server error: the policy gave {} answers for {} requests",
            out.len(),
            jobs.len()
        )),
        Ok(Err(e)) => Err(format!("policy error: {e}")),
        Err(_) => Err("server error: the policy panicked on this request".into()),
    }
}

fn run_policy(
    backend: Arc<dyn PolicyBackend>,
    queue: Receiver<Job>,
    counters: Arc<Counters>,
    max_batch: usize,
    batch_wait: Duration,
) {
    while let Ok(first) = queue.recv() {
        let mut batch = vec![first];
        let deadline = Instant::now() + batch_wait;
        while batch.len() < max_batch {
            let next = if batch_wait.is_zero() {
                queue.try_recv().ok()
            } else {
                queue.recv_deadline(deadline).ok()
            };
            match next {
                Some(job) => batch.push(job),
                None => break,
            }
        }
        let start = Instant::now();
        let result = infer_guarded(backend.as_ref(), &batch);
        let infer_ms = start.elapsed().as_secs_f64() * 1e3;
        counters.batches.fetch_add(1, Ordering::Relaxed);
        counters.largest_batch.fetch_max(batch.len(), Ordering::Relaxed);
        match result {
            Ok(outputs) => {
                let size = batch.len();
                for (job, out) in batch.into_iter().zip(outputs) {
                    let queue_ms = start.duration_since(job.enqueued).as_secs_f64() * 1e3;
                    let timing =
                        ServerTiming { infer_ms, queue_ms, batch_size: size, prev_total_ms: None };
                    let _ = job.reply.try_send(Ok((out, timing)));
                }
            }
            // One request may have broken the batch: answer each on its own.
            Err(_) if batch.len() > 1 => {
                for job in batch {
                    let start = Instant::now();
                    let one = infer_guarded(backend.as_ref(), std::slice::from_ref(&job));
                    let timing = ServerTiming {
                        infer_ms: start.elapsed().as_secs_f64() * 1e3,
                        queue_ms: start.duration_since(job.enqueued).as_secs_f64() * 1e3,
                        batch_size: 1,
                        prev_total_ms: None,
                    };
                    let _ = job.reply.try_send(one.map(|mut o| (o.remove(0), timing)));
                }
            }
            Err(e) => {
                let _ = batch[0].reply.try_send(Err(e));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_read_from_either_scheme() {
        let req =
            |value: &str| HttpRequest::builder().header("Authorization", value).body(()).unwrap();
        assert!(authorised(&req("Bearer s3cret"), "s3cret"));
        assert!(authorised(&req("Api-Key s3cret"), "s3cret"));
        assert!(!authorised(&req("Bearer wrong"), "s3cret"));
        assert!(!authorised(&req("s3cret"), "s3cret"));
        assert!(!authorised(&HttpRequest::builder().body(()).unwrap(), "s3cret"));
    }
}
