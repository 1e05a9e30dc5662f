//! The world model's image metrics against scikit-image (`fixtures/gen_ssim.py`): SSIM as
//! `structural_similarity(a, b, data_range=255, channel_axis=2)`, PSNR as
//! `peak_signal_noise_ratio`.

use vip_train::worldmodel::quality::{mean_squared_error, psnr, ssim};

#[test]
fn ssim_and_psnr_match_scikit_image() {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ssim.json"),
    )
    .unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let cases = v["cases"].as_array().unwrap();
    assert!(cases.len() >= 12);
    for c in cases {
        let bytes = |k: &str| -> Vec<u8> {
            c[k].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u8).collect()
        };
        let (a, b) = (bytes("a"), bytes("b"));
        let (w, h) =
            (c["width"].as_u64().unwrap() as usize, c["height"].as_u64().unwrap() as usize);
        let (want_ssim, want_psnr) = (c["ssim"].as_f64().unwrap(), c["psnr"].as_f64().unwrap());
        let got = ssim(&a, &b, w, h);
        assert!((got - want_ssim).abs() < 1e-9, "{}: ssim {got} vs {want_ssim}", c["name"]);
        let got = psnr(mean_squared_error(&a, &b));
        assert!((got - want_psnr).abs() < 1e-9, "{}: psnr {got} vs {want_psnr}", c["name"]);
    }
}
