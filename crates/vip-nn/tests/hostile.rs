//! Weight files and configs from elsewhere are checked at the boundary: a valid file of
//! another tool loads, a wrong or hostile one is a one-line error naming the file, the tensor
//! or field and what is allowed — never a panic, never an allocation of what a header claims.

mod common;

use std::collections::HashMap;
use std::path::Path;

use burn::prelude::*;
use common::{fixture, pad_header, peak_during, Counting};
use vip_nn::checkpoint::{self, DataSpec, NormStats};
use vip_nn::import::{
    canonical_vit_tensors, infer_vit_config, read_safetensors_metadata, read_tensors, sniff_format,
    write_safetensors, RawTensor, TensorMap, VitFormat, WeightFormat,
};
use vip_nn::policies::{
    ActConfig, ConvMlpConfig, DiffusionConfig, PolicyConfig, VirtConfig, PRESETS,
};
use vip_nn::NnError;

#[global_allocator]
static ALLOC: Counting = Counting;

const MIB: usize = 1 << 20;

fn t(shape: &[usize]) -> RawTensor {
    let n = shape.iter().product();
    RawTensor { shape: shape.to_vec(), data: (0..n).map(|i| i as f32 * 0.5).collect() }
}

fn tmpdir(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new().prefix(&format!("vip-nn-hostile-{name}-")).tempdir().unwrap()
}

/// One line, naming what the test expects.
fn one_line_with(err: &NnError, needles: &[&str]) -> String {
    let text = err.to_string();
    assert!(!text.contains('\n'), "not one line: {text}");
    for n in needles {
        assert!(text.contains(n), "`{n}` not in: {text}");
    }
    text
}

/// `attempt` fails with one line naming `needles`, allocating less than `limit_mib` MiB on the
/// way (`what` says what was refused).
fn refused_within<T>(
    what: &str,
    attempt: impl FnOnce() -> vip_nn::Result<T>,
    needles: &[&str],
    limit_mib: usize,
) {
    let (result, peak) = peak_during(attempt);
    let Err(err) = result else { panic!("expected an error, not a result ({what})") };
    one_line_with(&err, needles);
    assert!(peak < limit_mib * MIB, "{what} allocated {} MiB", peak / MIB);
}

// ---- Case 1: telling formats apart ------------------------------------------------------

#[test]
fn safetensors_whose_header_length_looks_like_pytorch_is_still_safetensors() {
    let tmp = tmpdir("sniff");
    let mut tensors = TensorMap::new();
    tensors.insert("a".into(), t(&[2, 3]));
    tensors.insert("b".into(), t(&[5]));
    let path = tmp.path().join("plain.safetensors");
    write_safetensors(&path, &tensors, HashMap::new()).unwrap();
    let plain = std::fs::read(&path).unwrap();
    // Header length ≡ 0x80 (mod 256): the first byte is PyTorch's pickle opcode; ≡ 0x4B50
    // (mod 65536): the file starts with "PK", like a zip.
    for (name, modulus, residue, first) in
        [("x80", 256, 0x80, &[0x80u8][..]), ("pk", 65536, 0x4B50, &b"PK"[..])]
    {
        let bytes = pad_header(&plain, modulus, residue);
        assert!(bytes.starts_with(first), "{name}: padding did not give the first bytes");
        let file = tmp.path().join(format!("{name}.safetensors"));
        std::fs::write(&file, &bytes).unwrap();
        assert_eq!(sniff_format(&bytes, bytes.len() as u64), Some(WeightFormat::Safetensors));
        let read = read_tensors(&file).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(read, tensors, "{name}");
    }
}

