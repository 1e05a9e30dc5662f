//! The server's counters, and the snapshot [`ServerStats`] a caller reads.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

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

pub(super) fn snapshot(c: &Counters) -> ServerStats {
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
