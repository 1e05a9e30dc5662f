//! Feature statistics in LeRobot's `meta/stats.json` form: per dimension min, max, mean,
//! std, count and the quantiles q01, q10, q50, q90, q99. Cameras get per-channel statistics
//! of pixel values scaled to 0..1, shaped `[3, 1, 1]` as LeRobot writes them.

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::{json, Map, Value};
use vip_core::stats::quantile_sorted;

use crate::error::{DataError, Result};
use crate::info::Features;

/// The quantiles LeRobot stores, with their key names.
pub const QUANTILES: [(&str, f64); 5] =
    [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)];

/// Statistics of one feature, one entry per dimension (per channel for cameras).
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureStats {
    /// Minimum.
    pub min: Vec<f64>,
    /// Maximum.
    pub max: Vec<f64>,
    /// Mean.
    pub mean: Vec<f64>,
    /// Standard deviation (population).
    pub std: Vec<f64>,
    /// Number of frames.
    pub count: u64,
    /// Quantiles in [`QUANTILES`] order.
    pub quantiles: Vec<Vec<f64>>,
}

/// Accumulates a vector feature frame by frame; exact quantiles at the end.
#[derive(Debug, Clone, Default)]
pub struct VectorStats {
    dim: usize,
    values: Vec<Vec<f32>>,
}

impl VectorStats {
    /// For a feature of `dim` values per frame.
    pub fn new(dim: usize) -> Self {
        Self { dim, values: vec![Vec::new(); dim] }
    }

    /// Adds frames laid out `[frames, dim]`.
    pub fn extend(&mut self, flat: &[f32]) {
        for row in flat.chunks_exact(self.dim) {
            for (d, v) in row.iter().enumerate() {
                self.values[d].push(*v);
            }
        }
    }

    /// The statistics so far.
    pub fn finish(&self) -> FeatureStats {
        let mut s = FeatureStats::empty(0);
        for col in &self.values {
            let mut sorted: Vec<f64> =
                col.iter().map(|&v| v as f64).filter(|v| v.is_finite()).collect();
            sorted.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
            let n = sorted.len().max(1) as f64;
            let mean = sorted.iter().sum::<f64>() / n;
            let var = sorted.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
            let (min, max) = (sorted.first(), sorted.last());
            s.push_dim(
                [min.copied().unwrap_or(0.0), max.copied().unwrap_or(0.0), mean, var.sqrt()],
                QUANTILES.iter().map(|(_, q)| quantile_sorted(&sorted, *q).unwrap_or(0.0)),
            );
            s.count = col.len() as u64;
        }
        s
    }
}

/// Per-channel histogram of RGB pixels (exact statistics of 8-bit data).
#[derive(Debug, Clone)]
pub struct ImageStats {
    hist: [[u64; 256]; 3],
    frames: u64,
}

impl Default for ImageStats {
    fn default() -> Self {
        Self { hist: [[0; 256]; 3], frames: 0 }
    }
}

impl ImageStats {
    /// Adds one interleaved RGB frame, using every `stride`-th pixel.
    pub fn add_frame(&mut self, rgb: &[u8], stride: usize) {
        for px in rgb.chunks_exact(3).step_by(stride.max(1)) {
            for (hist, &v) in self.hist.iter_mut().zip(px) {
                hist[v as usize] += 1;
            }
        }
        self.frames += 1;
    }

    /// The statistics, on pixel values scaled to 0..1.
    pub fn finish(&self) -> FeatureStats {
        let mut s = FeatureStats::empty(self.frames);
        for h in &self.hist {
            let n: u64 = h.iter().sum();
            let nf = n.max(1) as f64;
            let mean = h.iter().enumerate().map(|(v, c)| v as f64 * *c as f64).sum::<f64>() / nf;
            let var = h
                .iter()
                .enumerate()
                .map(|(v, c)| (v as f64 - mean).powi(2) * *c as f64)
                .sum::<f64>()
                / nf;
            let first = h.iter().position(|&c| c > 0).unwrap_or(0);
            let last = h.iter().rposition(|&c| c > 0).unwrap_or(0);
            let quantile = |q: f64| {
                let target = (q * (n.saturating_sub(1)) as f64).round() as u64;
                let mut acc = 0u64;
                let mut value = last;
                for (v, c) in h.iter().enumerate() {
                    acc += c;
                    if acc > target {
                        value = v;
                        break;
                    }
                }
                value as f64 / 255.0
            };
            s.push_dim(
                [first as f64 / 255.0, last as f64 / 255.0, mean / 255.0, var.sqrt() / 255.0],
                QUANTILES.iter().map(|(_, q)| quantile(*q)),
            );
        }
        s
    }
}

impl FeatureStats {
    /// No dimensions yet, of `count` frames.
    fn empty(count: u64) -> Self {
        let quantiles = vec![vec![]; QUANTILES.len()];
        Self { min: vec![], max: vec![], mean: vec![], std: vec![], count, quantiles }
    }

