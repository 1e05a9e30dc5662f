//! Teleoperation: a person moves the end-effector target from the page (keyboard or gamepad)
//! and the simulator runs at its control rate, recording each episode through the same
//! [`EpisodeRecorder`] and dataset writer as `vip collect`, so a teleoperated dataset has the
//! expert's features, ground truth included, and every tool reads it alike.
//!
//! The simulator, its cameras (an OpenGL context is bound to the thread that made it) and the
//! writer live on one thread; the server talks to it through [`Teleop`]: commands and buttons
//! go in over a channel, each frame comes out as a PNG of the four cameras.

use std::path::PathBuf;
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio::sync::{oneshot, watch};
use vip_collect::collect::{writer_options, DEFAULT_TAIL_SECONDS};
use vip_collect::record::EpisodeRecorder;
use vip_data::media::RgbImage;
use vip_data::{DatasetWriter, Storage};
use vip_sim::camera::{CameraRig, Frames, RenderOptions};
use vip_sim::env::{Action, TabletopEnv, CONTROL_HZ};
use vip_sim::expert::down_quat;
use vip_sim::robot::GRIPPER_MAX_WIDTH;
use vip_sim::scene::TABLE_TOP_Z;
use vip_sim::task::TaskKind;

use crate::{Result, ViewError};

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
    /// PNG bytes (empty before the first frame).
    pub png: Vec<u8>,
}

/// A button on the page.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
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

/// The simulator thread's state.
struct Session {
    cfg: TeleopConfig,
    env: TabletopEnv,
    rig: CameraRig,
    writer: Option<DatasetWriter>,
    recorder: EpisodeRecorder,
    /// The cameras now: shown on the page, and the next step's observation.
    frames: Frames,
    phase: Phase,
    seed: u64,
    command: Command,
    commanded_at: Instant,
    target: [f64; 3],
    yaw: f64,
    stage: usize,
    tail_left: usize,
    saved: usize,
    saved_frames: usize,
    discarded: usize,
    message: String,
    frame_id: u64,
    step_ms: f64,
    shared: Arc<Mutex<TeleopStatus>>,
    frame_tx: watch::Sender<Arc<TeleopFrame>>,
}

impl Session {
    fn new(
        cfg: TeleopConfig,
        shared: Arc<Mutex<TeleopStatus>>,
        frame_tx: watch::Sender<Arc<TeleopFrame>>,
    ) -> Result<Self> {
        let (w, h) = cfg.image_size;
        // The target boxes need segmentation, as when collecting.
        let options = RenderOptions { depth: false, segmentation: true };
        let (mut env, mut rig) = CameraRig::with_scene(cfg.task, w, h, options)?;
        let writer = DatasetWriter::create(&cfg.out, writer_options(cfg.task, w, h, cfg.storage))
            .map_err(vip_collect::CollectError::from)?;
        env.reset(cfg.seed);
        let frames = rig.render(&mut env)?;
        let mut s = Self {
            seed: cfg.seed,
            cfg,
            env,
            rig,
            writer: Some(writer),
            recorder: EpisodeRecorder::new(),
            frames,
            phase: Phase::Ready,
            command: Command::default(),
            commanded_at: Instant::now(),
            target: [0.0; 3],
            yaw: 0.0,
            stage: 0,
            tail_left: 0,
            saved: 0,
            saved_frames: 0,
            discarded: 0,
            message: String::new(),
            frame_id: 0,
            step_ms: 0.0,
            shared,
            frame_tx,
        };
        s.lay_out(s.seed)?;
        s.message = "press Start (Enter) to begin".into();
        s.publish()?;
        Ok(s)
    }

    /// Resets the scene to `seed`'s layout and renders it; the target starts where the hand is.
    fn lay_out(&mut self, seed: u64) -> Result<()> {
        self.seed = seed;
        self.env.reset(seed);
        let s = self.env.robot_state();
        self.target = s.ee_pos;
        self.yaw = yaw_of_down_quat(s.ee_quat).unwrap_or(0.0);
        self.command = Command::default();
        self.recorder = EpisodeRecorder::new();
        self.stage = 0;
        self.tail_left = (DEFAULT_TAIL_SECONDS * CONTROL_HZ).round() as usize;
        self.phase = Phase::Ready;
        self.frames = self.rig.render(&mut self.env)?;
        Ok(())
    }

