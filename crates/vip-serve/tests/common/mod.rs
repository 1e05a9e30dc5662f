//! A tiny VIRT checkpoint with a two-camera data spec, served on a free loopback port.

#![allow(dead_code)]

use std::sync::{Arc, Mutex};
use std::time::Duration;

use burn::prelude::*;
use vip_nn::checkpoint::{save_with_spec, DataSpec, NormStats};
use vip_nn::policies::preset;
use vip_nn::policy::PolicyIo;
use vip_nn::runner::{Intercept, PolicyBackend, PolicyRunner, RunnerOutput};
use vip_serve::{Server, ServerConfig, ServerHandle};

pub fn spec() -> DataSpec {
    let cameras = vec!["observation.images.front".into(), "observation.images.hand".into()];
    DataSpec {
        task: Some("move_box".into()),
        source_size: Some((64, 48)),
        ..DataSpec::crop(cameras, 30.0)
    }
}

/// Saves and loads a randomly initialised virt-tiny with non-trivial statistics.
pub fn runner() -> Arc<PolicyRunner> {
    runner_with(preset("virt-tiny").expect("preset"), spec())
}

/// A text-instructed virt-tiny (384-value all-MiniLM-L6-v2 embeddings; needs `make setup`'s
/// sentence encoder).
pub fn text_runner() -> Arc<PolicyRunner> {
    let config = preset("virt-tiny").expect("preset").with_text_dim(384).expect("virt");
    let spec = DataSpec {
        instruction: vip_nn::checkpoint::InstructionMode::Text,
        text_encoder: Some(vip_nn::text::MINILM_SHA256.into()),
        ..spec()
    };
    runner_with(config, spec)
}

fn runner_with(config: vip_nn::policies::PolicyConfig, spec: DataSpec) -> Arc<PolicyRunner> {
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
    save_with_spec(&path, &policy, &config, &stats, Some(&spec)).expect("save");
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

/// A backend that records every batch size and sleeps in each call (so requests pile up).
pub type Recording = Intercept<Arc<PolicyRunner>, (Mutex<Vec<usize>>, Duration)>;

/// Wraps `inner` so that each call sleeps `delay` and records its batch size.
pub fn recording(inner: Arc<PolicyRunner>, delay: Duration) -> Recording {
    Intercept {
        inner,
        state: (Mutex::new(Vec::new()), delay),
        call: |inner, (batches, delay), inputs| {
            std::thread::sleep(*delay);
            batches.lock().unwrap().push(inputs.len());
            PolicyBackend::infer(inner, inputs)
        },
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
