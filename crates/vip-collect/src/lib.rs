//! `vip-collect`: where the simulator meets the dataset.
//!
//! - [`observe`]: the one mapping from simulator state to the features a policy sees (feature
//!   names and schema, robot-state vectors, actions, the target's box in each camera), used by
//!   collection and by evaluation alike;
//! - [`collect`]: scripted-expert demonstrations from the simulator, written as a LeRobot v3.0
//!   dataset through `vip_data`'s writer.
//!
//! `vip-data` itself does not link the simulator: reading, checking and loading datasets needs
//! no MuJoCo.

pub mod collect;
pub mod observe;

/// Everything that can go wrong collecting.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    /// A bad setting (no episodes, negative tail, every episode failed...).
    #[error("{0}")]
    Usage(String),
    /// The simulator failed.
    #[error(transparent)]
    Sim(#[from] vip_sim::SimError),
    /// Writing the dataset failed.
    #[error(transparent)]
    Data(#[from] vip_data::DataError),
}

/// Result alias of this crate.
pub type Result<T, E = CollectError> = std::result::Result<T, E>;
