//! The one quantile definition (numpy's default, linear interpolation), used for dataset
//! statistics (`stats.json`'s q01..q99, as LeRobot computes them), latency percentiles and
//! report statistics alike.

/// The `q`-quantile (`q` in 0..=1, clamped) of values already sorted ascending, interpolating
/// linearly between the two nearest ranks. `None` for no values.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64))
}

/// [`quantile_sorted`] of unsorted values (NaN sorts last).
pub fn quantile(values: &[f64], q: f64) -> Option<f64> {
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    quantile_sorted(&v, q)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_numpy() {
        // numpy.quantile([1, 2, 3, 4], [0, 0.25, 0.5, 0.99, 1]) = 1, 1.75, 2.5, 3.97, 4
        let v = [4.0, 1.0, 3.0, 2.0];
        let got: Vec<f64> =
            [0.0, 0.25, 0.5, 0.99, 1.0].iter().map(|&q| quantile(&v, q).unwrap()).collect();
        for (g, want) in got.iter().zip([1.0, 1.75, 2.5, 3.97, 4.0]) {
            assert!((g - want).abs() < 1e-12, "{got:?}");
        }
        assert_eq!(quantile(&[], 0.5), None);
        assert_eq!(quantile_sorted(&[7.0], 0.99), Some(7.0));
    }
}
