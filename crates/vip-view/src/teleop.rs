//! Teleoperation: a person moves the end-effector target from the page (keyboard or gamepad)
//! and the simulator runs at its control rate, recording each episode through the same
//! [`EpisodeRecorder`] and dataset writer as `vip collect`, so a teleoperated dataset has the
//! expert's features, ground truth included, and every tool reads it alike.
//!
//! The simulator, its cameras (an OpenGL context is bound to the thread that made it) and the
//! writer live on one thread; the server talks to it through [`Teleop`]: commands and buttons
//! go in over a channel, each frame comes out as a PNG of the four cameras.

use std::path::PathBuf;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::sync::{oneshot, watch};
use vip_data::Storage;
use vip_sim::env::CONTROL_HZ;
use vip_sim::scene::TABLE_TOP_Z;
use vip_sim::task::TaskKind;

use crate::{Result, ViewError};

mod session;
use session::Session;

/// End-effector speed at full deflection (m/s).
pub const MOVE_SPEED: f64 = 0.2;
/// Yaw rate at full deflection (rad/s).
pub const YAW_RATE: f64 = 1.2;
/// A command not refreshed for this long stops the arm (the page resends held keys every
/// 200 ms): a closed tab or a lost connection never leaves the arm moving.
pub const COMMAND_TIMEOUT: Duration = Duration::from_millis(600);
/// Where the end-effector target may go (m): above the table, within the arm's reach.
const WORKSPACE: [(f64, f64); 3] =
    [(0.25, 0.78), (-0.38, 0.38), (TABLE_TOP_Z + 0.005, TABLE_TOP_Z + 0.45)];

/// What to teleoperate and where to write it.
#[derive(Debug, Clone)]
pub struct TeleopConfig {
    /// Task (its instruction and success test, as for the expert).
    pub task: TaskKind,
    /// Dataset folder written when the session finishes; must not exist.
    pub out: PathBuf,
    /// Camera size (width, height).
    pub image_size: (usize, usize),
    /// Seed of the first episode's layout; each episode saved or discarded moves to the next.
    pub seed: u64,
    /// Camera storage.
    pub storage: Storage,
}

/// The page's controls at one instant: each axis in -1..1 (keys give -1, 0 or 1; a gamepad's
/// sticks anything between).
#[derive(Debug, Clone, Copy, Default, PartialEq, Deserialize, Serialize)]
pub struct Command {
    /// Velocity of the end-effector target along the table's x (away from the robot), y (to
    /// its left) and z (up), as fractions of [`MOVE_SPEED`].
    #[serde(rename = "move")]
    pub motion: [f64; 3],
    /// Yaw rate as a fraction of [`YAW_RATE`] (positive: counter-clockwise seen from above).
    #[serde(default)]
    pub yaw: f64,
    /// Whether the gripper is closed.
    #[serde(default)]
    pub close: bool,
}

/// Where an episode is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// The scene is laid out; the episode starts on Start.
    Ready,
    /// The simulator runs; the person drives.
    Running,
    /// Over (success and its short tail, or the time limit): save or discard.
    Ended,
    /// The session is over; the dataset was written (or nothing was saved).
    Finished,
}

/// What the page shows about the session.
#[derive(Debug, Clone, Serialize)]
pub struct TeleopStatus {
    /// Task name.
    pub task: String,
    /// The instruction (the task string saved with the episode).
    pub instruction: String,
    /// Output dataset folder.
    pub out: String,
    /// Seed of the current layout.
    pub seed: u64,
    /// Where the episode is.
    pub phase: Phase,
    /// Control steps run in this episode.
    pub step: usize,
    /// The task's time limit (control steps).
    pub max_steps: usize,
    /// Staged reward now.
    pub reward: u32,
    /// The task's full reward.
    pub max_reward: u32,
    /// The task judges the episode a success.
    pub success: bool,
    /// Sub-task stage (stacking: 0 while A is handled, then 1).
    pub stage: usize,
    /// The end-effector target (m, table frame).
    pub target: [f64; 3],
    /// The target's yaw (rad).
    pub yaw: f64,
    /// Whether the gripper is commanded closed.
    pub close: bool,
    /// Where the hand (tool centre point) is (m).
    pub hand: [f64; 3],
    /// The opening between the fingers (m).
    pub gripper: f64,
    /// Episodes saved so far.
    pub saved: usize,
    /// Their frames.
    pub saved_frames: usize,
    /// Episodes discarded.
    pub discarded: usize,
    /// The last thing that happened, in one line.
    pub message: String,
    /// Id of the frame published last.
    pub frame: u64,
    /// Milliseconds the last control step took (render, physics, recording).
    pub step_ms: f64,
    /// Control rate (Hz).
    pub control_hz: f64,
    /// Camera size (width, height); the streamed frame is the four cameras, 2 x 2.
    pub image_size: (usize, usize),
}

/// One streamed frame: the four cameras, 2 x 2, as PNG.
#[derive(Debug, Clone, Default)]
pub struct TeleopFrame {
    /// Increases by one per published frame.
    pub id: u64,
    /// PNG bytes (empty before the first frame); shared, not copied, by each reply.
    pub png: axum::body::Bytes,
}

/// A button on the page (its route is the name in lower case: `POST /api/teleop/save`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Button {
    /// Start the laid-out episode.
    Start,
    /// Save the ended, successful episode and lay out the next.
    Save,
    /// Drop the current episode and lay out the next.
    Discard,
    /// Write the dataset and end the session.
    Finish,
}

