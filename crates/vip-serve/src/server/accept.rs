//! Accepting sockets and checking who may connect.

use std::net::TcpListener;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use tungstenite::handshake::server::{ErrorResponse, Request as HttpRequest};
use tungstenite::http::StatusCode;

use super::connection::serve_connection;
use super::stats::Counters;
use super::Shared;
use crate::error::Result;

pub(super) fn accept_loop(listener: TcpListener, shared: Arc<Shared>) -> Result<()> {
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
pub(super) fn authorised(request: &HttpRequest, token: &str) -> bool {
    let Some(value) = request.headers().get("authorization").and_then(|v| v.to_str().ok()) else {
        return false;
    };
    let Some((scheme, given)) = value.trim().split_once(' ') else { return false };
    (scheme.eq_ignore_ascii_case("bearer") || scheme.eq_ignore_ascii_case("api-key"))
        && same_secret(given.trim().as_bytes(), token.as_bytes())
}

pub(super) fn refusal(status: StatusCode, text: &str) -> ErrorResponse {
    let mut response = ErrorResponse::new(Some(format!("{text}\n")));
    *response.status_mut() = status;
    response
}

/// Releases a connection slot when the connection ends, however it ends.
pub(super) struct Slot<'a>(pub(super) &'a Counters);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.active.fetch_sub(1, Ordering::SeqCst);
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
