//! The one error type of this crate.

vip_core::stage_error! {
    /// What can go wrong while training: bad inputs, unreadable runs, errors of the stages below.
    pub enum TrainError {
        /// From the dataset layer.
        Data(vip_data::DataError),
        /// From the flow layer.
        Flow(vip_flow::FlowError),
        /// From the model layer.
        Nn(vip_nn::NnError),
    }
}