    /// Adds a dimension: its `[min, max, mean, std]` and its quantiles in [`QUANTILES`] order.
    fn push_dim(&mut self, [min, max, mean, std]: [f64; 4], quantiles: impl Iterator<Item = f64>) {
        self.min.push(min);
        self.max.push(max);
        self.mean.push(mean);
        self.std.push(std);
        for (column, q) in self.quantiles.iter_mut().zip(quantiles) {
            column.push(q);
        }
    }

    /// JSON in LeRobot's layout; cameras (`image = true`) nest each value as `[[v]]`.
    pub fn to_json(&self, image: bool) -> Value {
        let wrap = |v: &[f64]| -> Value {
            if image {
                Value::from(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>())
            } else {
                Value::from(v.to_vec())
            }
        };
        let mut m = Map::new();
        m.insert("min".into(), wrap(&self.min));
        m.insert("max".into(), wrap(&self.max));
        m.insert("mean".into(), wrap(&self.mean));
        m.insert("std".into(), wrap(&self.std));
        m.insert("count".into(), json!([self.count]));
        for (qi, (name, _)) in QUANTILES.iter().enumerate() {
            m.insert((*name).into(), wrap(&self.quantiles[qi]));
        }
        Value::Object(m)
    }

    /// Parses LeRobot's JSON (flattening `[3, 1, 1]` camera entries). `min`, `max`, `mean`
    /// and `std` are required, `count` and the quantiles optional; every value must be a
    /// number (nested lists allowed). Lengths and ranges are [`FeatureStats::validate`]'s.
    pub fn from_json(v: &Value) -> std::result::Result<Self, String> {
        fn flat(v: &Value, out: &mut Vec<f64>) -> bool {
            match v {
                Value::Array(a) => a.iter().all(|x| flat(x, out)),
                Value::Number(n) => n.as_f64().map(|x| out.push(x)).is_some(),
                _ => false,
            }
        }
        if !v.is_object() {
            return Err("expected an object of statistics".into());
        }
        let get = |k: &str| -> std::result::Result<Option<Vec<f64>>, String> {
            let Some(entry) = v.get(k) else { return Ok(None) };
            let mut out = Vec::new();
            if flat(entry, &mut out) {
                Ok(Some(out))
            } else {
                Err(format!("'{k}' holds something other than numbers"))
            }
        };
        let need = |k: &str| get(k)?.ok_or_else(|| format!("no '{k}'"));
        let count = match get("count") {
            Ok(c) => c.and_then(|c| c.first().copied()).unwrap_or(0.0),
            Err(_) => 0.0,
        };
        Ok(FeatureStats {
            min: need("min")?,
            max: need("max")?,
            mean: need("mean")?,
            std: need("std")?,
            count: count.max(0.0) as u64,
            quantiles: QUANTILES
                .iter()
                .map(|(k, _)| Ok(get(k)?.unwrap_or_default()))
                .collect::<std::result::Result<_, String>>()?,
        })
    }

    /// Checks the statistics are usable for a feature of `dim` values per frame (per channel
    /// for cameras): `min`, `max`, `mean`, `std` (and each quantile present) have exactly
    /// `dim` entries, every value is finite in single precision (what normalisation computes
    /// in) and `std` is not negative. `dim` `None` (a feature info.json does not list) only
    /// asks that the statistics agree with each other.
    pub fn validate(&self, dim: Option<usize>) -> std::result::Result<(), String> {
        let dim = dim.unwrap_or(self.mean.len());
        let named =
            [("min", &self.min), ("max", &self.max), ("mean", &self.mean), ("std", &self.std)];
        let quantiles = QUANTILES.iter().zip(&self.quantiles).map(|((k, _), v)| (*k, v));
        for (k, v) in named.into_iter().chain(quantiles) {
            let optional = !matches!(k, "min" | "max" | "mean" | "std");
            if optional && v.is_empty() {
                continue;
            }
            if v.len() != dim {
                return Err(format!(
                    "'{k}' has {} values, the feature has {dim} (one per dimension{})",
                    v.len(),
                    if dim == 3 { ", or per colour channel for cameras" } else { "" }
                ));
            }
            if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !(**x as f32).is_finite()) {
                return Err(format!(
                    "'{k}'[{i}] is {x:e}: statistics must be finite single-precision numbers"
                ));
            }
        }
        if let Some((i, x)) = self.std.iter().enumerate().find(|(_, x)| **x < 0.0) {
            return Err(format!("'std'[{i}] is {x:e}: a standard deviation is never negative"));
        }
        Ok(())
    }
}

/// Largest `meta/stats.json` read (bytes).
pub const MAX_STATS_BYTES: u64 = 64 << 20;

