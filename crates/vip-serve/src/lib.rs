//! `vip serve`: a policy server for real robots, on openpi's WebSocket policy protocol, so
//! robot code that uses PyPI's `openpi-client` (`WebsocketClientPolicy`) talks to a VIP policy
//! unchanged.
//!
//! - [`server`]: loads nothing itself; serves any [`vip_nn::runner::PolicyBackend`] (usually a
//!   [`vip_nn::runner::PolicyRunner`]) to many clients, batching concurrent requests.
//! - [`protocol`]: the metadata, observation and action messages; [`msgpack`]: MessagePack with
//!   NumPy arrays as openpi's `msgpack_numpy` writes them.
//! - [`client`]: [`RemoteBackend`], the server behind the `PolicyBackend` trait, for evaluators.
//! - [`load`]: the load tester behind `vip bench serve`.

#![warn(missing_docs)]

pub mod client;
pub mod error;
pub mod load;
pub mod msgpack;
pub mod protocol;
pub mod server;

pub use client::{Connection, RemoteBackend};
pub use error::{Result, ServeError};
pub use server::{Server, ServerConfig, ServerHandle, ServerStats};
