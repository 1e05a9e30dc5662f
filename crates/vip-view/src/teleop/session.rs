//! The simulator thread of a teleoperation session: the 30 Hz loop that steps the arm toward
//! the page's target, renders the cameras, records the episode and answers the buttons.

use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::watch;
use vip_collect::collect::{writer_options, DEFAULT_TAIL_SECONDS};
use vip_collect::record::EpisodeRecorder;
use vip_data::media::RgbImage;
use vip_data::{DatasetWriter, WriterOptions};
use vip_sim::camera::{CameraRig, Frames, RenderOptions};
use vip_sim::env::{Action, TabletopEnv, CONTROL_HZ};
use vip_sim::expert::down_quat;
use vip_sim::robot::GRIPPER_MAX_WIDTH;

use super::{
    Button, Command, Phase, Reply, Request, TeleopConfig, TeleopFrame, TeleopStatus,
    COMMAND_TIMEOUT, MOVE_SPEED, WORKSPACE, YAW_RATE,
};
use crate::{Result, ViewError};

/// The simulator thread's state.
pub(super) struct Session {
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
    pub(super) fn new(
        cfg: TeleopConfig,
        shared: Arc<Mutex<TeleopStatus>>,
        frame_tx: watch::Sender<Arc<TeleopFrame>>,
    ) -> Result<Self> {
        let (w, h) = cfg.image_size;
        // The target boxes need segmentation, as when collecting.
        let options = RenderOptions { depth: false, segmentation: true };
        let (mut env, mut rig) = CameraRig::with_scene(cfg.task, w, h, options)?;
        // The encoders stay out of the terminal's Ctrl+C: vip teleop answers it by writing
        // the episodes saved so far.
        let dataset_options = WriterOptions {
            encoders_in_own_group: true,
            ..writer_options(cfg.task, w, h, cfg.storage)
        };
        let writer = DatasetWriter::create(&cfg.out, dataset_options)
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

    pub(super) fn status(&self) -> TeleopStatus {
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
        self.frame_tx.send_replace(Arc::new(TeleopFrame { id: self.frame_id, png: png.into() }));
        Ok(())
    }

    fn update_status(&self) {
        *self.shared.lock().unwrap_or_else(|e| e.into_inner()) = self.status();
    }

    /// Serves requests and runs the control loop until Finish (or the server goes away).
    pub(super) fn run(&mut self, requests: mpsc::Receiver<(Request, Reply)>) -> Result<String> {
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
