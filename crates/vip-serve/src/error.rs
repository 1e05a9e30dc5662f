//! The one error type of this crate.

/// What can go wrong while serving or talking to a policy server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A client's request is malformed (wrong keys, shapes, dtypes, bytes); sent back to it.
    #[error("bad request: {0}")]
    Request(String),
    /// The peer broke the protocol (a server without metadata, a reply that is not an action).
    #[error("protocol error: {0}")]
    Protocol(String),
    /// The policy server answered a request with an error message.
    #[error("policy server: {0}")]
    Remote(String),
    /// The policy failed on valid input.
    #[error("policy: {0}")]
    Policy(#[from] vip_nn::NnError),
    /// A WebSocket or network failure.
    #[error("websocket: {0}")]
    WebSocket(String),
    /// Bad settings (address, limits).
    #[error("{0}")]
    Config(String),
}

impl From<tungstenite::Error> for ServeError {
    fn from(e: tungstenite::Error) -> Self {
        ServeError::WebSocket(e.to_string())
    }
}

impl From<std::io::Error> for ServeError {
    fn from(e: std::io::Error) -> Self {
        ServeError::WebSocket(e.to_string())
    }
}

/// Result alias for this crate.
pub type Result<T> = std::result::Result<T, ServeError>;
