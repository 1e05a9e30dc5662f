//! The policy thread: takes the checked requests waiting in the queue (up to `max_batch`) and
//! answers them with one [`PolicyBackend::infer`] call.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender};
use vip_nn::checkpoint::InstructionMode;
use vip_nn::runner::{OwnedImage, OwnedInstruction, OwnedRunnerInput, PolicyBackend, RunnerOutput};

use super::stats::Counters;
use crate::protocol::{PolicyInfo, ServerTiming};

pub(super) struct Job {
    pub(super) request: OwnedRunnerInput,
    pub(super) enqueued: Instant,
    pub(super) reply: Sender<std::result::Result<(RunnerOutput, ServerTiming), String>>,
}

pub(super) fn warm_up_request(info: &PolicyInfo) -> OwnedRunnerInput {
    let io = &info.io;
    let frame = OwnedImage {
        rgb: vec![128; io.image_width * io.image_height * 3],
        width: io.image_width,
        height: io.image_height,
    };
    OwnedRunnerInput {
        cameras: vec![frame; io.cameras],
        proprio: vec![0.0; io.history * io.proprio_dim],
        instruction: match info.spec.instruction {
            InstructionMode::None => OwnedInstruction::Blank,
            InstructionMode::Text => {
                OwnedInstruction::Prompt("put the red box in the container".into())
            }
            _ => OwnedInstruction::Crop {
                camera: info.spec.crop_camera,
                bbox: [0.25, 0.25, 0.75, 0.75],
                expand: info.spec.crop_expand,
            },
        },
    }
}

/// Refuses an answer that holds NaN or infinity, naming the output: such actions would move a
/// robot anywhere. Whatever the input checks let through (a state in other units that is
/// still under the bound, weights that overflow on an unusual image), no reply carries a
/// non-finite number.
pub(super) fn checked(out: RunnerOutput) -> std::result::Result<RunnerOutput, String> {
    let finite = |values: &[f32]| values.iter().all(|v| v.is_finite());
    let broken = if !finite(&out.actions) {
        Some("actions")
    } else if !out.sigma.as_deref().is_none_or(finite) {
        Some("sigma")
    } else if !finite(&out.instruction_box) {
        Some("instruction box")
    } else {
        None
    };
    match broken {
        None => Ok(out),
        Some(what) => Err(format!(
            "policy error: the policy's {what} came out NaN or infinite for this observation, so no actions are sent; likely cause: an input far outside what it was trained on (a `state` in other units or scaled wrongly, a corrupt image)"
        )),
    }
}

fn infer_guarded(
    backend: &dyn PolicyBackend,
    jobs: &[Job],
) -> std::result::Result<Vec<RunnerOutput>, String> {
    let inputs: Vec<_> = jobs.iter().map(|j| j.request.input()).collect();
    match catch_unwind(AssertUnwindSafe(|| backend.infer(&inputs))) {
        Ok(Ok(out)) if out.len() == jobs.len() => Ok(out),
        Ok(Ok(out)) => Err(format!(
            "server error: the policy gave {} answers for {} requests",
            out.len(),
            jobs.len()
        )),
        Ok(Err(e)) => Err(format!("policy error: {e}")),
        Err(_) => Err("server error: the policy panicked on this request".into()),
    }
}

pub(super) fn run_policy(
    backend: Arc<dyn PolicyBackend>,
    queue: Receiver<Job>,
    counters: Arc<Counters>,
    max_batch: usize,
    batch_wait: Duration,
) {
    while let Ok(first) = queue.recv() {
        let mut batch = vec![first];
        let deadline = Instant::now() + batch_wait;
        while batch.len() < max_batch {
            let next = if batch_wait.is_zero() {
                queue.try_recv().ok()
            } else {
                queue.recv_deadline(deadline).ok()
            };
            match next {
                Some(job) => batch.push(job),
                None => break,
            }
        }
        let start = Instant::now();
        let result = infer_guarded(backend.as_ref(), &batch);
        let infer_ms = start.elapsed().as_secs_f64() * 1e3;
        counters.batches.fetch_add(1, Ordering::Relaxed);
        counters.largest_batch.fetch_max(batch.len(), Ordering::Relaxed);
        match result {
            Ok(outputs) => {
                let size = batch.len();
                for (job, out) in batch.into_iter().zip(outputs) {
                    let queue_ms = start.duration_since(job.enqueued).as_secs_f64() * 1e3;
                    let timing =
                        ServerTiming { infer_ms, queue_ms, batch_size: size, prev_total_ms: None };
                    let _ = job.reply.try_send(checked(out).map(|out| (out, timing)));
                }
            }
            // One request may have broken the batch: answer each on its own.
            Err(_) if batch.len() > 1 => {
                for job in batch {
                    let start = Instant::now();
                    let one = infer_guarded(backend.as_ref(), std::slice::from_ref(&job));
                    let timing = ServerTiming {
                        infer_ms: start.elapsed().as_secs_f64() * 1e3,
                        queue_ms: start.duration_since(job.enqueued).as_secs_f64() * 1e3,
                        batch_size: 1,
                        prev_total_ms: None,
                    };
                    let one = one.and_then(|mut o| checked(o.remove(0)));
                    let _ = job.reply.try_send(one.map(|out| (out, timing)));
                }
            }
            Err(e) => {
                let _ = batch[0].reply.try_send(Err(e));
            }
        }
    }
}