#[test]
fn pytorch_containers_are_recognised_and_read() {
    for (name, format) in [
        ("tiny_zip.pth", WeightFormat::PytorchZip),
        ("tiny_legacy.pth", WeightFormat::PytorchLegacy),
        ("dinov2_tiny_hub.pth", WeightFormat::PytorchZip),
    ] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        assert_eq!(sniff_format(&bytes, bytes.len() as u64), Some(format), "{name}");
    }
    for name in ["tiny_zip.pth", "tiny_legacy.pth"] {
        let map = read_tensors(&fixture(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(map["w"].shape, vec![2, 3], "{name}");
        assert_eq!(map["w"].data, vec![0.5, -1.0, 2.0, 3.25, -4.5, 6.0], "{name}");
        assert_eq!(map["h"].data, vec![1.0, -2.0, 0.5, 4.0], "{name}");
    }
    // Neither: a one-line error naming the file and what was expected.
    let tmp = tmpdir("neither");
    let file = tmp.path().join("notes.txt");
    std::fs::write(&file, b"hello, these are not weights").unwrap();
    let err = read_tensors(&file).unwrap_err();
    one_line_with(&err, &["notes.txt", "not a weight file", "safetensors", "PyTorch"]);
    // A folder is not read as a file.
    let err = read_tensors(tmp.path()).unwrap_err();
    one_line_with(&err, &["not a regular file"]);
}

// ---- Case 2: zero-dimensional tensors ---------------------------------------------------

#[test]
fn scalar_tensors_are_one_element_in_both_formats() {
    let tmp = tmpdir("scalar");
    let mut tensors = TensorMap::new();
    tensors.insert("s".into(), RawTensor { shape: vec![], data: vec![2.5] });
    let path = tmp.path().join("scalar.safetensors");
    write_safetensors(&path, &tensors, HashMap::new()).unwrap();
    assert_eq!(read_tensors(&path).unwrap(), tensors);
    let pth = read_tensors(&fixture("tiny_zip.pth")).unwrap();
    assert_eq!(pth["s"], RawTensor { shape: vec![], data: vec![7.5] });
}

/// The embeddings and final norm of a Hugging Face DINOv2, every tensor `[2]`: no layers yet.
fn hf_stem() -> TensorMap {
    [
        "embeddings.cls_token",
        "embeddings.position_embeddings",
        "embeddings.patch_embeddings.projection.weight",
        "embeddings.patch_embeddings.projection.bias",
        "layernorm.weight",
        "layernorm.bias",
    ]
    .into_iter()
    .map(|k| (k.to_string(), t(&[2])))
    .collect()
}

#[test]
fn hf_missing_value_projection_is_named() {
    let mut hf = hf_stem();
    for kind in ["query", "key"] {
        hf.insert(format!("encoder.layer.0.attention.attention.{kind}.weight"), t(&[2]));
    }
    let err = canonical_vit_tensors(hf, VitFormat::HuggingFace).unwrap_err();
    one_line_with(&err, &["encoder.layer.0.attention.attention.value.weight"]);
}

#[test]
fn scalar_where_the_vit_import_needs_a_matrix_is_an_error_not_a_panic() {
    // Hugging Face q/k/v fused into qkv: a scalar has no rows to concatenate.
    let mut hf = hf_stem();
    for kind in ["query", "key", "value"] {
        hf.insert(format!("encoder.layer.0.attention.attention.{kind}.weight"), t(&[]));
    }
    let err = canonical_vit_tensors(hf, VitFormat::HuggingFace).unwrap_err();
    one_line_with(&err, &["attention.attention.query.weight", "at least one dimension"]);

    // torch-hub: the MLP width is read from blocks.0.mlp.fc1.weight's first dimension.
    let mut hub = TensorMap::new();
    hub.insert("patch_embed.proj.weight".into(), t(&[8, 3, 14, 14]));
    hub.insert("pos_embed".into(), t(&[1, 5, 8]));
    hub.insert("blocks.0.mlp.fc1.weight".into(), t(&[]));
    let err = infer_vit_config(&hub, None).unwrap_err();
    one_line_with(&err, &["blocks.0.mlp.fc1.weight", "[hidden, dim]"]);

    // A block index far away must not build that many blocks.
    hub.insert("blocks.0.mlp.fc1.weight".into(), t(&[32, 8]));
    hub.insert("blocks.4000000000.norm1.weight".into(), t(&[8]));
    let err = infer_vit_config(&hub, None).unwrap_err();
    one_line_with(&err, &["blocks.1."]);
}

// ---- Case 4: a tensor larger than its file ----------------------------------------------

#[test]
fn a_pytorch_view_larger_than_its_file_is_refused_before_it_is_read() {
    // `bomb`: one f32 of storage viewed as [65536, 1024] (strides 0): 256 MiB from 638 bytes.
    refused_within(
        "reading the refused file",
        || read_tensors(&fixture("expand_zip.pth")),
        &["expand_zip.pth", "`bomb`", "[65536, 1024]", "does not fit"],
        16,
    );
}

#[test]
fn half_precision_files_may_double_when_converted() {
    // f16 → f32 doubles the bytes: allowed (what a real f16 checkpoint needs).
    let tmp = tmpdir("f16");
    let data: Vec<u8> =
        (0..1000u16).flat_map(|i| half::f16::from_f32(i as f32).to_le_bytes()).collect();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F16, vec![10, 100], &data)
        .unwrap();
    let bytes = safetensors::serialize([("h", view)], &None).unwrap();
    let path = tmp.path().join("half.safetensors");
    std::fs::write(&path, bytes).unwrap();
    let map = read_tensors(&path).unwrap();
    assert_eq!(map["h"].data[999], 999.0);
}

