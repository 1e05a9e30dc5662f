//! Small statistics for success rates.

/// 95 % Wilson score interval of `successes` out of `n` trials (`(0, 1)` for `n = 0`); its
/// lower end is exactly 0 at no successes and its upper end exactly 1 at `n` (the formula's
/// rounding left 1e-17 there).
pub fn wilson_interval(successes: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054_f64;
    let (nf, p) = (n as f64, successes as f64 / n as f64);
    let denom = 1.0 + z * z / nf;
    let centre = (p + z * z / (2.0 * nf)) / denom;
    let half = z * ((p * (1.0 - p) / nf + z * z / (4.0 * nf * nf)).sqrt()) / denom;
    let lo = if successes == 0 { 0.0 } else { (centre - half).max(0.0) };
    let hi = if successes == n { 1.0 } else { (centre + half).min(1.0) };
    (lo, hi)
}

/// 95 % interval of the difference `x1/n1 − x2/n2` of two independent proportions by
/// Newcombe's hybrid score method (method 10 of Newcombe 1998, "Interval estimation for the
/// difference between independent proportions"), built from the two Wilson intervals
/// `(l1, u1)` and `(l2, u2)`: with `d = p1 − p2`, the interval is
/// `d − √((p1 − l1)² + (u2 − p2)²)` to `d + √((u1 − p1)² + (p2 − l2)²)`. It stays inside
/// [−1, 1] and behaves at 0 or n successes, where the plain Wald interval collapses.
/// `(−1, 1)` when either `n` is 0.
pub fn newcombe_interval(x1: usize, n1: usize, x2: usize, n2: usize) -> (f64, f64) {
    if n1 == 0 || n2 == 0 {
        return (-1.0, 1.0);
    }
    let (p1, p2) = (x1 as f64 / n1 as f64, x2 as f64 / n2 as f64);
    let ((l1, u1), (l2, u2)) = (wilson_interval(x1, n1), wilson_interval(x2, n2));
    let d = p1 - p2;
    (d - (p1 - l1).hypot(u2 - p2), d + (u1 - p1).hypot(p2 - l2))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_known_values() {
        // 92/100: statsmodels proportion_confint(92, 100, method="wilson") = (0.8500, 0.9589)
        let (lo, hi) = wilson_interval(92, 100);
        assert!((lo - 0.8500).abs() < 1e-3 && (hi - 0.9589).abs() < 1e-3, "{lo} {hi}");
        let (lo, hi) = wilson_interval(0, 10);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-3);
        assert_eq!(wilson_interval(0, 50).0, 0.0);
        assert_eq!(wilson_interval(50, 50).1, 1.0);
        assert_eq!(wilson_interval(0, 0), (0.0, 1.0));
    }

    #[test]
    fn newcombe_matches_the_published_examples() {
        // Newcombe 1998, Table II, method 10 (hybrid score), to the four decimals printed there.
        let cases = [
            ((56, 70, 48, 80), (0.0524, 0.3339)),
            ((5, 56, 0, 29), (-0.0381, 0.1926)), // no successes in the second group
            ((0, 10, 0, 20), (-0.1611, 0.2775)), // none in either
            ((10, 10, 0, 20), (0.6791, 1.0000)), // all against none
        ];
        for ((x1, n1, x2, n2), (lo, hi)) in cases {
            let (l, h) = newcombe_interval(x1, n1, x2, n2);
            assert!(
                (l - lo).abs() < 5e-5 && (h - hi).abs() < 5e-5,
                "{x1}/{n1} − {x2}/{n2}: {l} {h}"
            );
        }
        assert_eq!(newcombe_interval(3, 0, 1, 10), (-1.0, 1.0));
    }
}