    fn status(&self) -> TeleopStatus {
        let info = self.env.info();
        let robot = self.env.robot_state();
        TeleopStatus {
            task: self.cfg.task.name().into(),
            instruction: self.env.layout().text(),
            out: self.cfg.out.display().to_string(),
            seed: self.seed,
            phase: self.phase,
            step: info.step,
            max_steps: self.cfg.task.max_steps(),
            reward: info.reward,
            max_reward: self.cfg.task.max_reward(),
            success: info.success,
            stage: self.stage,
            target: self.target,
            yaw: self.yaw,
            close: self.command.close,
            hand: robot.ee_pos,
            gripper: robot.gripper,
            saved: self.saved,
            saved_frames: self.saved_frames,
            discarded: self.discarded,
            message: self.message.clone(),
            frame: self.frame_id,
            step_ms: self.step_ms,
            control_hz: CONTROL_HZ,
            image_size: self.cfg.image_size,
        }
    }

    /// Renders the cameras now, publishes them and the status.
    fn publish(&mut self) -> Result<()> {
        let (w, h) = (self.frames.width, self.frames.height);
        let views: Vec<&[u8]> = self.frames.cameras.iter().map(|c| c.rgb.as_slice()).collect();
        let png = RgbImage::tile(&views, w, h, 2)
            .png_bytes()
            .map_err(|e| ViewError::Usage(format!("encoding a frame: {e}")))?;
        self.frame_id += 1;
        *self.shared.lock().unwrap_or_else(|e| e.into_inner()) = self.status();
        self.frame_tx.send_replace(Arc::new(TeleopFrame { id: self.frame_id, png }));
        Ok(())
    }

    fn update_status(&self) {
        *self.shared.lock().unwrap_or_else(|e| e.into_inner()) = self.status();
    }

    /// Serves requests and runs the control loop until Finish (or the server goes away).
    fn run(&mut self, requests: mpsc::Receiver<(Request, Reply)>) -> Result<String> {
        let tick = Duration::from_secs_f64(1.0 / CONTROL_HZ);
        let mut next = Instant::now();
        loop {
            loop {
                let wait = if self.phase == Phase::Running {
                    next.saturating_duration_since(Instant::now())
                } else {
                    Duration::from_millis(200)
                };
                match requests.recv_timeout(wait) {
                    Ok((request, reply)) => {
                        let finish = matches!(request, Request::Button(Button::Finish));
                        let answer = self.handle(request);
                        if finish {
                            let outcome = self.finish();
                            let _ = reply.send(match &outcome {
                                Ok(_) => Ok(self.status()),
                                Err(e) => Err(e.to_string()),
                            });
                            return outcome;
                        }
                        let _ = reply.send(answer);
                    }
                    Err(RecvTimeoutError::Timeout) => break,
                    Err(RecvTimeoutError::Disconnected) => return self.finish(),
                }
            }
            if self.phase == Phase::Running {
                if let Err(e) = self.step() {
                    self.phase = Phase::Ended;
                    self.message = format!("the simulator failed ({e}); discard this episode");
                    self.update_status();
                }
                next += tick;
                // Behind by more than a step (a slow machine): run at the pace it can.
                let now = Instant::now();
                if next + tick < now {
                    next = now;
                }
            } else {
                next = Instant::now();
            }
        }
    }

    fn handle(&mut self, request: Request) -> std::result::Result<TeleopStatus, String> {
        match request {
            Request::Command(c) => {
                self.command = Command {
                    motion: c.motion.map(|v| if v.is_finite() { v.clamp(-1.0, 1.0) } else { 0.0 }),
                    yaw: if c.yaw.is_finite() { c.yaw.clamp(-1.0, 1.0) } else { 0.0 },
                    close: c.close,
                };
                self.commanded_at = Instant::now();
                Ok(self.status())
            }
            Request::Button(Button::Start) => match self.phase {
                Phase::Ready => {
                    self.phase = Phase::Running;
                    self.message = format!("seed {}: {}", self.seed, self.env.layout().text());
                    self.update_status();
                    Ok(self.status())
                }
                Phase::Running => Err("the episode is already running".into()),
                _ => Err("save or discard the episode that ended first".into()),
            },
            Request::Button(Button::Save) => self.save(),
            Request::Button(Button::Discard) => {
                if self.phase == Phase::Ready {
                    return Err("nothing to discard: the episode has not started".into());
                }
                self.discarded += 1;
                let was = self.seed;
                self.next_layout(format!("discarded the episode of seed {was}"))
            }
            Request::Button(Button::Finish) => Ok(self.status()),
        }
    }

    fn save(&mut self) -> std::result::Result<TeleopStatus, String> {
        match self.phase {
            Phase::Ended if self.env.success() => {}
            Phase::Ended => {
                return Err("the episode did not succeed (judged by the task, as for the expert): \
                     discard it"
                    .into())
            }
            Phase::Running if self.env.success() => {
                return Err("the episode succeeded; saving once its short tail is recorded".into())
            }
            Phase::Running => return Err("the episode has not succeeded yet".into()),
            _ => return Err("nothing to save: the episode has not started".into()),
        }
        let recorder = std::mem::take(&mut self.recorder);
        let frames = recorder.len();
        let record = recorder.finish(self.env.layout().text());
        let writer = self.writer.as_mut().expect("the writer lives until Finish");
        if let Err(e) = writer.add_episode(&record) {
            return Err(format!("saving failed ({e}); the episode was dropped"));
        }
        self.saved += 1;
        self.saved_frames += frames;
        let was = self.seed;
        self.next_layout(format!("saved the episode of seed {was} ({frames} frames)"))
    }

