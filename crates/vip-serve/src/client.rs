//! [`RemoteBackend`]: a [`PolicyBackend`] that sends each request to a `vip serve` server, so
//! an evaluator can drive the simulator through the server exactly as through a local policy.

use std::net::TcpStream;
use std::sync::Mutex;
use std::time::Duration;

use tungstenite::client::IntoClientRequest;
use tungstenite::http::HeaderValue;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};
use vip_nn::checkpoint::DataSpec;
use vip_nn::policy::PolicyIo;
use vip_nn::runner::{PolicyBackend, RunnerInput, RunnerOutput};
use vip_nn::NnError;

use crate::error::{Result, ServeError};
use crate::protocol::{self, PolicyInfo, ServerTiming};

type Socket = WebSocket<MaybeTlsStream<TcpStream>>;

/// A blocking WebSocket connection to a policy server.
pub struct Connection {
    socket: Socket,
    info: PolicyInfo,
}

impl Connection {
    /// Connects to `url` (`ws://HOST:PORT`), sending `token` as `Authorization: Bearer` when
    /// given, and reads the server's metadata.
    pub fn open(url: &str, token: Option<&str>) -> Result<Self> {
        let mut request = url
            .into_client_request()
            .map_err(|e| ServeError::Config(format!("bad server url `{url}`: {e}")))?;
        if let Some(token) = token {
            let value = HeaderValue::from_str(&format!("Bearer {token}"))
                .map_err(|_| ServeError::Config("the token must be printable ASCII".into()))?;
            request.headers_mut().insert("authorization", value);
        }
        // Replies are small; no size limit is needed on this side beyond tungstenite's default.
        let (mut socket, _) =
            tungstenite::client::connect_with_config(request, Some(WebSocketConfig::default()), 0)
                .map_err(|e| match e {
                    tungstenite::Error::Http(response) => {
                        let body = response
                            .body()
                            .as_deref()
                            .map(String::from_utf8_lossy)
                            .unwrap_or_default()
                            .trim()
                            .to_string();
                        ServeError::Remote(format!(
                            "{url} refused the connection: HTTP {} {body}",
                            response.status()
                        ))
                    }
                    e => ServeError::WebSocket(format!("{url}: {e}")),
                })?;
        let info = match next_message(&mut socket)? {
            Message::Binary(bytes) => protocol::parse_metadata(&bytes)?,
            Message::Text(text) => return Err(ServeError::Remote(text.to_string())),
            _ => return Err(ServeError::Protocol("the server sent no metadata".into())),
        };
        Ok(Self { socket, info })
    }

    /// What the server said about its policy.
    pub fn info(&self) -> &PolicyInfo {
        &self.info
    }

    /// Sets how long [`Connection::call`] waits for a reply (`None`: forever).
    pub fn set_timeout(&mut self, timeout: Option<Duration>) -> Result<()> {
        if let MaybeTlsStream::Plain(stream) = self.socket.get_ref() {
            stream.set_read_timeout(timeout)?;
            stream.set_write_timeout(timeout)?;
        }
        Ok(())
    }

    /// Sends one raw message and waits for its reply: `Ok(bytes)` for an action map,
    /// [`ServeError::Remote`] for an error the server sent as text.
    pub fn call_raw(&mut self, message: Vec<u8>) -> Result<Vec<u8>> {
        self.socket.send(Message::binary(message))?;
        match next_message(&mut self.socket)? {
            Message::Binary(bytes) => Ok(bytes.to_vec()),
            Message::Text(text) => Err(ServeError::Remote(text.to_string())),
            _ => Err(ServeError::Protocol("the server closed the connection".into())),
        }
    }

    /// Answers one request through the server.
    pub fn call(&mut self, input: &RunnerInput) -> Result<(RunnerOutput, ServerTiming)> {
        let message = protocol::encode_request(input, &self.info.io, &self.info.spec)?;
        let reply = self.call_raw(message)?;
        protocol::parse_reply(&reply, &self.info.io)
    }
}

/// The next data or close message (pings are answered by tungstenite on the way).
fn next_message(socket: &mut Socket) -> Result<Message> {
    loop {
        match socket.read()? {
            Message::Ping(_) | Message::Pong(_) | Message::Frame(_) => continue,
            other => return Ok(other),
        }
    }
}

/// A policy server behind the [`PolicyBackend`] trait. `io`, `spec`, `kind` and `stages` come
/// from the server's metadata; `infer` sends a batch as sequential requests on one connection
/// (the server batches requests of *different* connections).
pub struct RemoteBackend {
    connection: Mutex<Connection>,
    info: PolicyInfo,
}

impl RemoteBackend {
    /// Connects to `url` (`ws://127.0.0.1:8000`) with an optional shared token.
    pub fn connect(url: &str, token: Option<&str>) -> Result<Self> {
        let connection = Connection::open(url, token)?;
        let info = connection.info().clone();
        Ok(Self { connection: Mutex::new(connection), info })
    }

    /// What the server said about its policy.
    pub fn info(&self) -> &PolicyInfo {
        &self.info
    }
}

impl PolicyBackend for RemoteBackend {
    fn io(&self) -> &PolicyIo {
        &self.info.io
    }

    fn spec(&self) -> &DataSpec {
        &self.info.spec
    }

    fn kind(&self) -> &str {
        &self.info.kind
    }

    fn stages(&self) -> usize {
        self.info.stages
    }

    fn infer(&self, inputs: &[RunnerInput]) -> vip_nn::Result<Vec<RunnerOutput>> {
        let mut connection = self
            .connection
            .lock()
            .map_err(|_| NnError::Format("policy server connection poisoned by a panic".into()))?;
        inputs
            .iter()
            .map(|input| {
                connection.call(input).map(|(out, _)| out).map_err(|e| match e {
                    ServeError::Request(m) => NnError::Shape(m),
                    other => NnError::Format(other.to_string()),
                })
            })
            .collect()
    }
}
