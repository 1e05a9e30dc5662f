//! DINOv2 forward parity against committed fixtures from `tests/fixtures/gen_dinov2.py`
//! (Hugging Face transformers `Dinov2Model` and the official torch-hub forward).

use std::path::PathBuf;

use burn::prelude::*;
use vip_nn::import::{self, RawTensor, VitFormat};
use vip_nn::vit::VitConfig;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

fn io() -> import::TensorMap {
    import::read_tensors(&fixture("dinov2_tiny_io.safetensors")).unwrap()
}

fn tiny(offset: f64) -> VitConfig {
    VitConfig::new(24, 2, 2).with_pretrain_image_size(56).with_interpolate_offset(offset)
}

fn to_tensor4(t: &RawTensor, d: &Device) -> Tensor<4> {
    let s: [usize; 4] = t.shape.clone().try_into().unwrap();
    Tensor::from_data(TensorData::new(t.data.clone(), s), d)
}

/// max |a - b| / max |b|
fn rel_err(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(0f32, |m, x| m.max(x.abs()));
    got.iter().zip(want).fold(0f32, |m, (a, b)| m.max((a - b).abs())) / scale
}

fn check(weights: &str, format: Option<VitFormat>, offset: f64, prefix: &str) {
    let d = Device::flex();
    let (vit, _) = import::load_vit(tiny(offset).init(&d), &fixture(weights), format).unwrap();
    let io = io();
    for case in ["a", "b"] {
        let x = to_tensor4(&io[&format!("input_{case}")], &d);
        let want = &io[&format!("{prefix}_{case}")];
        let got = vit.forward(x);
        assert_eq!(got.dims().to_vec(), want.shape);
        let got = got.into_data().try_into_vec::<f32>().unwrap();
        let err = rel_err(&got, &want.data);
        assert!(err < 1e-4, "{weights} case {case}: relative error {err}");
    }
}

/// [`check`] with the layout detected from the file, then named as `format`.
fn check_detected_and_named(weights: &str, format: VitFormat, offset: f64, prefix: &str) {
    check(weights, None, offset, prefix);
    check(weights, Some(format), offset, prefix);
}

#[test]
fn hf_dinov2_matches_transformers() {
    check_detected_and_named("dinov2_tiny_hf.safetensors", VitFormat::HuggingFace, 0.0, "hf");
}

#[test]
fn timm_layout_matches_torch_hub_forward() {
    check_detected_and_named("dinov2_tiny_timm.safetensors", VitFormat::Timm, 0.1, "hub");
}

#[test]
fn chunked_hub_pth_matches_torch_hub_forward() {
    check_detected_and_named("dinov2_tiny_hub.pth", VitFormat::TorchHub, 0.1, "hub");
}

#[test]
fn interpolation_offset_is_what_separates_hub_from_hf() {
    // Same weights, HF resize rule: must match HF's outputs, not the hub's.
    check("dinov2_tiny_timm.safetensors", None, 0.0, "hf");
}

#[test]
fn config_inferred_from_weights() {
    let d = Device::flex();
    let (config, vit, format) =
        import::vit_from_file(&fixture("dinov2_tiny_hf.safetensors"), None, Some(2), &d).unwrap();
    assert_eq!((config, format), (tiny(0.0), VitFormat::HuggingFace));
    let io = io();
    let got =
        vit.forward(to_tensor4(&io["input_a"], &d)).into_data().try_into_vec::<f32>().unwrap();
    assert!(rel_err(&got, &io["hf_a"].data) < 1e-4);
    let (config, _, format) =
        import::vit_from_file(&fixture("dinov2_tiny_hub.pth"), None, Some(2), &d).unwrap();
    assert_eq!((config, format), (tiny(0.1), VitFormat::TorchHub));
}

#[test]
fn wrong_format_flag_is_refused() {
    let err = import::load_vit(
        tiny(0.1).init(&Device::flex()),
        &fixture("dinov2_tiny_hf.safetensors"),
        Some(VitFormat::TorchHub),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("hf layout"), "{err}");
}

