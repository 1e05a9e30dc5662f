//! How good a world model's futures are: PSNR and SSIM against the true frame t+K on
//! held-out episodes, beside the same numbers for "the future equals the present" (frame t
//! itself), and a contact sheet (input, truth, prediction) like the paper's Fig. 4.
//!
//! Episodes are the independent units: each episode's PSNR comes from its mean squared error
//! over its pairs, its SSIM is the mean over its pairs, and the 95 % interval of the gain over
//! the copy baseline is a bootstrap over episodes (2,000 resamples, fixed seed). Pairs whose
//! future is the frame itself (the episode's last frame) are left out.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use vip_data::media::RgbImage;
use vip_nn::preprocess::ImageRef;
use vip_nn::worldmodel::WorldModelRunner;

use super::FutureFrames;
use crate::error::{Result, TrainError};

/// Pairs per forward pass.
const BATCH: usize = 64;

/// The world model against the copy baseline on some episodes.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct QualityReport {
    /// Camera feature.
    pub camera: String,
    /// Steps ahead (K).
    pub horizon: usize,
    /// Episode indices judged.
    pub episodes: Vec<i64>,
    /// (frame t, frame t+K) pairs judged.
    pub pairs: usize,
    /// Mean over episodes of the prediction's PSNR (dB) against the true future.
    pub psnr: f64,
    /// The same for the present frame as the prediction.
    pub copy_psnr: f64,
    /// 95 % bootstrap interval of `psnr - copy_psnr`.
    pub psnr_gain_ci95: (f64, f64),
    /// Mean over episodes of the prediction's SSIM against the true future.
    pub ssim: f64,
    /// The same for the present frame.
    pub copy_ssim: f64,
    /// 95 % bootstrap interval of `ssim - copy_ssim`.
    pub ssim_gain_ci95: (f64, f64),
}

/// Judges `model` on the episodes at positions `episodes` of `data` (every `stride`-th pair),
/// and writes a contact sheet of `sheet_rows` pairs to `sheet` when given.
pub fn evaluate(
    model: &WorldModelRunner,
    data: &FutureFrames,
    episodes: &[usize],
    stride: usize,
    sheet: Option<(&Path, usize)>,
) -> Result<QualityReport> {
    let info = &model.info;
    if data.camera() != info.camera {
        return Err(TrainError::Usage(format!(
            "the world model predicts `{}`, this dataset's frames are `{}`",
            info.camera,
            data.camera()
        )));
    }
    if data.state_dim != info.config.state_dim {
        return Err(TrainError::Usage(format!(
            "the world model takes a {}-value state, the dataset has {}",
            info.config.state_dim, data.state_dim
        )));
    }
    let (w, h) = (data.frames.width, data.frames.height);
    if (w, h) != (info.config.width, info.config.height) {
        return Err(TrainError::Usage(format!(
            "frames of {w}x{h} for a world model of {}x{}: open the dataset at the model's size",
            info.config.width, info.config.height
        )));
    }
    let mut per_episode = Vec::new();
    let lists: Vec<Vec<(usize, usize)>> = episodes
        .iter()
        .map(|&e| {
            let all = data.pairs(&[e], info.horizon).into_iter().filter(|(r, f)| r != f);
            all.step_by(stride.max(1)).collect()
        })
        .collect();
    // The contact sheet's pairs, evenly spaced over all judged pairs (only those are kept).
    let total: usize = lists.iter().map(Vec::len).sum();
    let rows = sheet.map_or(0, |(_, rows)| rows.clamp(1, total.max(1)));
    let chosen: std::collections::BTreeSet<usize> = (0..rows).map(|k| k * total / rows).collect();
    let mut shown: Vec<(usize, usize, Vec<u8>)> = Vec::new();
    let mut pairs = 0;
    for list in lists.iter().filter(|l| !l.is_empty()) {
        let (mut mse, mut copy_mse, mut ssim_sum, mut copy_ssim_sum) = (0.0, 0.0, 0.0, 0.0);
        for chunk in list.chunks(BATCH) {
            let frames: Vec<ImageRef> = chunk.iter().map(|&(r, _)| data.frame(r)).collect();
            let states: Vec<&[f32]> = chunk.iter().map(|&(r, _)| data.state(r)).collect();
            let predicted = model.predict(&frames, &states)?;
            for (&(r, f), pred) in chunk.iter().zip(predicted) {
                let (now, truth) = (data.frame(r).rgb, data.frame(f).rgb);
                mse += mean_squared_error(&pred, truth);
                copy_mse += mean_squared_error(now, truth);
                ssim_sum += ssim(&pred, truth, w, h);
                copy_ssim_sum += ssim(now, truth, w, h);
                if chosen.contains(&pairs) {
                    shown.push((r, f, pred));
                }
                pairs += 1;
            }
        }
        let n = list.len() as f64;
        per_episode.push([psnr(mse / n), psnr(copy_mse / n), ssim_sum / n, copy_ssim_sum / n]);
    }
    if per_episode.is_empty() {
        return Err(TrainError::Usage(
            "no (frame, future) pairs to judge: the episodes are empty or shorter than two frames"
                .into(),
        ));
    }
    if let Some((path, _)) = sheet {
        contact_sheet(data, &shown, path)?;
    }
    let mean = |k: usize| per_episode.iter().map(|v| v[k]).sum::<f64>() / per_episode.len() as f64;
    Ok(QualityReport {
        camera: info.camera.clone(),
        horizon: info.horizon,
        episodes: episodes.iter().map(|&e| data.ds.episodes[e].episode_index).collect(),
        pairs,
        psnr: mean(0),
        copy_psnr: mean(1),
        psnr_gain_ci95: bootstrap_gain(&per_episode, 0, 1),
        ssim: mean(2),
        copy_ssim: mean(3),
        ssim_gain_ci95: bootstrap_gain(&per_episode, 2, 3),
    })
}

