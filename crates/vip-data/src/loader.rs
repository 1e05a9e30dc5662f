//! Parallel, prefetching batch loading. Worker `w` of `W` assembles batches `w, w+W, …` of
//! an endless sequence of seeded epoch shuffles; the consumer takes them round-robin, so the
//! batch sequence depends only on the seed, whatever the thread timing.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use crossbeam_channel::{bounded, Receiver};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::{DataError, Result};
use crate::frames::FrameStore;
use crate::reader::LeRobotDataset;
use crate::window::{WindowConfig, WindowSampler};

/// A batch, laid out for the trainer (images stay 8-bit; the model normalises them).
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// Dataset rows of the current frames.
    pub rows: Vec<usize>,
    /// `[batch, cameras, height, width, 3]` current frames.
    pub images: Vec<u8>,
    /// `[batch, cameras, height, width, 3]` future frames t+K (empty when not requested).
    pub future: Vec<u8>,
    /// `[batch, chunk, action_dim]`.
    pub actions: Vec<f32>,
    /// `[batch, chunk]`, true = padding.
    pub action_pad: Vec<bool>,
    /// `[batch, history, state_dim]`.
    pub proprio: Vec<f32>,
    /// `[batch, history]`, true = padding.
    pub proprio_pad: Vec<bool>,
}

/// Loader settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LoaderConfig {
    /// Samples per batch.
    pub batch_size: usize,
    /// Worker threads.
    pub workers: usize,
    /// Batches each worker may have ready ahead of the consumer.
    pub prefetch: usize,
    /// Shuffle seed.
    pub seed: u64,
    /// Also gather the future frames t+K.
    pub future_frames: bool,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self { batch_size: 64, workers: 2, prefetch: 2, seed: 0, future_frames: true }
    }
}

/// An endless, deterministic stream of batches assembled in background threads.
pub struct BatchLoader {
    receivers: Vec<Receiver<Batch>>,
    next: usize,
    stop: Arc<AtomicBool>,
    handles: Vec<JoinHandle<()>>,
}

/// Rows of batch `k`: consecutive items of the seeded epoch permutations of `rows`.
pub fn batch_rows(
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

/// Gathers one batch.
pub fn assemble(
    sampler: &WindowSampler,
    frames: &FrameStore,
    rows: Vec<usize>,
    future_frames: bool,
) -> Batch {
    let nc = frames.cameras.len();
    let fb = frames.frame_bytes();
    let mut b = Batch {
        images: Vec::with_capacity(rows.len() * nc * fb),
        future: Vec::with_capacity(if future_frames { rows.len() * nc * fb } else { 0 }),
        actions: Vec::new(),
        action_pad: Vec::new(),
        proprio: Vec::new(),
        proprio_pad: Vec::new(),
        rows: Vec::new(),
    };
    for &row in &rows {
        let w = sampler.window(row);
        for c in 0..nc {
            b.images.extend_from_slice(frames.frame(c, row));
        }
        if future_frames {
            for c in 0..nc {
                b.future.extend_from_slice(frames.frame(c, w.future_row));
            }
        }
        b.actions.extend_from_slice(&w.actions);
        b.action_pad.extend_from_slice(&w.action_pad);
        b.proprio.extend_from_slice(&w.proprio);
        b.proprio_pad.extend_from_slice(&w.proprio_pad);
    }
    b.rows = rows;
    b
}

impl BatchLoader {
    /// Starts the workers over `rows` (the usable training rows of `ds`).
    pub fn new(
        ds: Arc<LeRobotDataset>,
        frames: Arc<FrameStore>,
        window: WindowConfig,
        rows: Vec<usize>,
        cfg: LoaderConfig,
    ) -> Result<Self> {
        if rows.is_empty() || cfg.batch_size == 0 {
            return Err(DataError::Usage(
                "the loader needs at least one row and a positive batch size".into(),
            ));
        }
        WindowSampler::new(&ds, window.clone())?; // validate features before spawning
        let workers = cfg.workers.max(1);
        let stop = Arc::new(AtomicBool::new(false));
        let rows = Arc::new(rows);
        let mut receivers = Vec::new();
        let mut handles = Vec::new();
        for w in 0..workers {
            let (tx, rx) = bounded::<Batch>(cfg.prefetch.max(1));
            let (ds, frames, rows, stop, window, cfg) = (
                ds.clone(),
                frames.clone(),
                rows.clone(),
                stop.clone(),
                window.clone(),
                cfg.clone(),
            );
            handles.push(std::thread::spawn(move || {
                let sampler = WindowSampler::new(&ds, window).expect("validated");
                let mut cache = None;
                let mut k = w;
                while !stop.load(Ordering::Relaxed) {
                    let batch_rows = batch_rows(&rows, cfg.batch_size, cfg.seed, k, &mut cache);
                    let batch = assemble(&sampler, &frames, batch_rows, cfg.future_frames);
                    if tx.send(batch).is_err() {
                        break;
                    }
                    k += workers;
                }
            }));
            receivers.push(rx);
        }
        Ok(Self { receivers, next: 0, stop, handles })
    }
}

impl Iterator for BatchLoader {
    type Item = Batch;
    fn next(&mut self) -> Option<Batch> {
        let rx = &self.receivers[self.next % self.receivers.len()];
        self.next += 1;
        rx.recv().ok()
    }
}

impl Drop for BatchLoader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.receivers.clear(); // unblocks senders
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}