enum Request {
    Command(Command),
    Button(Button),
}

type Reply = oneshot::Sender<std::result::Result<TeleopStatus, String>>;

/// A running teleoperation session: the simulator thread and what the server reads of it.
pub struct Teleop {
    requests: Mutex<mpsc::Sender<(Request, Reply)>>,
    status: Arc<Mutex<TeleopStatus>>,
    frames: watch::Receiver<Arc<TeleopFrame>>,
    finished: watch::Receiver<Option<std::result::Result<String, String>>>,
    thread: Mutex<Option<JoinHandle<()>>>,
}

impl Teleop {
    /// Starts the simulator thread: the scene, the cameras and the dataset writer are set up
    /// before this returns, so a bad `--out` or image size fails here, in one line.
    pub fn start(cfg: TeleopConfig) -> Result<Self> {
        if cfg.task == TaskKind::PretrainMix {
            return Err(ViewError::Usage(
                "pretrain_mix has no single instruction to teleoperate; choose move_box, \
                 transport_box or stack_boxes"
                    .into(),
            ));
        }
        let (tx, rx) = mpsc::channel::<(Request, Reply)>();
        let (frame_tx, frames) = watch::channel(Arc::new(TeleopFrame::default()));
        let (done_tx, finished) = watch::channel(None);
        let (ready_tx, ready_rx) = mpsc::channel::<std::result::Result<TeleopStatus, String>>();
        let status: Arc<Mutex<TeleopStatus>> = Arc::new(Mutex::new(initial_status(&cfg)));
        let shared = status.clone();
        let thread = std::thread::Builder::new()
            .name("vip-teleop-sim".into())
            .spawn(move || {
                let session = Session::new(cfg, shared, frame_tx);
                let mut session = match session {
                    Ok(s) => s,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e.to_string()));
                        return;
                    }
                };
                let _ = ready_tx.send(Ok(session.status()));
                let outcome = session.run(rx);
                let _ = done_tx.send(Some(outcome.map_err(|e| e.to_string())));
            })
            .map_err(|e| ViewError::Usage(format!("starting the simulator thread: {e}")))?;
        match ready_rx.recv() {
            Ok(Ok(_)) => {}
            Ok(Err(e)) => {
                let _ = thread.join();
                return Err(ViewError::Usage(e));
            }
            Err(_) => {
                let _ = thread.join();
                return Err(ViewError::Usage(
                    "the simulator thread stopped while setting up".into(),
                ));
            }
        }
        Ok(Self {
            requests: Mutex::new(tx),
            status,
            frames,
            finished,
            thread: Mutex::new(Some(thread)),
        })
    }

    /// The session now.
    pub fn status(&self) -> TeleopStatus {
        self.status.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// The frames as they are published.
    pub fn frames(&self) -> watch::Receiver<Arc<TeleopFrame>> {
        self.frames.clone()
    }

    /// Becomes `Some` when the session is over: the line saying what was written, or why it
    /// failed.
    pub fn finished(&self) -> watch::Receiver<Option<std::result::Result<String, String>>> {
        self.finished.clone()
    }

    /// Sets the controls (they hold until the next command, or stop after
    /// [`COMMAND_TIMEOUT`]).
    pub async fn command(&self, command: Command) -> std::result::Result<TeleopStatus, String> {
        self.request(Request::Command(command)).await
    }

    /// Presses a button; an error says, in one line, why it does nothing now.
    pub async fn press(&self, button: Button) -> std::result::Result<TeleopStatus, String> {
        self.request(Request::Button(button)).await
    }

    async fn request(&self, request: Request) -> std::result::Result<TeleopStatus, String> {
        let (tx, rx) = oneshot::channel();
        let sent = self.requests.lock().unwrap_or_else(|e| e.into_inner()).send((request, tx));
        if sent.is_err() {
            return Err("the teleoperation session is over".into());
        }
        rx.await.unwrap_or_else(|_| Err("the teleoperation session is over".into()))
    }

    /// Finishes the session (as the Finish button) and waits for the simulator thread: what
    /// was saved is written. Returns the line saying what was written.
    pub fn close(&self) -> std::result::Result<String, String> {
        let (tx, rx) = oneshot::channel();
        let _ = self
            .requests
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .send((Request::Button(Button::Finish), tx));
        drop(rx);
        if let Some(t) = self.thread.lock().unwrap_or_else(|e| e.into_inner()).take() {
            if t.join().is_err() {
                return Err("the simulator thread panicked; nothing written".into());
            }
        }
        self.finished.borrow().clone().unwrap_or_else(|| Err("the session ended early".into()))
    }
}

fn initial_status(cfg: &TeleopConfig) -> TeleopStatus {
    TeleopStatus {
        task: cfg.task.name().into(),
        instruction: String::new(),
        out: cfg.out.display().to_string(),
        seed: cfg.seed,
        phase: Phase::Ready,
        step: 0,
        max_steps: cfg.task.max_steps(),
        reward: 0,
        max_reward: cfg.task.max_reward(),
        success: false,
        stage: 0,
        target: [0.0; 3],
        yaw: 0.0,
        close: false,
        hand: [0.0; 3],
        gripper: 0.0,
        saved: 0,
        saved_frames: 0,
        discarded: 0,
        message: String::new(),
        frame: 0,
        step_ms: 0.0,
        control_hz: CONTROL_HZ,
        image_size: cfg.image_size,
    }
}
