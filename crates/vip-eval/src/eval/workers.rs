//! Threads and batching: one simulator per worker thread, the policy on the calling thread
//! answering whatever requests are waiting in one batch.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::{bounded, unbounded, Receiver, Sender};
use vip_core::thread::{catch, join_all};
use vip_nn::runner::{OwnedRunnerInput, PolicyBackend, RunnerInput, RunnerOutput};
use vip_nn::worldmodel::WorldModelRunner;
use vip_sim::camera::{CameraRig, RenderOptions};
use vip_sim::env::TabletopEnv;

use super::config::EvalConfig;
use super::episode::EpisodeRunner;
use super::plumbing::{plumbing, Plumbing};
use super::report::{EpisodeResult, EvalReport};
use crate::error::{EvalError, Result};

/// What a worker sends to the policy thread.
enum ToPolicy {
    /// A request of worker `.0`.
    Infer(usize, OwnedRunnerInput),
    /// An episode's end.
    Done(Result<EpisodeResult>),
}

/// The policy thread's answer to one request.
type Reply = std::result::Result<RunnerOutput, String>;

/// A worker's line to the policy thread.
pub(super) struct PolicyLink {
    worker: usize,
    to_policy: Sender<ToPolicy>,
    replies: Receiver<Reply>,
}

impl PolicyLink {
    /// Sends `request` and waits for its answer.
    pub fn infer(&self, request: OwnedRunnerInput) -> Result<RunnerOutput> {
        let stopped = || EvalError::Usage("evaluation stopped".into());
        self.to_policy.send(ToPolicy::Infer(self.worker, request)).map_err(|_| stopped())?;
        self.replies.recv().map_err(|_| stopped())?.map_err(EvalError::Usage)
    }
}

/// A simulator with the policy cameras' rig at `size`, segmentation on (for crop boxes).
pub(super) fn simulator(
    cfg: &EvalConfig,
    size: (usize, usize),
) -> Result<(TabletopEnv, CameraRig)> {
    let (width, height) = size;
    let options = RenderOptions { depth: false, segmentation: true };
    Ok(CameraRig::with_scene(cfg.task, width, height, options)?)
}

/// Runs the episodes; `progress(done, total)` after each.
pub fn evaluate(
    backend: &dyn PolicyBackend,
    cfg: &EvalConfig,
    progress: &dyn Fn(usize, usize),
) -> Result<EvalReport> {
    if cfg.episodes == 0 {
        return Err(EvalError::Usage("--episodes must be at least 1".into()));
    }
    if cfg.video_every > 0 && cfg.out_dir.is_none() {
        return Err(EvalError::Usage("videos need an output folder (--out)".into()));
    }
    let plumbing = Arc::new(plumbing(backend, cfg)?);
    if let Some(dir) = &cfg.out_dir {
        std::fs::create_dir_all(dir.join("videos")).map_err(|e| EvalError::io(dir, e))?;
    }
    let t0 = Instant::now();
    let workers = cfg.workers.clamp(1, cfg.episodes);
    let next = Arc::new(AtomicUsize::new(0));
    let abort = Arc::new(AtomicBool::new(false));
    let (to_policy, from_workers) = unbounded::<ToPolicy>();
    let mut replies: Vec<Sender<Reply>> = Vec::new();
    let mut handles = Vec::new();
    for w in 0..workers {
        let (tx, rx) = bounded(1);
        replies.push(tx);
        let link = PolicyLink { worker: w, to_policy: to_policy.clone(), replies: rx };
        let (next, abort, cfg, plumbing) =
            (next.clone(), abort.clone(), cfg.clone(), plumbing.clone());
        handles.push(std::thread::spawn(move || worker(&cfg, &plumbing, &next, &abort, link)));
    }
    drop(to_policy);
    let mut results = Vec::new();
    let mut first_error = None;
    let mut sample: Option<OwnedRunnerInput> = None;
    while let Ok(msg) = from_workers.recv() {
        let mut batch = Vec::new();
        let mut handle = |msg: ToPolicy, batch: &mut Vec<(usize, OwnedRunnerInput)>| match msg {
            ToPolicy::Infer(w, r) => batch.push((w, r)),
            ToPolicy::Done(Ok(r)) => {
                results.push(r);
                progress(results.len(), cfg.episodes);
            }
            ToPolicy::Done(Err(e)) => {
                abort.store(true, Ordering::Relaxed);
                first_error.get_or_insert(e);
            }
        };
        handle(msg, &mut batch);
        while let Ok(more) = from_workers.try_recv() {
            handle(more, &mut batch);
        }
        if batch.is_empty() {
            continue;
        }
        let inputs: Vec<RunnerInput> = batch.iter().map(|(_, r)| r.input()).collect();
        match backend.infer(&inputs) {
            Ok(outputs) => {
                for ((w, _), out) in batch.iter().zip(outputs) {
                    let _ = replies[*w].send(Ok(out));
                }
            }
            Err(e) => {
                abort.store(true, Ordering::Relaxed);
                for (w, _) in &batch {
                    let _ = replies[*w].send(Err(e.to_string()));
                }
            }
        }
        drop(inputs);
        if sample.is_none() {
            sample = batch.pop().map(|(_, r)| r);
        }
    }
    let joined = join_all(handles);
    if let Some(e) = first_error {
        return Err(e);
    }
    joined.map_err(|m| EvalError::Usage(format!("an evaluation worker panicked ({m})")))?;
    if results.len() != cfg.episodes {
        return Err(EvalError::Usage(format!(
            "only {} of {} episodes came back from the workers",
            results.len(),
            cfg.episodes
        )));
    }
    let seconds = t0.elapsed().as_secs_f64();
    let inference_hz = match &sample {
        Some(r) => inference_hz(backend, r)?,
        None => f64::NAN,
    };
    Ok(EvalReport::new(backend, cfg, &plumbing, results, inference_hz, workers, seconds))
}