/// Reads `meta/stats.json` into per-feature statistics, each validated against its feature
/// in `features` ([`FeatureStats::validate`]: one value per dimension, per channel for
/// cameras, all finite), so whatever normalises with them can index them safely.
pub fn load_stats(root: &Path, features: &Features) -> Result<BTreeMap<String, FeatureStats>> {
    let path = root.join("meta/stats.json");
    let text = crate::error::read_text(&path, MAX_STATS_BYTES)?;
    let v: Value = serde_json::from_str(&text)
        .map_err(|e| DataError::invalid(&path, format!("not valid JSON: {e}")))?;
    let obj = v.as_object().ok_or_else(|| DataError::invalid(&path, "expected a JSON object"))?;
    let mut out = BTreeMap::new();
    for (k, s) in obj {
        let spec = features.get(k);
        // LeRobot keeps no statistics of strings; nothing reads them.
        if spec.is_some_and(|f| f.dtype == "string") {
            continue;
        }
        let dim = spec.map(|f| if f.is_camera() { 3 } else { f.numel() });
        let stats = FeatureStats::from_json(s)
            .and_then(|fs| fs.validate(dim).map(|()| fs))
            .map_err(|e| DataError::invalid(&path, format!("feature '{k}': {e}")))?;
        out.insert(k.clone(), stats);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vector_stats_match_hand_computation() {
        let mut s = VectorStats::new(2);
        s.extend(&[1.0, 10.0, 2.0, 20.0, 3.0, 30.0, 4.0, 40.0]);
        let f = s.finish();
        assert_eq!(f.min, vec![1.0, 10.0]);
        assert_eq!(f.max, vec![4.0, 40.0]);
        assert_eq!(f.mean, vec![2.5, 25.0]);
        assert!((f.std[0] - 1.118033988749895).abs() < 1e-12);
        assert_eq!(f.count, 4);
        assert!((f.quantiles[2][0] - 2.5).abs() < 1e-12, "median");
        assert!((f.quantiles[0][0] - 1.03).abs() < 1e-12, "q01 interpolates like numpy");
    }

    #[test]
    fn stats_json_is_stable_and_a_feature_without_finite_values_gets_zeros() {
        let mut s = VectorStats::new(2);
        s.extend(&[1.0, f32::NAN, 2.0, f32::INFINITY, 4.0, f32::NAN, 3.5, f32::NAN]);
        let text = serde_json::to_string(&s.finish().to_json(false)).unwrap();
        let want = concat!(
            r#"{"min":[1.0,0.0],"max":[4.0,0.0],"mean":[2.625,-0.0],"std":[1.192424001771182,-0.0],"#,
            r#""count":[4],"q01":[1.03,0.0],"q10":[1.3,0.0],"q50":[2.75,0.0],"q90":[3.85,0.0],"#,
            r#""q99":[3.985,0.0]}"#
        );
        assert_eq!(text, want);
    }

    #[test]
    fn image_stats_are_scaled_and_nested() {
        let mut s = ImageStats::default();
        s.add_frame(&[0, 255, 51, 255, 255, 51], 1);
        let f = s.finish();
        assert_eq!(f.min, vec![0.0, 1.0, 0.2]);
        assert_eq!(f.max, vec![1.0, 1.0, 0.2]);
        assert!((f.mean[0] - 0.5).abs() < 1e-12);
        let j = f.to_json(true);
        assert_eq!(j["mean"][0], json!([[0.5]]));
        let back = FeatureStats::from_json(&j).unwrap();
        assert_eq!(back.mean, f.mean);
        assert_eq!(back.validate(Some(3)), Ok(()));
    }

    #[test]
    fn statistics_of_the_wrong_length_or_not_finite_are_refused() {
        let mut s = VectorStats::new(2);
        s.extend(&[1.0, 10.0, 2.0, 20.0]);
        let good = s.finish();
        assert_eq!(good.validate(Some(2)), Ok(()));
        let e = good.validate(Some(3)).unwrap_err();
        assert!(e.contains("'min' has 2 values, the feature has 3"), "{e}");
        let mut short = good.clone();
        short.std.pop();
        assert!(short.validate(Some(2)).unwrap_err().contains("'std' has 1 values"));
        assert!(
            short.validate(None).unwrap_err().contains("'std'"),
            "unknown features agree with themselves"
        );
        let mut big = good.clone();
        big.mean[1] = 1e300;
        assert!(big.validate(Some(2)).unwrap_err().contains("'mean'[1] is 1e300"));
        let mut neg = good.clone();
        neg.std[0] = -1.0;
        assert!(neg.validate(Some(2)).unwrap_err().contains("never negative"));
        let mut j = good.to_json(false);
        j["std"] = json!([1.0, null]);
        assert!(FeatureStats::from_json(&j).unwrap_err().contains("'std'"));
        j.as_object_mut().unwrap().remove("std");
        assert_eq!(FeatureStats::from_json(&j).unwrap_err(), "no 'std'");
        assert!(FeatureStats::from_json(&json!([1])).is_err());
    }
}