// ---- Case 3: a checkpoint is checked against its config before the model is built -------

/// A virt-tiny checkpoint with a data spec, in `dir`.
fn tiny_checkpoint(dir: &Path) -> std::path::PathBuf {
    let d = Device::flex();
    d.seed(3);
    let config = PolicyConfig::Virt(VirtConfig::tiny());
    let policy = config.init(&d).unwrap();
    let io = config.io().clone();
    let cameras = vec!["observation.images.front".into(), "observation.images.left".into()];
    let spec = DataSpec::crop(cameras, 10.0);
    let path = dir.join("virt.safetensors");
    let stats = NormStats::identity(io.action_dim, io.proprio_dim);
    checkpoint::save_with_spec(&path, &policy, &config, &stats, Some(&spec)).unwrap();
    path
}

/// Rewrites one metadata entry of a checkpoint through `edit` (a JSON value).
fn edit_meta(path: &Path, key: &str, edit: impl FnOnce(&mut serde_json::Value)) {
    let tensors = read_tensors(path).unwrap();
    let mut meta = read_safetensors_metadata(path).unwrap();
    let mut value: serde_json::Value = serde_json::from_str(&meta[key]).unwrap();
    edit(&mut value);
    meta.insert(key.to_string(), value.to_string());
    write_safetensors(path, &tensors, meta).unwrap();
}

#[test]
fn a_checkpoint_whose_config_wants_a_bigger_model_fails_fast_naming_the_first_tensor() {
    let tmp = tmpdir("bigger");
    let path = tiny_checkpoint(tmp.path());
    // Valid, but 64 decoder layers with a 16384-wide FFN: ~270 MB of weights the file lacks.
    edit_meta(&path, checkpoint::CONFIG_KEY, |c| {
        c["model"]["d_ffn"] = 16384.into();
        c["model"]["decoder_layers"] = 64.into();
    });
    refused_within(
        "the refused checkpoint",
        || checkpoint::load(&path, &Device::flex()),
        &["virt.safetensors", "decoder.0.linear1.bias", "[16384]", "[64]"],
        32,
    );
}

