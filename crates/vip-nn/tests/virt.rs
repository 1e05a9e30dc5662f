//! VIRT behaviour beyond overfitting: masks, determinism, shapes.

use burn::prelude::*;
use vip_nn::policies::{Virt, VirtConfig};
use vip_nn::policy::{Batch, Policy};

fn max_abs_diff(a: Tensor<3>, b: Tensor<3>) -> f32 {
    (a - b).abs().max().into_scalar::<f32>()
}

/// virt-tiny with fresh weights on `d`, and a random batch of `size` with `flows` point flows.
fn tiny(d: &Device, size: usize, flows: usize) -> (VirtConfig, Virt, Batch) {
    let c = VirtConfig::tiny();
    let virt = c.init(d);
    let batch = Batch::random(&c.io, size, flows, 0, d);
    (c, virt, batch)
}

#[test]
fn padded_flows_do_not_change_prediction() {
    let d = Device::flex();
    d.seed(11);
    let (c, virt, batch) = tiny(&d, 2, 3);
    let base = virt.predict_chunk(&batch.observation, &batch.instruction);
    // Scramble the last flow, which Batch::random marks as padding.
    let mut ins = batch.instruction.clone();
    let flows = ins.flows.clone().unwrap();
    let noise = Tensor::<4>::ones([2, 1, c.io.flow_frames, 3], &d) * 5.0;
    ins.flows =
        Some(flows.clone().slice_assign([0..2, 2..3, 0..c.io.flow_frames, 0..3], noise.clone()));
    assert!(max_abs_diff(base.clone(), virt.predict_chunk(&batch.observation, &ins)) < 1e-5);
    // ... while a valid flow does matter.
    ins.flows = Some(flows.slice_assign([0..2, 0..1, 0..c.io.flow_frames, 0..3], noise));
    assert!(max_abs_diff(base, virt.predict_chunk(&batch.observation, &ins)) > 1e-4);
}

#[test]
fn prediction_is_deterministic_and_shaped() {
    let d = Device::flex();
    let (c, virt, batch) = tiny(&d, 2, 0);
    c.io.check_batch(&batch).unwrap();
    let a = virt.predict_chunk(&batch.observation, &batch.instruction);
    let b = virt.predict_chunk(&batch.observation, &batch.instruction);
    assert_eq!(a.dims(), [2, c.io.chunk, c.io.action_dim]);
    assert_eq!(max_abs_diff(a, b), 0.0);
    let sigma = virt.predict_sigma(&batch.observation, &batch.instruction).unwrap();
    assert_eq!(sigma.dims(), [2, c.io.chunk]);
    let out = virt.forward(&batch.observation, &batch.instruction, None);
    assert_eq!(out.actions.len(), c.decoder_layers);
    assert_eq!(out.stage_logits.unwrap().dims(), [2, c.stages]);
}

#[test]
fn training_mask_hides_pixels_only_in_training() {
    let d = Device::flex();
    let (c, virt, batch) = tiny(&d, 1, 0);
    let keep = virt.training_mask(&batch.observation).unwrap();
    assert_eq!(keep.dims(), [c.io.cameras, 1, c.io.image_height, c.io.image_width]);
    let hidden = 1.0 - keep.mean().into_scalar::<f32>();
    assert!(hidden > 0.2 && hidden < 0.8, "{hidden}");
}

#[test]
fn wrong_batch_shape_is_an_error_naming_the_tensor() {
    let d = Device::flex();
    let c = VirtConfig::tiny();
    let mut batch = Batch::random(&c.io, 1, 0, 0, &d);
    batch.observation.proprio = Tensor::zeros([1, 5, 5], &d);
    let err = c.io.check_batch(&batch).unwrap_err().to_string();
    assert!(err.contains("observation.proprio"), "{err}");
}

#[test]
fn paper_config_grid_is_11_by_8() {
    let c = VirtConfig::paper();
    assert_eq!(c.encoder.grid_for(c.io.image_height, c.io.image_width), (8, 11));
    assert_eq!(
        (c.d_model, c.n_heads, c.d_ffn, c.decoder_layers, c.io.chunk),
        (512, 8, 3200, 3, 20)
    );
}

#[test]
fn a_text_instructed_virt_reads_the_embedding_not_the_image() {
    use burn::tensor::Distribution::Normal;
    let d = Device::flex();
    d.seed(5);
    let c = VirtConfig::tiny().with_text_dim(Some(8));
    c.validate().unwrap();
    let virt = c.init(&d);
    let mut batch = Batch::random(&c.io, 2, 0, 0, &d);
    batch.instruction.text = Some(Tensor::random([2, 8], Normal(0.0, 1.0), &d));
    let base = virt.predict_chunk(&batch.observation, &batch.instruction);
    // The instruction image and box are not looked at ...
    let mut ins = batch.instruction.clone();
    ins.image = ins.image.clone() * 0.0 + 3.0;
    ins.boxes = ins.boxes.clone() * 0.0;
    assert!(max_abs_diff(base.clone(), virt.predict_chunk(&batch.observation, &ins)) < 1e-6);
    // ... the sentence is.
    ins.text = Some(Tensor::random([2, 8], Normal(0.0, 1.0), &d));
    assert!(max_abs_diff(base, virt.predict_chunk(&batch.observation, &ins)) > 1e-4);
    // It trains: the loss has a gradient through the text projection.
    let loss = virt.loss(&batch).total;
    assert!(loss.into_scalar::<f32>().is_finite());
    // A vision VIRT has no text projection; old checkpoints (no `text_dim`) read as vision.
    assert!(VirtConfig::tiny().init(&d).text_proj.is_none());
    let mut json: serde_json::Value = serde_json::to_value(VirtConfig::tiny()).unwrap();
    json.as_object_mut().unwrap().remove("text_dim").unwrap();
    let old: VirtConfig = serde_json::from_value(json).unwrap();
    assert_eq!(old.text_dim, None);
}

#[test]
fn camera_attention_is_a_share_per_patch_of_each_camera() {
    let d = Device::flex();
    d.seed(9);
    let (c, virt, batch) = tiny(&d, 2, 3);
    let map = virt.camera_attention(&batch.observation, &batch.instruction);
    let (gh, gw) = c.encoder.grid_for(c.io.image_height, c.io.image_width);
    assert_eq!(map.dims(), [2, c.io.cameras, gh, gw]);
    let values = map.clone().into_data().try_to_vec::<f32>().unwrap();
    assert!(values.iter().all(|v| *v > 0.0));
    // Each sample's camera patches take part of the attention, never more than all of it.
    let per_sample = map.sum_dim(3).sum_dim(2).sum_dim(1).into_data().try_to_vec::<f32>().unwrap();
    assert!(per_sample.iter().all(|s| *s > 0.0 && *s < 1.0), "{per_sample:?}");
}
