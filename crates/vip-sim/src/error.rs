//! Errors of the simulator, each one line a user can act on.

/// Everything that can go wrong in `vip-sim`.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A task name that is not one of the known tasks.
    #[error(
        "unknown task '{0}': expected one of move_box, transport_box, stack_boxes, pretrain_mix"
    )]
    UnknownTask(String),
    /// An image size the renderer cannot produce.
    #[error(
        "invalid image size {width}x{height}: width and height must be between 16 and {max} pixels"
    )]
    BadImageSize {
        /// Requested width.
        width: usize,
        /// Requested height.
        height: usize,
        /// Largest accepted side.
        max: usize,
    },
    /// An image size string that is not `WxH`.
    #[error("cannot parse image size '{0}': expected WIDTHxHEIGHT, e.g. 154x112")]
    BadImageSizeSyntax(String),
    /// MuJoCo refused the generated model (a bug in the scene generator).
    #[error("MuJoCo could not compile the scene: {0}")]
    Model(String),
    /// The offscreen renderer could not start (EGL missing or broken).
    #[error("offscreen rendering failed: {0}; run `make setup` (installs libegl1 libegl-mesa0 libgl1-mesa-dri)")]
    Render(String),
    /// An action with a wrong length or non-finite values.
    #[error("invalid action: {0}")]
    BadAction(String),
}