/// Policy calls per second at batch 1 (median of 10 after a warm-up).
fn inference_hz(backend: &dyn PolicyBackend, r: &OwnedRunnerInput) -> Result<f64> {
    let input = [r.input()];
    backend.infer(&input)?;
    let mut times: Vec<f64> = (0..10)
        .map(|_| {
            let t = Instant::now();
            backend.infer(&input).map(|_| t.elapsed().as_secs_f64())
        })
        .collect::<std::result::Result<_, _>>()?;
    times.sort_by(|a, b| a.total_cmp(b));
    Ok(1.0 / times[times.len() / 2])
}

/// One worker thread: a simulator of its own, episodes taken from `next` until none is left.
fn worker(
    cfg: &EvalConfig,
    p: &Plumbing,
    next: &AtomicUsize,
    abort: &AtomicBool,
    link: PolicyLink,
) {
    let set_up = catch(|| {
        let sim = simulator(cfg, p.size)?;
        let world_model = match &p.world_model {
            Some(path) => Some(WorldModelRunner::load(path, &cfg.device.device()?)?),
            None => None,
        };
        Ok((sim, world_model))
    })
    .unwrap_or_else(|m| {
        Err(EvalError::Usage(format!("setting up a simulator: it panicked ({m})")))
    });
    let ((env, rig), world_model) = match set_up {
        Ok(x) => x,
        Err(e) => {
            let _ = link.to_policy.send(ToPolicy::Done(Err(e)));
            return;
        }
    };
    let mut runner = EpisodeRunner { cfg, plumbing: p, env, rig, policy: link, world_model };
    loop {
        let k = next.fetch_add(1, Ordering::Relaxed);
        if k >= cfg.episodes || abort.load(Ordering::Relaxed) {
            break;
        }
        let r = catch(|| {
            #[cfg(test)]
            if k == tests::PANIC_IN_EPISODE.load(Ordering::Relaxed) {
                panic!("injected by the test");
            }
            runner.run(k)
        })
        .unwrap_or_else(|m| {
            Err(EvalError::Usage(format!("episode {k}: the simulator panicked ({m})")))
        });
        // After a panic the simulator may be half updated: this worker stops.
        let failed = r.is_err();
        if runner.policy.to_policy.send(ToPolicy::Done(r)).is_err() || failed {
            break;
        }
    }
}

#[cfg(test)]
mod tests {
    use vip_nn::checkpoint::DataSpec;
    use vip_nn::policy::PolicyIo;
    use vip_sim::task::TaskKind;

    use super::*;

    /// The episode whose worker panics (test builds only).
    pub(super) static PANIC_IN_EPISODE: AtomicUsize = AtomicUsize::new(usize::MAX);

    /// A policy that always asks for the same end-effector pose, gripper open: enough to
    /// drive episodes.
    struct Still {
        io: PolicyIo,
        spec: DataSpec,
    }

    impl PolicyBackend for Still {
        fn io(&self) -> &PolicyIo {
            &self.io
        }
        fn spec(&self) -> &DataSpec {
            &self.spec
        }
        fn kind(&self) -> &str {
            "virt"
        }
        fn stages(&self) -> usize {
            0
        }
        fn infer(&self, inputs: &[RunnerInput]) -> vip_nn::Result<Vec<RunnerOutput>> {
            let pose = [0.45, 0.0, 0.35, 1.0, 0.0, 0.0, 0.0, 1.0];
            let out = RunnerOutput {
                actions: pose.repeat(self.io.chunk),
                sigma: None,
                stage: None,
                instruction_box: [0.0; 4],
            };
            Ok(vec![out; inputs.len()])
        }
    }

    #[test]
    fn a_panicking_episode_fails_the_evaluation_with_one_line() {
        let io = PolicyIo {
            cameras: 1,
            image_height: 24,
            image_width: 32,
            instruction_height: 24,
            instruction_width: 24,
            chunk: 4,
            action_dim: 8,
            proprio_dim: 8,
            history: 1,
            flow_frames: 4,
        };
        let spec = DataSpec::crop(vec!["observation.images.front".into()], 30.0);
        let backend = Still { io, spec };
        let mut cfg = EvalConfig::new(TaskKind::MoveBox, 2);
        cfg.workers = 2;
        PANIC_IN_EPISODE.store(1, Ordering::Relaxed);
        let result = evaluate(&backend, &cfg, &|_, _| {});
        PANIC_IN_EPISODE.store(usize::MAX, Ordering::Relaxed);
        let err = result.expect_err("the evaluation must fail").to_string();
        assert!(err.contains("episode 1") && err.contains("panicked"), "{err}");
        assert!(!err.contains('\n'), "one line: {err}");
    }
}