#[test]
fn a_checkpoint_with_an_invalid_config_is_refused_naming_the_field() {
    let tmp = tmpdir("heads");
    let path = tiny_checkpoint(tmp.path());
    edit_meta(&path, checkpoint::CONFIG_KEY, |c| c["model"]["n_heads"] = 0.into());
    let err = checkpoint::load(&path, &Device::flex()).unwrap_err();
    one_line_with(&err, &["virt.safetensors", "vip.config", "model.n_heads = 0"]);
    let err = checkpoint::load_partial(
        PolicyConfig::Virt(VirtConfig::tiny()).init(&Device::flex()).unwrap(),
        &path,
        &["encoder."],
        &[],
    )
    .unwrap_err();
    one_line_with(&err, &["model.n_heads = 0"]);
}

#[test]
fn checkpoint_stats_and_spec_must_fit_the_config() {
    let tmp = tmpdir("stats");
    let path = tiny_checkpoint(tmp.path());
    edit_meta(&path, checkpoint::STATS_KEY, |s| s["action_std"] = serde_json::json!([1.0, 1.0]));
    let err = checkpoint::load(&path, &Device::flex()).unwrap_err();
    one_line_with(&err, &["virt.safetensors", "vip.norm_stats", "action_std has 2 values", "4"]);

    let path = tiny_checkpoint(tmp.path());
    edit_meta(&path, checkpoint::SPEC_KEY, |s| s["crop_camera"] = 7.into());
    let err = checkpoint::load(&path, &Device::flex()).unwrap_err();
    one_line_with(&err, &["vip.data_spec", "crop_camera = 7", "0..2"]);

    let path = tiny_checkpoint(tmp.path());
    edit_meta(&path, checkpoint::SPEC_KEY, |s| s["fps"] = (-1.0).into());
    let err = checkpoint::load(&path, &Device::flex()).unwrap_err();
    one_line_with(&err, &["vip.data_spec", "fps = -1"]);
    // And the untouched checkpoint still loads.
    let ok = tiny_checkpoint(tmp.path());
    checkpoint::load(&ok, &Device::flex()).unwrap();
}

// ---- Case 5: every policy config is validated -------------------------------------------

fn refused(config: PolicyConfig, needles: &[&str]) {
    let err = config.validate().unwrap_err();
    one_line_with(&err, needles);
    let err = config.init(&Device::flex()).unwrap_err();
    one_line_with(&err, needles);
}

