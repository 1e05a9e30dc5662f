//! all-MiniLM-L6-v2 in burn against sentence-transformers (fixtures/gen_minilm.py): the same
//! token ids, and embeddings within 1e-4 relative, for the simulator's task strings and edge
//! cases (case, accents, an unknown word, the empty string, a sentence truncated at 256 tokens).
//! Needs the model folder `make setup` fetches (third_party/text/all-minilm-l6-v2).

use std::path::PathBuf;

use burn::prelude::*;
use vip_nn::text::{stage_text, SentenceEncoder, DEFAULT_DIR, MINILM_SHA256};

fn model_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..").join(DEFAULT_DIR)
}

#[test]
fn minilm_matches_sentence_transformers() {
    let dir = model_dir();
    let enc = SentenceEncoder::open(&dir, &Device::flex())
        .unwrap_or_else(|e| panic!("{e} (run `make setup` first)"));
    assert_eq!(enc.sha256(), MINILM_SHA256);
    assert_eq!(enc.dim(), 384);
    let fixture: serde_json::Value =
        serde_json::from_str(include_str!("fixtures/minilm_embeddings.json")).unwrap();
    let cases = fixture["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 11);
    let texts: Vec<&str> = cases.iter().map(|c| c["text"].as_str().unwrap()).collect();
    // One batch for all: padding to the longest (256 tokens) must not change the short ones.
    let ours = enc.embed(&texts).unwrap();
    let mut worst = 0.0f32;
    for (case, emb) in cases.iter().zip(&ours) {
        let text = case["text"].as_str().unwrap();
        let ids: Vec<u32> =
            case["ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
        assert_eq!(enc.ids(text).unwrap(), ids, "token ids of {text:?}");
        let want: Vec<f32> = case["embedding"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        let err = emb.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        let scale = want.iter().map(|v| v.abs()).fold(0.0f32, f32::max);
        assert!(err / scale < 1e-4, "{text:?}: relative error {}", err / scale);
        worst = worst.max(err / scale);
    }
    eprintln!("all-MiniLM-L6-v2 vs sentence-transformers: largest relative error {worst:.2e}");
    // Alone (no padding) the same as in the batch; and from the cache the same again.
    let fresh = SentenceEncoder::open(&dir, &Device::flex()).unwrap();
    let alone = fresh.embed(&[texts[2]]).unwrap();
    let err = alone[0].iter().zip(&ours[2]).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(err < 1e-5, "padding changed an embedding by {err}");
    assert_eq!(enc.embed(&[texts[0]]).unwrap()[0], ours[0]);
}

#[test]
fn a_missing_model_folder_is_one_line_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let err = SentenceEncoder::open(dir.path(), &Device::flex()).unwrap_err().to_string();
    assert!(err.contains("no model.safetensors") && err.contains("make setup"), "{err}");
    assert!(!err.contains('\n'), "{err}");
}

#[test]
fn stage_texts_split_a_task_at_then() {
    let task = "put the red box in the container, then stack the blue box on it";
    assert_eq!(stage_text(task, 0), "put the red box in the container");
    assert_eq!(stage_text(task, 1), "stack the blue box on it");
    assert_eq!(stage_text(task, 2), "stack the blue box on it");
    assert_eq!(
        stage_text("put the red box in the container", 1),
        "put the red box in the container"
    );
    assert_eq!(stage_text("", 0), "");
}
