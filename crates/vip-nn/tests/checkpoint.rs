//! Checkpoint round trip and refusal of bad files.

use std::collections::HashMap;

use burn::prelude::*;
use vip_nn::checkpoint::{self, NormStats};
use vip_nn::import::{read_safetensors_bytes, read_safetensors_metadata, write_safetensors};
use vip_nn::policies::{PolicyConfig, VirtConfig};
use vip_nn::policy::{Batch, Policy};

/// A virt-tiny checkpoint in a fresh folder (kept while the first value lives), its config, a
/// batch and the prediction of the saved policy on it.
fn setup(name: &str) -> (tempfile::TempDir, PolicyConfig, std::path::PathBuf, Batch, Tensor<3>) {
    let tmp = tmpdir(name);
    let dir = tmp.path();
    let d = Device::flex();
    d.seed(21);
    let config = PolicyConfig::Virt(VirtConfig::tiny());
    let policy = config.init(&d).unwrap();
    let batch = Batch::random(config.io(), 2, 3, 0, &d);
    let pred = policy.predict_chunk(&batch.observation, &batch.instruction);
    let path = dir.join("virt.safetensors");
    let stats = NormStats::identity(4, 6);
    checkpoint::save(&path, &policy, &config, &stats).unwrap();
    (tmp, config, path, batch, pred)
}

#[test]
fn a_virt_with_a_resnet_encoder_round_trips_without_a_vit() {
    use vip_nn::resnet::{NormKind, ResNetConfig};
    let tmp = tmpdir("resnet");
    let d = Device::flex();
    d.seed(22);
    let config = PolicyConfig::Virt(
        VirtConfig::tiny().with_resnet(Some(ResNetConfig::tiny(NormKind::Batch))),
    );
    let policy = config.init(&d).unwrap();
    let batch = Batch::random(config.io(), 2, 3, 0, &d);
    let pred = policy.predict_chunk(&batch.observation, &batch.instruction);
    let path = tmp.path().join("virt.safetensors");
    checkpoint::save(&path, &policy, &config, &NormStats::identity(4, 6)).unwrap();
    let ck = checkpoint::load(&path, &Device::flex()).unwrap();
    assert_eq!(ck.config, config);
    let again = ck.policy.predict_chunk(&batch.observation, &batch.instruction);
    assert_eq!((again - pred).abs().max().into_scalar::<f32>(), 0.0);
    let tensors = read_safetensors_bytes(&std::fs::read(&path).unwrap()).unwrap();
    assert!(tensors.contains_key("resnet.conv1.weight"));
    assert!(!tensors.keys().any(|k| k.starts_with("encoder.")), "no ViT");
    // Its camera tokens are the positions of the last feature map.
    let PolicyConfig::Virt(v) = &config else { unreachable!() };
    let (h, w) =
        ResNetConfig::tiny(NormKind::Batch).feature_size(v.io.image_height, v.io.image_width);
    assert_eq!(tensors["camera_pos"].shape, vec![h * w, v.d_model]);
    // ViT weights cannot go into it.
    let e = ck.policy.load_encoder(&path, None).unwrap_err().to_string();
    assert!(e.contains("ResNet18"), "{e}");
}

/// Why loading `path` fails.
fn refusal(path: &std::path::Path) -> String {
    checkpoint::load(path, &Device::flex()).unwrap_err().to_string()
}

/// A fresh folder for one test, removed when the test ends.
fn tmpdir(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new().prefix(&format!("vip-nn-{name}-")).tempdir().unwrap()
}