#[test]
fn wrong_model_size_names_the_key_and_shapes() {
    // ViT with 3 blocks and width 24 against a 2-block checkpoint: the first missing block.
    let d = Device::flex();
    let refused = |width, blocks, weights| {
        let vit = VitConfig::new(width, blocks, 2).with_pretrain_image_size(56).init(&d);
        import::load_vit(vit, &fixture(weights), None).unwrap_err().to_string()
    };
    let err = refused(24, 3, "dinov2_tiny_timm.safetensors");
    assert!(err.contains("blocks.2."), "{err}");
    let err = refused(48, 2, "dinov2_tiny_hf.safetensors");
    assert!(
        err.contains("blocks.0.attn.proj.bias") && err.contains("[24]") && err.contains("[48]"),
        "{err}"
    );
}

/// A `[1, 3, side, side]` image of deterministic values in [-1, 1].
fn square_image(side: usize, d: &Device) -> Tensor<4> {
    let mut x = 0x2545_f491_u32;
    let data: Vec<f32> = (0..3 * side * side)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            (x as f32 / u32::MAX as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_data(TensorData::new(data, [1, 3, side, side]), d)
}

#[test]
fn weights_load_into_an_encoder_of_another_grid_with_the_position_embedding_resized_once() {
    // The 4x4-grid model is checked against PyTorch above; the same weights loaded into an
    // encoder trained at a 3x3 or 5x5 grid hold the embedding resized at load, and give the
    // same tokens on an image of that grid (where the 4x4 model resizes at every forward).
    let d = Device::flex();
    for (weights, offset) in
        [("dinov2_tiny_hf.safetensors", 0.0), ("dinov2_tiny_timm.safetensors", 0.1)]
    {
        let (reference, _) =
            import::load_vit(tiny(offset).init(&d), &fixture(weights), None).unwrap();
        for grid in [3, 5] {
            let config = tiny(offset).with_pretrain_image_size(14 * grid);
            let (vit, _) = import::load_vit(config.init(&d), &fixture(weights), None).unwrap();
            assert_eq!(vit.pos_embed.dims(), [1, 1 + grid * grid, 24]);
            let x = square_image(14 * grid, &d);
            let want = reference.forward(x.clone()).into_data().try_into_vec::<f32>().unwrap();
            let got = vit.forward(x).into_data().try_into_vec::<f32>().unwrap();
            let err = rel_err(&got, &want);
            assert!(err < 1e-5, "{weights} at grid {grid}: relative error {err}");
        }
    }
}

#[test]
fn a_virt_policy_loads_encoder_weights_and_its_encoder_gives_the_fixtures_tokens() {
    use vip_nn::policies::{PolicyConfig, VirtConfig};
    let d = Device::flex();
    let config = PolicyConfig::Virt(VirtConfig { encoder: tiny(0.0), ..VirtConfig::tiny() });
    let policy = config.init(&d).unwrap();
    let (policy, format) =
        policy.load_encoder(&fixture("dinov2_tiny_hf.safetensors"), None).unwrap();
    assert_eq!(format, VitFormat::HuggingFace);
    let vip_nn::policies::AnyPolicy::Virt(virt) = policy else { unreachable!() };
    let io = io();
    let got = virt.encoder.as_ref().expect("a ViT").forward(to_tensor4(&io["input_a"], &d));
    let err = rel_err(&got.into_data().try_into_vec::<f32>().unwrap(), &io["hf_a"].data);
    assert!(err < 1e-4, "relative error {err}");
    // The baselines have ResNets: refused with one line.
    let act = PolicyConfig::Act(vip_nn::policies::ActConfig::tiny()).init(&d).unwrap();
    let err = act.load_encoder(&fixture("dinov2_tiny_hf.safetensors"), None).unwrap_err();
    assert!(err.to_string().contains("only virt"), "{err}");
}
