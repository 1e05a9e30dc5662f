//! One authenticated client's connection: a loop of requests and replies.

use std::net::TcpStream;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, SendTimeoutError};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::CloseFrame;
use tungstenite::{Error as WsError, Message, WebSocket};

use super::handshake::{ClientStream, Slot};
use super::policy::Job;
use super::Shared;
use crate::protocol;

/// Serves one authenticated client until it leaves: the metadata, then one reply per request.
/// `_slot` is its connection slot, given back on return.
pub(super) fn serve_connection(
    mut ws: WebSocket<ClientStream>,
    _slot: Slot,
    shared: &Shared,
    peer: &str,
) {
    let (config, counters) = (&shared.config, &shared.counters);
    counters.connections.fetch_add(1, Ordering::Relaxed);
    tracing::info!("{peer}: connected");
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
                drain(ws.get_mut().tcp(), config.max_message_bytes);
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
                let reply = answer(shared, &bytes, prev_total_ms);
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

fn close(ws: &mut WebSocket<ClientStream>, code: CloseCode, reason: &str) {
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
        Message::text(one_line(&text))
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

/// `text` on one line (errors are sent as one line of text; a policy's error may hold more).
fn one_line(text: &str) -> String {
    text.split(['\n', '\r']).map(str::trim).filter(|l| !l.is_empty()).collect::<Vec<_>>().join("; ")
}
