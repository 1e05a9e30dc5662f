//! `vip-view`: a local web app, served from the binary, to look at what vip makes and to
//! drive the simulator by hand.
//!
//! - [`source`]: what a folder on the command line is (a LeRobot v3 dataset, a training run,
//!   an evaluation, an experiment, or a folder holding such folders);
//! - [`dataset`]: episodes of any LeRobot v3 dataset, their curves, and their frames decoded on
//!   demand (only the episode in view), with the point flows and target boxes to overlay;
//! - [`folders`]: a run's loss curves (read again on every request, so they are live while it
//!   trains), an evaluation's episodes and videos, an experiment's report;
//! - [`teleop`]: the simulator at its control rate, moved by the page's keyboard or gamepad,
//!   each saved episode written through the dataset writer `vip collect` uses;
//! - [`server`]: the routes (axum on tokio) and the page's assets, compiled in: the app works
//!   offline.

pub mod dataset;
pub mod folders;
pub mod server;
pub mod source;
pub mod teleop;

vip_core::stage_error! {
    /// Everything that can go wrong viewing or teleoperating.
    pub enum ViewError {
        /// Reading a dataset failed.
        Data(vip_data::DataError),
        /// The simulator failed.
        Sim(vip_sim::SimError),
        /// Recording or writing an episode failed.
        Collect(vip_collect::CollectError),
        /// Reading flows failed.
        Flow(vip_flow::FlowError),
        /// Reading a run's metrics failed.
        Plot(vip_eval::plot::PlotError),
    }
}