#[test]
fn every_policy_config_is_validated_naming_the_field() {
    use PolicyConfig as P;
    refused(P::Virt(VirtConfig::tiny().with_n_heads(0)), &["model.n_heads = 0"]);
    refused(P::Virt(VirtConfig::tiny().with_n_heads(5)), &["model.n_heads = 5", "divide"]);
    refused(P::Virt(VirtConfig::tiny().with_decoder_layers(0)), &["model.decoder_layers = 0"]);
    refused(P::Virt(VirtConfig::tiny().with_dropout(f64::NAN)), &["model.dropout = NaN"]);
    refused(P::Virt(VirtConfig::tiny().with_dropout(1.0)), &["model.dropout = 1", "[0, 1)"]);
    let mut virt = VirtConfig::tiny();
    virt.encoder.num_heads = 0;
    refused(P::Virt(virt), &["model.encoder.num_heads = 0"]);
    let mut virt = VirtConfig::tiny();
    virt.encoder.mlp_ratio = f64::INFINITY;
    refused(P::Virt(virt), &["model.encoder.mlp_ratio = inf"]);
    let mut virt = VirtConfig::tiny();
    virt.io.cameras = 0;
    refused(P::Virt(virt), &["model.io.cameras = 0", "1..=16"]);

    refused(P::Act(ActConfig::tiny().with_n_heads(0)), &["model.n_heads = 0"]);
    refused(P::Act(ActConfig::tiny().with_decoder_layers(0)), &["model.decoder_layers = 0"]);
    refused(P::Act(ActConfig::tiny().with_kl_weight(f64::NAN)), &["model.kl_weight = NaN"]);
    refused(P::Act(ActConfig::tiny().with_latent_dim(0)), &["model.latent_dim = 0"]);
    let mut act = ActConfig::tiny();
    act.io.chunk = 0;
    refused(P::Act(act), &["model.io.chunk = 0"]);

    refused(P::Convmlp(ConvMlpConfig::tiny().with_hidden(0)), &["model.hidden = 0"]);
    let mut conv = ConvMlpConfig::tiny();
    conv.backbone.widths[2] = 0;
    refused(P::Convmlp(conv), &["model.backbone.widths[2] = 0"]);

    refused(P::Diffusion(DiffusionConfig::tiny().with_down_dims(vec![])), &["model.down_dims"]);
    refused(
        P::Diffusion(DiffusionConfig::tiny().with_down_dims(vec![64, 100])),
        &["model.down_dims[1] = 100", "multiple of 8"],
    );
    refused(
        P::Diffusion(DiffusionConfig::tiny().with_step_embed_dim(15)),
        &["model.step_embed_dim = 15", "even"],
    );
    let mut diff = DiffusionConfig::tiny();
    diff.backbone.widths[3] = 50; // GroupNorm: 50 / 16 = 3 groups, which do not divide 50
    refused(P::Diffusion(diff), &["model.backbone.widths[3] = 50", "GroupNorm"]);
    refused(
        P::Diffusion(DiffusionConfig::tiny().with_inference_steps(0)),
        &["model.inference_steps = 0"],
    );
    refused(
        P::Diffusion(DiffusionConfig::tiny().with_ema_max_decay(f64::NAN)),
        &["model.ema_max_decay = NaN"],
    );

    // What ships is valid.
    for name in PRESETS {
        vip_nn::policies::preset(name).unwrap().validate().unwrap();
    }
}

#[test]
fn a_model_too_large_to_allocate_is_refused_before_allocation() {
    // Every field within its bounds, but 2 layers of 65536x65536: 17 G parameters.
    let config = PolicyConfig::Virt(
        VirtConfig::tiny().with_d_model(65536).with_n_heads(1).with_d_ffn(65536),
    );
    config.validate().unwrap();
    refused_within(
        "the refused model",
        || config.init(&Device::flex()),
        &["parameters", "at most 2147483648"],
        64,
    );
}

#[test]
fn preset_files_are_validated_when_read() {
    let tmp = tmpdir("toml");
    let text = PolicyConfig::Virt(VirtConfig::tiny().with_n_heads(0)).to_toml();
    let path = tmp.path().join("zero-heads.toml");
    std::fs::write(&path, text).unwrap();
    let err = PolicyConfig::from_file(&path).unwrap_err();
    one_line_with(&err, &["zero-heads.toml", "model.n_heads = 0"]);
    // A TOML syntax error stays on one line too.
    std::fs::write(&path, "kind = \"virt\"\n[model\n").unwrap();
    let err = PolicyConfig::from_file(&path).unwrap_err();
    one_line_with(&err, &["zero-heads.toml", "line 2"]);
}

#[test]
fn lazy_shapes_match_the_built_modules() {
    // What a checkpoint is checked against (read without allocating) is what the module holds.
    use burn::store::{BurnToPyTorchAdapter, ModuleSnapshot};
    for name in ["virt-tiny", "act-tiny", "diffusion-tiny", "convmlp-tiny"] {
        let config = vip_nn::policies::preset(name).unwrap();
        let policy = config.init(&Device::flex()).unwrap();
        let lazy =
            vip_nn::import::module_tensor_shapes(&config.init_unloaded(&Device::flex()).unwrap());
        let built: std::collections::BTreeMap<String, Vec<usize>> = policy
            .collect(None, Some(Box::new(BurnToPyTorchAdapter)), true)
            .into_iter()
            .map(|t| (t.name.clone(), t.shape.to_vec()))
            .collect();
        assert_eq!(lazy, built, "{name}");
    }
}