    fn next_layout(&mut self, message: String) -> std::result::Result<TeleopStatus, String> {
        self.lay_out(self.seed + 1)
            .map_err(|e| format!("laying out seed {} failed ({e})", self.seed + 1))?;
        self.message = format!("{message}; press Start for seed {}", self.seed);
        self.publish().map_err(|e| e.to_string())?;
        Ok(self.status())
    }

    /// One control step: the command moves the target, the recorder records the observation
    /// (the frames rendered after the previous step) and runs the action, the cameras render
    /// the result, which is published.
    fn step(&mut self) -> Result<()> {
        let t0 = Instant::now();
        let dt = 1.0 / CONTROL_HZ;
        let fresh = self.commanded_at.elapsed() < COMMAND_TIMEOUT;
        let (motion, yaw_rate) =
            if fresh { (self.command.motion, self.command.yaw) } else { ([0.0; 3], 0.0) };
        for (i, (lo, hi)) in WORKSPACE.iter().enumerate() {
            self.target[i] = (self.target[i] + motion[i] * MOVE_SPEED * dt).clamp(*lo, *hi);
        }
        self.yaw = wrap_angle(self.yaw + yaw_rate * YAW_RATE * dt);
        let action = Action::EndEffector {
            pos: self.target,
            quat: down_quat(self.yaw),
            gripper: if self.command.close { 0.0 } else { GRIPPER_MAX_WIDTH },
        };
        // The stage as evaluation's rule sets it (`vip eval --stage-source rule`): once A lies
        // released at its goal, the instruction is B.
        let instruction = self.env.layout().instruction;
        if self.stage == 0 && instruction.on_top.is_some() {
            let first = instruction.target;
            if self.env.at_place_goal(first) && self.env.released(first) {
                self.stage = 1;
            }
        }
        let info = self.recorder.step(&mut self.env, &self.frames, self.stage, &action)?;
        self.frames = self.rig.render(&mut self.env)?;
        if info.success {
            if self.tail_left == 0 || info.step >= self.cfg.task.max_steps() {
                self.phase = Phase::Ended;
                self.message = "success: Enter saves it, Backspace discards it".into();
            } else {
                self.tail_left -= 1;
            }
        } else if info.done {
            self.phase = Phase::Ended;
            self.message = "out of time (not a success): Backspace discards it".into();
        }
        self.step_ms = t0.elapsed().as_secs_f64() * 1e3;
        self.publish()
    }

    /// Writes what was saved (or nothing) and says so in one line.
    fn finish(&mut self) -> Result<String> {
        let Some(writer) = self.writer.take() else {
            return Ok("already finished".into());
        };
        let lost = if self.phase == Phase::Running || self.phase == Phase::Ended {
            " (the episode in progress was not saved)"
        } else {
            ""
        };
        self.phase = Phase::Finished;
        let line = if self.saved == 0 {
            writer.abandon().map_err(vip_collect::CollectError::from)?;
            format!("nothing saved; {} not written{lost}", self.cfg.out.display())
        } else {
            let root = writer.finish().map_err(vip_collect::CollectError::from)?;
            format!(
                "{}: {} episodes, {} frames ({} discarded){lost}",
                root.display(),
                self.saved,
                self.saved_frames,
                self.discarded
            )
        };
        self.message = line.clone();
        self.update_status();
        Ok(line)
    }
}

/// The yaw of a hand pointing straight down (`down_quat(yaw)` = (0, cos, sin, 0) up to sign),
/// `None` if the hand does not point down.
fn yaw_of_down_quat(q: [f64; 4]) -> Option<f64> {
    let [w, x, y, z] = q;
    (w.abs() < 0.2 && z.abs() < 0.2).then(|| wrap_angle(2.0 * y.atan2(x)))
}

fn wrap_angle(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    (a + std::f64::consts::PI).rem_euclid(tau) - std::f64::consts::PI
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_yaw_of_a_downward_hand_round_trips() {
        for yaw in [-3.0, -1.0, 0.0, 0.4, 2.5] {
            let back = yaw_of_down_quat(down_quat(yaw)).unwrap();
            assert!((wrap_angle(back - yaw)).abs() < 1e-9, "{yaw} -> {back}");
        }
        assert!(yaw_of_down_quat([1.0, 0.0, 0.0, 0.0]).is_none());
    }
}