/// Mean squared error of two equally long byte images (0..255 scale).
pub fn mean_squared_error(a: &[u8], b: &[u8]) -> f64 {
    let sum: f64 = a.iter().zip(b).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum();
    sum / a.len().max(1) as f64
}

/// PSNR (dB) of a mean squared error on the 0..255 scale (a zero error gives 100 dB).
pub fn psnr(mse: f64) -> f64 {
    if mse <= 1e-10 {
        100.0
    } else {
        10.0 * (255.0f64 * 255.0 / mse).log10()
    }
}

/// SSIM of two `w` x `h` RGB images as scikit-image's `structural_similarity(a, b,
/// data_range=255, channel_axis=2)` defines it: 7x7 uniform windows over the positions where
/// the window fits, sample covariances, `C1 = (0.01 * 255)^2`, `C2 = (0.03 * 255)^2`, the mean
/// over windows and channels.
pub fn ssim(a: &[u8], b: &[u8], w: usize, h: usize) -> f64 {
    const WIN: usize = 7;
    if w < WIN || h < WIN {
        return if a == b { 1.0 } else { 0.0 };
    }
    let (c1, c2) = ((0.01f64 * 255.0).powi(2), (0.03f64 * 255.0).powi(2));
    let n = (WIN * WIN) as f64;
    let cov_norm = n / (n - 1.0);
    let mut total = 0.0;
    let mut count = 0usize;
    for c in 0..3 {
        let px = |img: &[u8], x: usize, y: usize| img[(y * w + x) * 3 + c] as f64;
        for y0 in 0..=h - WIN {
            for x0 in 0..=w - WIN {
                let (mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for y in y0..y0 + WIN {
                    for x in x0..x0 + WIN {
                        let (p, q) = (px(a, x, y), px(b, x, y));
                        sa += p;
                        sb += q;
                        saa += p * p;
                        sbb += q * q;
                        sab += p * q;
                    }
                }
                let (ma, mb) = (sa / n, sb / n);
                let va = cov_norm * (saa / n - ma * ma);
                let vb = cov_norm * (sbb / n - mb * mb);
                let vab = cov_norm * (sab / n - ma * mb);
                total += ((2.0 * ma * mb + c1) * (2.0 * vab + c2))
                    / ((ma * ma + mb * mb + c1) * (va + vb + c2));
                count += 1;
            }
        }
    }
    total / count as f64
}

/// 95 % percentile-bootstrap interval of the mean over episodes of `v[a] - v[b]`.
fn bootstrap_gain(per_episode: &[[f64; 4]], a: usize, b: usize) -> (f64, f64) {
    let diffs: Vec<f64> = per_episode.iter().map(|v| v[a] - v[b]).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(0xB007_57AA);
    let mut means: Vec<f64> = (0..2000)
        .map(|_| {
            (0..diffs.len()).map(|_| diffs[rng.gen_range(0..diffs.len())]).sum::<f64>()
                / diffs.len() as f64
        })
        .collect();
    means.sort_by(f64::total_cmp);
    (
        vip_core::stats::quantile_sorted(&means, 0.025).unwrap_or(f64::NAN),
        vip_core::stats::quantile_sorted(&means, 0.975).unwrap_or(f64::NAN),
    )
}

/// A row per shown pair: input | truth | prediction, 3x enlarged.
fn contact_sheet(
    data: &FutureFrames,
    shown: &[(usize, usize, Vec<u8>)],
    path: &Path,
) -> Result<()> {
    let (w, h) = (data.frames.width, data.frames.height);
    let mut tiles: Vec<&[u8]> = Vec::with_capacity(3 * shown.len());
    for (r, f, pred) in shown {
        tiles.extend([data.frame(*r).rgb, data.frame(*f).rgb, pred.as_slice()]);
    }
    let sheet = RgbImage::tile(&tiles, w, h, 3).upscale(3);
    sheet.save_png(path).map_err(|e| TrainError::Usage(format!("{}: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: usize, h: usize, f: impl Fn(usize, usize, usize) -> u8) -> Vec<u8> {
        (0..h)
            .flat_map(|y| (0..w).flat_map(move |x| (0..3).map(move |c| (x, y, c))))
            .map(|(x, y, c)| f(x, y, c))
            .collect()
    }

    #[test]
    fn ssim_is_one_for_equal_images_and_falls_with_noise() {
        let a = image(16, 12, |x, y, c| ((x * 13 + y * 7 + c * 40) % 256) as u8);
        assert!((ssim(&a, &a, 16, 12) - 1.0).abs() < 1e-12);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let noisy = |sigma: i32, rng: &mut ChaCha8Rng| -> Vec<u8> {
            a.iter()
                .map(|&v| (v as i32 + rng.gen_range(-sigma..=sigma)).clamp(0, 255) as u8)
                .collect()
        };
        let (b, c) = (noisy(10, &mut rng), noisy(60, &mut rng));
        let (sb, sc) = (ssim(&a, &b, 16, 12), ssim(&a, &c, 16, 12));
        assert!(sb < 1.0 && sc < sb, "{sb} {sc}");
        assert!((ssim(&a, &b, 16, 12) - ssim(&b, &a, 16, 12)).abs() < 1e-12, "symmetric");
    }

    #[test]
    fn psnr_of_a_known_error() {
        let a = vec![100u8; 30];
        let b = vec![110u8; 30];
        let mse = mean_squared_error(&a, &b);
        assert_eq!(mse, 100.0);
        assert!((psnr(mse) - 10.0 * (65025.0f64 / 100.0).log10()).abs() < 1e-12);
        assert_eq!(psnr(0.0), 100.0);
    }

    #[test]
    fn a_constant_gain_has_a_point_interval() {
        let v = vec![[20.0, 18.0, 0.9, 0.8]; 5];
        let (lo, hi) = bootstrap_gain(&v, 0, 1);
        assert!((lo - 2.0).abs() < 1e-12 && (hi - 2.0).abs() < 1e-12);
    }
}