#[test]
fn round_trip_gives_identical_predictions() {
    let (_tmp, config, path, batch, pred) = setup("roundtrip");
    let ck = checkpoint::load(&path, &Device::flex()).unwrap();
    assert_eq!(ck.config, config);
    assert_eq!(ck.stats, NormStats::identity(4, 6));
    let again = ck.policy.predict_chunk(&batch.observation, &batch.instruction);
    assert_eq!((again - pred).abs().max().into_scalar::<f32>(), 0.0);
    // PyTorch-style names and layouts.
    let tensors = read_safetensors_bytes(&std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(tensors["encoder.blocks.0.attn.qkv.weight"].shape, vec![96, 32]);
    assert!(tensors.contains_key("encoder.norm.weight"));
    assert!(tensors.contains_key("decoder.0.linear1.bias"));
}

fn tamper(path: &std::path::Path, edit: impl FnOnce(&mut vip_nn::import::TensorMap)) {
    let mut tensors = read_safetensors_bytes(&std::fs::read(path).unwrap()).unwrap();
    let meta: HashMap<String, String> = read_safetensors_metadata(path).unwrap();
    edit(&mut tensors);
    write_safetensors(path, &tensors, meta).unwrap();
}

#[test]
fn missing_tensor_is_refused_with_its_name() {
    let (_tmp, _, path, _, _) = setup("missing");
    tamper(&path, |t| {
        t.remove("decoder.1.cross_attn.value.weight");
    });
    let err = refusal(&path);
    assert!(err.contains("decoder.1.cross_attn.value.weight"), "{err}");
}

#[test]
fn wrong_shape_is_refused_with_its_name_and_shapes() {
    let (_tmp, _, path, _, _) = setup("shape");
    tamper(&path, |t| {
        let x = t.get_mut("action_head.weight").unwrap();
        x.shape = vec![5, 32];
        x.data = vec![0.0; 160];
    });
    let err = refusal(&path);
    assert!(
        err.contains("action_head.weight") && err.contains("[5, 32]") && err.contains("[4, 32]"),
        "{err}"
    );
}

#[test]
fn partial_load_takes_only_the_selected_prefixes() {
    let (_tmp, config, path, batch, _) = setup("partial");
    let d = Device::flex();
    d.seed(99);
    let fresh = config.init(&d).unwrap();
    let before = vip_nn::import::module_tensors(&fresh).unwrap();
    let loaded = checkpoint::load_partial(fresh, &path, &["encoder.", "decoder."], &[]).unwrap();
    let after = vip_nn::import::module_tensors(&loaded).unwrap();
    let file = read_safetensors_bytes(&std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(after["encoder.pos_embed"], file["encoder.pos_embed"]);
    assert_eq!(after["action_head.weight"], before["action_head.weight"]);
    assert_ne!(after["action_head.weight"], file["action_head.weight"]);
    let _ = loaded.predict_chunk(&batch.observation, &batch.instruction);

    // All but the heads: every tensor from the file except the heads', which stay fresh.
    let (load, fresh_heads) = config.transfer_prefixes(vip_nn::policies::Transfer::AllButHeads);
    let loaded =
        checkpoint::load_partial(config.init(&d).unwrap(), &path, load, fresh_heads).unwrap();
    let after = vip_nn::import::module_tensors(&loaded).unwrap();
    for (key, t) in &after {
        let head = fresh_heads.iter().any(|p| key.starts_with(p));
        assert_eq!(t == &file[key], !head, "{key}");
    }
}

#[test]
fn non_checkpoint_file_is_refused() {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/dinov2_tiny_timm.safetensors");
    let err = refusal(&path);
    assert!(err.contains("not a vip-nn policy checkpoint"), "{err}");
}

#[test]
fn batchnorm_running_stats_survive_the_round_trip() {
    use vip_nn::policies::ConvMlpConfig;
    let tmp = tmpdir("bn");
    let dir = tmp.path();
    let d = Device::flex().autodiff();
    d.seed(5);
    let config = PolicyConfig::Convmlp(ConvMlpConfig::tiny());
    let policy = config.init(&d).unwrap();
    let batch = Batch::random(config.io(), 2, 3, 0, &d);
    // a training-mode forward moves the running statistics away from their initial values
    let _ = policy.loss(&batch);
    let tensors = vip_nn::import::module_tensors(&policy).unwrap();
    let key = "backbone.bn1.running_mean";
    assert!(tensors[key].data.iter().any(|x| *x != 0.0), "{key} not updated");
    let path = dir.join("convmlp.safetensors");
    checkpoint::save(&path, &policy, &config, &NormStats::identity(4, 6)).unwrap();
    let ck = checkpoint::load(&path, &Device::flex()).unwrap();
    assert_eq!(vip_nn::import::module_tensors(&ck.policy).unwrap()[key], tensors[key]);
}
