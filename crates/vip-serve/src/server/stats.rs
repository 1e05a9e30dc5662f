//! The server's counters, and the snapshot [`ServerStats`] a caller reads.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;

/// Counters of a running server.
#[derive(Debug, Default)]
pub(super) struct Counters {
    pub(super) connections: AtomicU64,
    pub(super) active: AtomicUsize,
    pub(super) requests: AtomicU64,
    pub(super) bad_requests: AtomicU64,
    pub(super) batches: AtomicU64,
    pub(super) largest_batch: AtomicUsize,
    pub(super) refused: AtomicU64,
    pub(super) pending: AtomicUsize,
    pub(super) threads: AtomicUsize,
    pub(super) shed: AtomicU64,
    pub(super) evicted: AtomicU64,
    pub(super) handshake_failures: AtomicU64,
}

/// One of at most `max` places a gauge of [`Counters`] counts (a connection slot, a
/// connection thread), given back when dropped, however its holder ends.
pub(super) struct Place {
    counters: Arc<Counters>,
    gauge: fn(&Counters) -> &AtomicUsize,
}

impl Place {
    /// Takes a place if fewer than `max` are taken.
    pub(super) fn take(
        counters: &Arc<Counters>,
        gauge: fn(&Counters) -> &AtomicUsize,
        max: usize,
    ) -> Option<Self> {
        let update = |n: usize| (n < max).then_some(n + 1);
        gauge(counters).fetch_update(Ordering::SeqCst, Ordering::SeqCst, update).ok()?;
        Some(Self { counters: counters.clone(), gauge })
    }
}

impl Drop for Place {
    fn drop(&mut self) {
        (self.gauge)(&self.counters).fetch_sub(1, Ordering::SeqCst);
    }
}

/// A snapshot of the server's counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct ServerStats {
    /// Connections accepted (handshake done) since start.
    pub connections: u64,
    /// Authenticated connections open now (at most `max_clients`).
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
    /// Sockets in their handshake now (at most `max_pending`).
    pub pending: usize,
    /// Connection threads running now (at most `max_pending + max_clients` and a few ending).
    pub threads: usize,
    /// Sockets closed at once on accept (the pending pool full of fresh sockets).
    pub shed: u64,
    /// Pending sockets closed to make room for a new one (idle in their handshake).
    pub evicted: u64,
    /// Handshakes that failed or ran past `handshake_timeout` (refusals not counted).
    pub handshake_failures: u64,
}

pub(super) fn snapshot(c: &Counters) -> ServerStats {
    ServerStats {
        connections: c.connections.load(Ordering::Relaxed),
        active: c.active.load(Ordering::Relaxed),
        requests: c.requests.load(Ordering::Relaxed),
        bad_requests: c.bad_requests.load(Ordering::Relaxed),
        batches: c.batches.load(Ordering::Relaxed),
        largest_batch: c.largest_batch.load(Ordering::Relaxed),
        refused: c.refused.load(Ordering::Relaxed),
        pending: c.pending.load(Ordering::Relaxed),
        threads: c.threads.load(Ordering::Relaxed),
        shed: c.shed.load(Ordering::Relaxed),
        evicted: c.evicted.load(Ordering::Relaxed),
        handshake_failures: c.handshake_failures.load(Ordering::Relaxed),
    }
}
