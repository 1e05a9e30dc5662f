//! `vip-collect`: where the simulator meets the dataset.
//!
//! - [`observe`]: the one mapping from simulator state to the features a policy sees (feature
//!   names and schema, robot-state vectors, actions, the target's box in each camera), used by
//!   collection and by evaluation alike;
//! - [`record`]: one episode recorded step by step, the same features whoever acts (the
//!   scripted expert, a person teleoperating);
//! - [`collect`]: scripted-expert demonstrations from the simulator, written as a LeRobot v3.0
//!   dataset through `vip_data`'s writer.
//!
//! `vip-data` itself does not link the simulator: reading, checking and loading datasets needs
//! no MuJoCo.

pub mod collect;
pub mod observe;
pub mod record;

vip_core::stage_error! {
    /// Everything that can go wrong collecting.
    pub enum CollectError {
        /// The simulator failed.
        Sim(vip_sim::SimError),
        /// Writing the dataset failed.
        Data(vip_data::DataError),
    }
}
