//! The WebSocket handshake of one socket: the HTTP upgrade and the token check, all within
//! `handshake_timeout`; a connection slot (`max_clients`) is taken only once the client is
//! authenticated, so sockets that never finish their handshake hold none.

use std::io::{self, Read, Write};
use std::net::TcpStream;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tungstenite::handshake::server::{
    ErrorResponse, Request as HttpRequest, Response as HttpResponse,
};
use tungstenite::http::StatusCode;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Error as WsError, HandshakeError};

use super::accept::{peer, Pending};
use super::connection::serve_connection;
use super::stats::Place;
use super::Shared;

/// A client's socket. Until [`ClientStream::end_handshake`], every read and write must end by
/// the handshake's deadline, whatever the client trickles in, so a slow client cannot stretch
/// the handshake by sending a byte now and then.
pub(super) struct ClientStream {
    tcp: TcpStream,
    deadline: Option<Instant>,
}

impl ClientStream {
    fn new(tcp: TcpStream, deadline: Instant) -> Self {
        Self { tcp, deadline: Some(deadline) }
    }

    /// Time left before the deadline; an error once it has passed.
    fn time_left(&self) -> io::Result<Option<Duration>> {
        let Some(deadline) = self.deadline else { return Ok(None) };
        match deadline.saturating_duration_since(Instant::now()) {
            left if left.is_zero() => {
                Err(io::Error::new(io::ErrorKind::TimedOut, "handshake deadline passed"))
            }
            left => Ok(Some(left)),
        }
    }

    /// From now on reads wait up to `read` (then the caller pings) and writes up to `write`.
    fn end_handshake(&mut self, read: Duration, write: Duration) {
        self.deadline = None;
        let _ = self.tcp.set_read_timeout(Some(read));
        let _ = self.tcp.set_write_timeout(Some(write));
    }

    /// The socket itself.
    pub(super) fn tcp(&mut self) -> &mut TcpStream {
        &mut self.tcp
    }
}

impl Read for ClientStream {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if let Some(left) = self.time_left()? {
            self.tcp.set_read_timeout(Some(left))?;
        }
        self.tcp.read(buf)
    }
}

impl Write for ClientStream {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        if let Some(left) = self.time_left()? {
            self.tcp.set_write_timeout(Some(left))?;
        }
        self.tcp.write(buf)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.tcp.flush()
    }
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

/// One of the `max_clients` connection slots, given back when the connection ends, however
/// it ends.
pub(super) type Slot = Place;

/// Runs the handshake of `stream`, then serves the connection if the client is authenticated
/// and a slot is free.
pub(super) fn handshake(stream: TcpStream, pending: Pending, shared: Arc<Shared>) {
    let (config, counters) = (&shared.config, &shared.counters);
    let peer = peer(&stream);
    let _ = stream.set_nodelay(true);
    let stream = ClientStream::new(stream, Instant::now() + config.handshake_timeout);
    let ws_config = WebSocketConfig::default()
        .max_message_size(Some(config.max_message_bytes))
        .max_frame_size(Some(config.max_message_bytes))
        .write_buffer_size(0);
    let mut slot = None;
    let callback = |request: &HttpRequest, response: HttpResponse| {
        if let Some(token) = &config.token {
            if !authorised(request, token) {
                counters.refused.fetch_add(1, Ordering::Relaxed);
                return Err(refusal(StatusCode::UNAUTHORIZED, "missing or wrong token: send `Authorization: Bearer <token>` (openpi-client: api_key=<token>)"));
            }
        }
        match Slot::take(counters, |c| &c.active, config.max_clients) {
            Some(taken) => slot = Some(taken),
            None => {
                counters.refused.fetch_add(1, Ordering::Relaxed);
                return Err(refusal(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "too many clients; try again later",
                ));
            }
        }
        Ok(response)
    };
    // A failed handshake holds the callback (and so its borrow of `slot`): read it first.
    let ws = match tungstenite::accept_hdr_with_config(stream, callback, Some(ws_config)) {
        Ok(ws) => Some(ws),
        // Refused (401, 503): counted by the callback.
        Err(HandshakeError::Failure(WsError::Http(_))) => None,
        Err(e) => {
            counters.handshake_failures.fetch_add(1, Ordering::Relaxed);
            tracing::debug!("{peer}: handshake failed: {e}");
            None
        }
    };
    // Out of the pending pool, whatever the outcome.
    drop(pending);
    let (Some(mut ws), Some(slot)) = (ws, slot) else { return };
    ws.get_mut().end_handshake(super::PING_INTERVAL, config.io_timeout);
    serve_connection(ws, slot, &shared, &peer);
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
