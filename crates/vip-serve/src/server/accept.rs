//! Accepting sockets: a bounded pool of sockets still in their handshake, and a bounded number
//! of connection threads, so that no number of idle or slow sockets locks real clients out or
//! grows the process.
//!
//! A socket is *pending* from `accept` until its handshake ends (upgraded and authenticated,
//! refused, failed or past `handshake_timeout`). At most `max_pending` are; when the pool is
//! full, the oldest pending socket is closed to make room if it has been pending for
//! [`EVICT_AFTER`] (a real client sends its upgrade request at once, an idle one never does),
//! and otherwise the new socket is closed at once. Closing only new sockets would not do: a
//! few dozen idle sockets that reconnect whenever they are dropped would keep the pool full.

use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use super::handshake::handshake;
use super::stats::{Counters, Place};
use super::Shared;
use crate::error::Result;

/// A pending socket this old may be closed to make room for a new one.
pub(super) const EVICT_AFTER: Duration = Duration::from_secs(1);

/// Connection threads beyond `max_pending + max_clients`: room for threads that are ending
/// (an evicted socket's thread, a refused client's thread writing its 503).
const THREAD_SLACK: usize = 4;

/// The sockets now in their handshake, each with a clone of its socket to close it early.
#[derive(Default)]
pub(super) struct PendingPool {
    entries: Mutex<Vec<(u64, Instant, TcpStream)>>,
    next_id: std::sync::atomic::AtomicU64,
}

impl PendingPool {
    /// Admits `stream` into a pool of at most `max`, evicting the oldest entry when the pool
    /// is full and that entry is older than [`EVICT_AFTER`]; `None`: close `stream` at once.
    fn admit(&self, stream: &TcpStream, max: usize, counters: &Counters) -> Option<u64> {
        let mut entries = self.entries.lock().unwrap_or_else(PoisonError::into_inner);
        if entries.len() >= max {
            let now = Instant::now();
            let (oldest, since) = entries
                .iter()
                .enumerate()
                .min_by_key(|(_, (_, since, _))| *since)
                .map(|(i, (_, since, _))| (i, *since))?;
            if now.duration_since(since) < EVICT_AFTER {
                return None;
            }
            let (_, _, socket) = entries.swap_remove(oldest);
            // Wakes its thread's blocked read, which then ends the handshake.
            let _ = socket.shutdown(Shutdown::Both);
            counters.evicted.fetch_add(1, Ordering::Relaxed);
        }
        let clone = stream.try_clone().ok()?;
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        entries.push((id, Instant::now(), clone));
        counters.pending.store(entries.len(), Ordering::Relaxed);
        Some(id)
    }

    fn remove(&self, id: u64, counters: &Counters) {
        let mut entries = self.entries.lock().unwrap_or_else(PoisonError::into_inner);
        entries.retain(|(e, _, _)| *e != id);
        counters.pending.store(entries.len(), Ordering::Relaxed);
    }
}

/// A socket's place in the pending pool, given up when its handshake ends, however it ends.
pub(super) struct Pending {
    shared: Arc<Shared>,
    id: u64,
}

impl Drop for Pending {
    fn drop(&mut self) {
        self.shared.pending.remove(self.id, &self.shared.counters);
    }
}

pub(super) fn accept_loop(listener: TcpListener, shared: Arc<Shared>) -> Result<()> {
    for stream in listener.incoming() {
        if shared.stop.load(Ordering::SeqCst) {
            break;
        }
        match stream {
            Ok(stream) => admit(stream, &shared),
            Err(e) => {
                // Out of file descriptors and the like: back off instead of spinning.
                tracing::warn!("accept failed: {e}");
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
    Ok(())
}

/// Gives `stream` a place in the pending pool and a thread, or closes it at once.
fn admit(stream: TcpStream, shared: &Arc<Shared>) {
    let (config, counters) = (&shared.config, &shared.counters);
    let shed = |why: &str| {
        counters.shed.fetch_add(1, Ordering::Relaxed);
        tracing::debug!("{}: closed at once: {why}", peer(&stream));
    };
    let Some(id) = shared.pending.admit(&stream, config.max_pending, counters) else {
        return shed("too many sockets in their handshake");
    };
    let pending = Pending { shared: shared.clone(), id };
    let max_threads = config.max_pending + config.max_clients + THREAD_SLACK;
    // A connection thread, counted while it runs.
    let Some(thread) = Place::take(counters, |c| &c.threads, max_threads) else {
        return shed("too many connection threads");
    };
    let shared = shared.clone();
    let spawned = std::thread::Builder::new().name("vip-serve-conn".into()).spawn(move || {
        let _thread = thread;
        handshake(stream, pending, shared);
    });
    if let Err(e) = spawned {
        tracing::warn!("cannot start a connection thread: {e}");
    }
}

/// The peer's address as text, for logs.
pub(super) fn peer(stream: &TcpStream) -> String {
    stream.peer_addr().map_or_else(|_| "?".to_string(), |a| a.to_string())
}
