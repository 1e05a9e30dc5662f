//! The TOML presets under `configs/` parse and equal the presets built in code.
//! `VIP_WRITE_PRESETS=1 cargo test -p vip-nn --test presets` rewrites them from code.

use std::path::PathBuf;

use vip_nn::policies::{preset, PolicyConfig, PRESETS};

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
