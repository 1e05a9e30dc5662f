//! The policy server: one loaded policy, many WebSocket clients.
//!
//! Threads: one accepts connections; one per connection does its handshake, then reads,
//! decodes and checks that client's requests and writes its replies (so a slow or dead
//! client only holds its own thread); one runs the policy. Checked requests wait in a
//! bounded queue; the policy thread takes whatever is waiting (up to `max_batch`) and answers
//! it with one [`PolicyBackend::infer`] call. A connection has at most one request in flight,
//! so a full queue stops its reader, and TCP pushes back on the client.
//!
//! No client can lock others out (`accept.rs`, `handshake.rs`): a socket has
//! `handshake_timeout` (5 s) to send its upgrade request and be authenticated; a connection
//! slot (`max_clients`) is taken only then; at most `max_pending` (32) sockets are in their
//! handshake at once, and when that pool is full the oldest is closed to make room if it has
//! waited a second, else the new socket is closed at once. So there are at most
//! `max_pending + max_clients` connection threads (and a few ending), however many sockets
//! arrive.
//!
//! Why threads and not an async runtime (tokio + tokio-tungstenite): the bounds above make a
//! thread per socket cheap where it matters. With 40 idle sockets (connected, never
//! handshaking), 32 are held and 8 closed at once: `vip serve` of virt-tiny goes from 4 to 36
//! threads and from 16.8 to 17.7 MiB RSS (a thread's stack is mapped, not resident), and
//! stays at 36 threads with 140 idle sockets; all are closed at the deadline. A real client
//! gets actions in about a second (`tests/faults.rs` measures it and prints the figures). The policy's forward pass is blocking CPU
//! work on its own thread either way, blocking code keeps each connection a plain loop, and
//! no runtime joins the build.

mod accept;
mod connection;
mod handshake;
mod policy;
mod stats;

use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{bounded, Sender};
use vip_nn::checkpoint::InstructionMode;
use vip_nn::runner::PolicyBackend;

use self::accept::{accept_loop, PendingPool};
use self::policy::{checked, run_policy, warm_up_request, Job};
pub use self::stats::ServerStats;
use self::stats::{snapshot, Counters};
use crate::error::{Result, ServeError};
use crate::msgpack;
use crate::protocol::{self, PolicyInfo};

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
    /// Authenticated connections served at once; more are refused with HTTP 503. Sockets
    /// still in their handshake do not count (see `max_pending`).
    pub max_clients: usize,
    /// Sockets accepted but not yet through their handshake (upgrade and token check). When
    /// that many are, the oldest of them is closed to make room if it has been waiting a
    /// second, and otherwise the new socket is closed at once.
    pub max_pending: usize,
    /// Time a new socket has to send its upgrade request and be authenticated; then it is
    /// closed. A real client needs one round trip.
    pub handshake_timeout: Duration,
    /// Shared secret clients must send (`Authorization: Bearer T` or `Api-Key T`).
    pub token: Option<String>,
    /// After the first request of a batch, wait this long for more (0: take what is waiting).
    pub batch_wait: Duration,
    /// A client that does not take a reply in this time is dropped.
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
            max_pending: 32,
            handshake_timeout: Duration::from_secs(5),
            token: None,
            batch_wait: Duration::ZERO,
            io_timeout: Duration::from_secs(30),
        }
    }
}

struct Shared {
    info: PolicyInfo,
    metadata: Vec<u8>,
    config: ServerConfig,
    counters: Arc<Counters>,
    jobs: Sender<Job>,
    pending: PendingPool,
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
            || config.max_pending == 0
            || config.max_message_bytes == 0
        {
            return Err(ServeError::Config(
                "max batch, queue, max clients, max pending and max message bytes must be at least 1".into(),
            ));
        }
        if config.handshake_timeout.is_zero() {
            return Err(ServeError::Config("the handshake timeout must be above zero".into()));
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
        if let Err(e) = checked(first.clone()) {
            return Err(ServeError::Config(format!(
                "the policy answers a neutral observation (grey frames, zero state) with NaN or infinity: its weights or statistics are broken ({e})"
            )));
        }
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
                pending: PendingPool::default(),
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
