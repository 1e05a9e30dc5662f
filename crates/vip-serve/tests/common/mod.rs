//! A tiny VIRT checkpoint with a two-camera data spec, served on a free loopback port.

#![allow(dead_code)]

use std::sync::{Arc, Mutex};
use std::time::Duration;

use burn::prelude::*;
use vip_nn::checkpoint::{save_with_spec, DataSpec, InstructionMode, NormStats};
use vip_nn::policies::preset;
use vip_nn::policy::PolicyIo;
use vip_nn::runner::{PolicyBackend, PolicyRunner, RunnerInput, RunnerOutput};
use vip_serve::{Server, ServerConfig, ServerHandle};

pub fn spec() -> DataSpec {
    DataSpec {
        cameras: vec!["observation.images.front".into(), "observation.images.hand".into()],
        state_keys: vec!["observation.state".into()],
        action_key: "action".into(),
        fps: 30.0,
        task: Some("move_box".into()),
        instruction: InstructionMode::Crop,
        crop_camera: 0,
        crop_expand: 1.5,
        future_offset: 30,
        source_size: Some((64, 48)),
        relative_position_offset: None,
    }
}

/// Saves and loads a randomly initialised virt-tiny with non-trivial statistics.
pub fn runner() -> Arc<PolicyRunner> {
    let config = preset("virt-tiny").expect("preset");
    let device = Device::flex();
    device.seed(7);
    let policy = config.init(&device).expect("init");
    let io = config.io().clone();
    let stats = NormStats {
        action_mean: (0..io.action_dim).map(|i| 0.1 * i as f32).collect(),
        action_std: (0..io.action_dim).map(|i| 0.5 + 0.25 * i as f32).collect(),
        proprio_mean: vec![0.2; io.proprio_dim],
        proprio_std: vec![2.0; io.proprio_dim],
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("tiny.safetensors");
    save_with_spec(&path, &policy, &config, &stats, Some(&spec())).expect("save");
    Arc::new(PolicyRunner::load(&path, &device).expect("load"))
}

pub fn serve(backend: Arc<dyn PolicyBackend>, config: ServerConfig) -> ServerHandle {
    Server::bind("127.0.0.1:0", backend, config).expect("bind").spawn()
}

/// An RGB frame with a deterministic pattern.
pub fn frame(width: usize, height: usize, seed: u8) -> Vec<u8> {
    (0..width * height * 3).map(|i| (i as u32 * 37 + seed as u32 * 101) as u8).collect()
}

pub fn proprio(io: &PolicyIo, offset: f32) -> Vec<f32> {
    (0..io.history * io.proprio_dim).map(|i| offset + 0.05 * i as f32).collect()
}

/// Wraps a backend, records every batch size and sleeps in each call (so requests pile up).
pub struct Recording {
    pub inner: Arc<PolicyRunner>,
    pub batches: Mutex<Vec<usize>>,
    pub delay: Duration,
}

impl PolicyBackend for Recording {
    fn io(&self) -> &PolicyIo {
        self.inner.io()
    }
    fn spec(&self) -> &DataSpec {
        self.inner.spec()
    }
    fn kind(&self) -> &str {
        self.inner.kind()
    }
    fn stages(&self) -> usize {
        self.inner.stages()
    }
    fn infer(&self, inputs: &[RunnerInput]) -> vip_nn::Result<Vec<RunnerOutput>> {
        std::thread::sleep(self.delay);
        self.batches.lock().unwrap().push(inputs.len());
        PolicyBackend::infer(self.inner.as_ref(), inputs)
    }
}

pub fn assert_close(a: &RunnerOutput, b: &RunnerOutput) {
    assert_eq!(a.actions.len(), b.actions.len());
    for (x, y) in a.actions.iter().zip(&b.actions) {
        assert!(
            (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
            "actions differ: {:?} vs {:?}",
            a.actions,
            b.actions
        );
    }
    match (&a.sigma, &b.sigma) {
        (Some(s), Some(t)) => {
            s.iter().zip(t).for_each(|(x, y)| assert!((x - y).abs() <= 1e-4 * (1.0 + y.abs())))
        }
        (None, None) => {}
        _ => panic!("sigma present on one side only"),
    }
    assert_eq!(a.stage, b.stage);
    for (x, y) in a.instruction_box.iter().zip(&b.instruction_box) {
        assert!((x - y).abs() < 1e-6);
    }
}
