//! Background threads assembling the batches of steps `start, start + 1, …` in order; the
//! rows of batch `k` come from seeded epoch shuffles, so they depend only on the seed and `k`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver};
use vip_data::loader::batch_rows;

use super::{HostBatch, TrainData};
use crate::error::{Result, TrainError};

/// Background threads assembling the batches of steps `start, start + 1, …` in order.
pub struct Loader {
    receivers: Vec<Receiver<Result<HostBatch>>>,
    next: usize,
    stop: Arc<AtomicBool>,
    handles: Vec<JoinHandle<()>>,
    /// Time the consumer spent blocked waiting for batches.
    pub waited: Duration,
}

impl Loader {
    /// Starts `workers` threads; worker `w` builds steps `start + w`, `start + w + workers`, ….
    pub fn new(
        data: Arc<TrainData>,
        batch_size: usize,
        seed: u64,
        start: usize,
        workers: usize,
        prefetch: usize,
    ) -> Self {
        let workers = workers.max(1);
        let stop = Arc::new(AtomicBool::new(false));
        let mut receivers = Vec::new();
        let mut handles = Vec::new();
        let all: Arc<Vec<usize>> = Arc::new((0..data.len()).collect());
        for w in 0..workers {
            let (tx, rx) = bounded(prefetch.max(1));
            let (data, stop, all) = (data.clone(), stop.clone(), all.clone());
            handles.push(std::thread::spawn(move || {
                let mut cache = None;
                let mut step = start + w;
                while !stop.load(Ordering::Relaxed) {
                    let samples = batch_rows(&all, batch_size, seed, step, &mut cache);
                    if tx.send(data.assemble(step, &samples)).is_err() {
                        break;
                    }
                    step += workers;
                }
            }));
            receivers.push(rx);
        }
        Self { receivers, next: 0, stop, handles, waited: Duration::ZERO }
    }

    /// The next step's batch (blocks until a worker has it).
    pub fn next_batch(&mut self) -> Result<HostBatch> {
        let t = Instant::now();
        let rx = &self.receivers[self.next % self.receivers.len()];
        self.next += 1;
        let out = rx.recv().map_err(|_| TrainError::Usage("data loader stopped".into()))?;
        self.waited += t.elapsed();
        out
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.receivers.clear();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}
