//! `vip-flow`: data preparation: point flows and target boxes, what a dataset needs beyond
//! its recordings before training.
//!
//! Point flows, the pre-training instruction (paper §3.2): for a clip from frame t to the future frame t+K of one camera: sample a uniform grid on
//! frame t, track it, drop the flows that stay static or are mostly invisible; fewer than
//! three moving flows make the clip unusable for pre-training; otherwise sample extra points
//! around the moving ones and track those too, keeping a fixed budget of points.
//!
//! - [`tracker`]: the `Tracker` trait (frames + query points → positions and visibility);
//! - [`klt`]: pyramidal Lucas–Kanade with forward–backward and patch-correlation checks;
//! - [`sim`]: exact flows from the simulator, replaying a dataset's recorded state;
//! - [`extract`]: the two-stage moving-point extraction;
//! - [`store`]: the `flows/` sidecar of a dataset (per-episode parquet parts, resumable);
//! - [`viz`]: tracks drawn over frames;
//! - [`detect`]: target boxes from YOLOv8/YOLOv10 detectors (letterbox, decoding, NMS; ONNX
//!   with feature `onnx`), the fine-tuning instruction for datasets without ground truth;
//! - [`boxes`]: box files (a detector's output or the user's labels) and their table per
//!   dataset row ([`boxes::BoxTable`]), as training reads them.

pub mod boxes;
pub mod compare;
pub mod detect;
pub mod extract;
pub mod klt;
#[cfg(feature = "onnx")]
pub mod onnx;
pub mod sim;
pub mod store;
pub mod tracker;
pub mod viz;

vip_core::stage_error! {
    /// Errors of flow extraction.
    pub enum FlowError {
        /// Dataset problems.
        Data(vip_data::DataError),
        /// Simulator problems.
        Sim(vip_sim::SimError),
    }
}
