//! Background threads assembling the batches of steps `start, start + 1, …` in order; the
//! rows of batch `k` come from seeded epoch shuffles, so they depend only on the seed and `k`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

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

/// Sample indices of batch `k`: consecutive items of the seeded epoch permutations of `rows`
/// (`cache` keeps the current epoch's permutation between calls).
fn batch_rows(
    rows: &[usize],
    batch_size: usize,
    seed: u64,
    k: usize,
    cache: &mut Option<(usize, Vec<usize>)>,
) -> Vec<usize> {
    let n = rows.len();
    let mut out = Vec::with_capacity(batch_size);
    for i in 0..batch_size {
        let flat = k * batch_size + i;
        let epoch = flat / n;
        if cache.as_ref().map(|c| c.0) != Some(epoch) {
            let mut perm = rows.to_vec();
            perm.shuffle(&mut ChaCha8Rng::seed_from_u64(
                seed.wrapping_mul(0x9E37_79B9).wrapping_add(epoch as u64),
            ));
            *cache = Some((epoch, perm));
        }
        out.push(cache.as_ref().expect("set above").1[flat % n]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::batch_rows;

    #[test]
    fn epochs_are_seeded_permutations_whatever_the_call_order() {
        let rows: Vec<usize> = (0..10).collect();
        let mut cache = None;
        let all: Vec<usize> = (0..5).flat_map(|k| batch_rows(&rows, 4, 7, k, &mut cache)).collect();
        for epoch in all.chunks(10) {
            let mut e = epoch.to_vec();
            e.sort();
            assert_eq!(e, rows);
        }
        assert_ne!(all[..10], all[10..]);
        // A fresh cache (another worker, a resumed run) gives the same batch.
        assert_eq!(batch_rows(&rows, 4, 7, 3, &mut None), all[12..16]);
        assert_ne!(batch_rows(&rows, 4, 8, 3, &mut None), all[12..16]);
    }
}
