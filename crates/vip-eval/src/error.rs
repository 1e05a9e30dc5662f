//! The one error type of this crate.

vip_core::stage_error! {
    /// What can go wrong while evaluating.
    pub enum EvalError {
        /// From the dataset layer (writing videos).
        Data(vip_data::DataError),
        /// From the simulator.
        Sim(vip_sim::SimError),
        /// From the model layer.
        Nn(vip_nn::NnError),
    }
}
