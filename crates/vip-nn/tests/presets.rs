//! The TOML presets under `configs/` parse and equal the presets built in code.
//! `VIP_WRITE_PRESETS=1 cargo test -p vip-nn --test presets` rewrites them from code.
//! What the registry says about each policy (paper-size preset, pre-trained parts) holds.

use std::path::PathBuf;

use burn::prelude::*;
use vip_nn::policies::{paper_preset, preset, PolicyConfig, VirtConfig, PAPER_PRESETS, PRESETS};
use vip_nn::resnet::{NormKind, ResNetConfig};

fn configs_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs")
}

#[test]
fn presets_match_code() {
    for name in PRESETS {
        let path = configs_dir().join(format!("{name}.toml"));
        let code = preset(name).unwrap();
        if std::env::var("VIP_WRITE_PRESETS").is_ok() {
            let header = format!("# Policy preset `{name}` (vip-nn). Generated from code by\n# VIP_WRITE_PRESETS=1 cargo test -p vip-nn --test presets; edit both together.\n");
            std::fs::write(&path, header + &code.to_toml()).unwrap();
        }
        let file = PolicyConfig::from_file(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(file, code, "{name}: configs/{name}.toml differs from the code preset");
        file.validate().unwrap();
    }
}

#[test]
fn unknown_field_values_are_errors() {
    let err =
        PolicyConfig::from_toml("kind = \"virt\"\n[model]\ncameras = 2\n").unwrap_err().to_string();
    assert!(err.contains("missing field"), "{err}");
}

/// Fine-tuning takes the encoder and decoder: every prefix names some parameters of the
/// policy, and some (heads, queries, embeddings) start fresh.
#[test]
fn init_prefixes_name_the_pretrained_parts_of_every_kind() {
    let want: [(&str, &[&str]); 4] = [
        ("virt-tiny", &["encoder.", "input_proj.", "decoder."]),
        ("act-tiny", &["backbone.", "input_proj.", "encoder.", "decoder."]),
        ("diffusion-tiny", &["net.backbone.", "net.unet.", "ema.backbone.", "ema.unet."]),
        ("convmlp-tiny", &["backbone."]),
    ];
    // A VIRT with a ResNet18 in the ViT's place hands on the ResNet.
    let resnet = PolicyConfig::Virt(
        VirtConfig::tiny().with_resnet(Some(ResNetConfig::tiny(NormKind::Batch))),
    );
    let configs =
        want.iter().map(|&(name, prefixes)| (name, preset(name).unwrap(), prefixes)).chain([(
            "virt-tiny with a ResNet18",
            resnet,
            &["resnet.", "input_proj.", "decoder."][..],
        )]);
    for (name, config, prefixes) in configs {
        let got = config.pretrained_prefixes();
        assert_eq!(got, prefixes, "{name}");
        let names: Vec<String> =
            vip_nn::import::module_tensors(&config.init(&Device::flex()).unwrap())
                .unwrap()
                .into_keys()
                .collect();
        for p in got {
            assert!(names.iter().any(|n| n.starts_with(p)), "{name}: {p}");
        }
        let fresh = names.iter().filter(|n| !got.iter().any(|p| n.starts_with(p)));
        assert!(fresh.count() > 0, "{name}: nothing starts fresh");
    }
}

#[test]
fn every_kind_has_one_paper_preset_of_that_kind() {
    for (kind, name) in PAPER_PRESETS {
        assert_eq!(preset(name).map(|c| c.kind()), Some(*kind), "{name}");
        assert_eq!(paper_preset(kind), Some(*name));
    }
    for name in PRESETS {
        let kind = preset(name).unwrap().kind();
        assert!(paper_preset(kind).is_some(), "{name}: kind {kind} has no paper preset");
    }
    assert_eq!(paper_preset("virt"), Some("virt-s14"));
    assert_eq!(paper_preset("nope"), None);
}
