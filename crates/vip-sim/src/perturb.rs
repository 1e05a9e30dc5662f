//! Image perturbations for robustness evaluation (paper §5): brightness ×0.6 (−40 %),
//! additive Gaussian noise, and a 3x3 box blur. All work in place on interleaved RGB bytes.

use std::fmt;
use std::str::FromStr;

use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// One evaluation perturbation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Perturbation {
    /// No change.
    None,
    /// Multiply every channel by `factor` (0.6 in the paper: brightness −40 %).
    Brightness {
        /// Scale factor.
        factor: f32,
    },
    /// Add zero-mean Gaussian noise with standard deviation `sigma` (in 0..255 units).
    Noise {
        /// Standard deviation in intensity levels.
        sigma: f32,
    },
    /// 3x3 box blur (edges use the clamped neighbourhood).
    Blur,
}

impl Perturbation {
    /// The paper's brightness setting.
    pub const BRIGHTNESS: Perturbation = Perturbation::Brightness { factor: 0.6 };
    /// Default noise level.
    pub const NOISE: Perturbation = Perturbation::Noise { sigma: 10.0 };

    /// Applies the perturbation to an RGB image of `width` x `height`.
    pub fn apply(&self, rgb: &mut [u8], width: usize, height: usize, rng: &mut impl Rng) {
        match *self {
            Perturbation::None => {}
            Perturbation::Brightness { factor } => {
                for v in rgb.iter_mut() {
                    *v = (*v as f32 * factor).round().clamp(0.0, 255.0) as u8;
                }
            }
            Perturbation::Noise { sigma } => {
                let normal = Normal::new(0.0f32, sigma.max(0.0)).expect("finite sigma");
                for v in rgb.iter_mut() {
                    *v = (*v as f32 + normal.sample(rng)).round().clamp(0.0, 255.0) as u8;
                }
            }
            Perturbation::Blur => box_blur3(rgb, width, height),
        }
    }
}

impl fmt::Display for Perturbation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Perturbation::None => f.write_str("none"),
            Perturbation::Brightness { factor } => write!(f, "brightness:{factor}"),
            Perturbation::Noise { sigma } => write!(f, "noise:{sigma}"),
            Perturbation::Blur => f.write_str("blur"),
        }
    }
}

impl FromStr for Perturbation {
    type Err = String;
    /// `none`, `brightness[:factor]`, `noise[:sigma]` or `blur`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (name, arg) = match s.split_once(':') {
            Some((n, a)) => (n, Some(a)),
            None => (s, None),
        };
        let num = |a: &str| a.parse::<f32>().ok().filter(|v| v.is_finite() && *v >= 0.0);
        let bad_arg =
            || format!("bad value in perturbation '{s}': expected a non-negative number after ':'");
        match (name, arg) {
            ("none", None) => Ok(Perturbation::None),
            ("blur", None) => Ok(Perturbation::Blur),
            ("brightness", None) => Ok(Perturbation::BRIGHTNESS),
            ("brightness", Some(a)) => {
                Ok(Perturbation::Brightness { factor: num(a).ok_or_else(bad_arg)? })
            }
            ("noise", None) => Ok(Perturbation::NOISE),
            ("noise", Some(a)) => Ok(Perturbation::Noise { sigma: num(a).ok_or_else(bad_arg)? }),
            _ => Err(format!(
                "unknown perturbation '{s}': expected none, brightness[:F], noise[:SIGMA] or blur"
            )),
        }
    }
}

/// 3x3 mean filter on interleaved RGB, clamping at the borders.
pub fn box_blur3(rgb: &mut [u8], width: usize, height: usize) {
    let src = rgb.to_vec();
    for y in 0..height {
        for x in 0..width {
            for c in 0..3 {
                let mut sum = 0u32;
                let mut n = 0u32;
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        if xx >= 0 && yy >= 0 && (xx as usize) < width && (yy as usize) < height {
                            sum += src[(yy as usize * width + xx as usize) * 3 + c] as u32;
                            n += 1;
                        }
                    }
                }
                rgb[(y * width + x) * 3 + c] = ((sum + n / 2) / n) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn brightness_scales() {
        let mut img = vec![100u8, 200, 255];
        Perturbation::BRIGHTNESS.apply(
            &mut img,
            1,
            1,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(0),
        );
        assert_eq!(img, vec![60, 120, 153]);
    }

    #[test]
    fn blur_averages_and_keeps_flat_images() {
        let mut flat = vec![77u8; 5 * 4 * 3];
        box_blur3(&mut flat, 5, 4);
        assert!(flat.iter().all(|&v| v == 77));
        // a single bright pixel in the middle of 3x3 spreads to 255/9 everywhere around it
        let mut img = vec![0u8; 3 * 3 * 3];
        let centre = (3 + 1) * 3; // pixel (1, 1) of a 3-wide image
        img[centre] = 255;
        box_blur3(&mut img, 3, 3);
        assert_eq!(img[centre], 28);
        assert_eq!(img[0], 64, "corner averages 4 pixels");
    }

    #[test]
    fn noise_has_the_requested_spread() {
        let mut img = vec![128u8; 100_000];
        Perturbation::Noise { sigma: 10.0 }.apply(
            &mut img,
            100_000 / 3,
            1,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
        );
        let mean = img.iter().map(|&v| v as f64).sum::<f64>() / img.len() as f64;
        let var = img.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / img.len() as f64;
        assert!((mean - 128.0).abs() < 0.3, "mean {mean}");
        assert!((var.sqrt() - 10.0).abs() < 0.3, "std {}", var.sqrt());
    }

    #[test]
    fn parse_perturbations() {
        assert_eq!("blur".parse::<Perturbation>().unwrap(), Perturbation::Blur);
        assert_eq!("noise:5".parse::<Perturbation>().unwrap(), Perturbation::Noise { sigma: 5.0 });
        assert!("fog".parse::<Perturbation>().is_err());
        assert!("noise:-1".parse::<Perturbation>().is_err());
    }
}
