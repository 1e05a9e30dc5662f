//! Axes and labels: tick positions and their text.

use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};

/// A linear f64 axis with ticks chosen here: labelled (bold) ones and grid-only (light) ones.
pub(super) struct Ticked {
    lo: f64,
    hi: f64,
    bold: Vec<f64>,
    light: Vec<f64>,
}

impl Ticked {
    pub(super) fn new(lo: f64, hi: f64, bold: Vec<f64>, light: Vec<f64>) -> Self {
        Self { lo, hi, bold, light }
    }
}

impl Ranged for Ticked {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        let along = (value - self.lo) / (self.hi - self.lo);
        (limit.0 as f64 + along * (limit.1 - limit.0) as f64).round() as i32
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            self.light.clone()
        } else {
            self.bold.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.lo..self.hi
    }
}

/// `lo..hi` widened by `pad` of its span, or to a unit span when it is a single value.
pub(super) fn widen(lo: f64, hi: f64, pad: f64) -> (f64, f64) {
    if hi - lo <= f64::EPSILON * hi.abs().max(1.0) {
        (lo - 0.5, hi + 0.5)
    } else {
        let margin = (hi - lo) * pad;
        (lo - margin, hi + margin)
    }
}

/// At most about `max_count` round ticks (1, 2 or 5 × 10^k apart) within `lo..=hi`.
pub(super) fn nice_ticks(lo: f64, hi: f64, max_count: usize) -> Vec<f64> {
    let raw = (hi - lo) / max_count.max(1) as f64;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * magnitude)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * magnitude);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    // Multiplying (not accumulating) keeps ticks like 0.3 free of drift.
    (first..=last)
        .map(|k| k as f64 * step)
        .map(|t| if t.abs() < step * 1e-9 { 0.0 } else { t })
        .collect()
}

/// Ticks for a log10 axis given in log10 units: labelled ticks at decades, with 2 (3) and 5
/// between them while that keeps `max_labels` at most; grid lines at every 1..9 × 10^k.
pub(super) fn log_ticks(lo: f64, hi: f64, max_labels: usize) -> (Vec<f64>, Vec<f64>) {
    let decades = (lo.floor() as i32)..=(hi.ceil() as i32);
    let within = |t: &f64| *t >= lo - 1e-9 && *t <= hi + 1e-9;
    let at = |k: i32, m: f64| k as f64 + m.log10();
    let with = |mantissas: &[f64]| -> Vec<f64> {
        decades
            .clone()
            .flat_map(|k| mantissas.iter().map(move |&m| at(k, m)))
            .filter(within)
            .collect()
    };
    // 2 and 3 are only 0.18 decades apart: 3 only on spans short enough to leave room.
    let finer: &[&[f64]] = if hi - lo < 1.2 {
        &[&[1.0, 2.0, 3.0, 5.0], &[1.0, 2.0, 5.0]]
    } else {
        &[&[1.0, 2.0, 5.0]]
    };
    let bold = finer
        .iter()
        .map(|m| with(m))
        .find(|ticks| ticks.len() <= max_labels)
        .unwrap_or_else(|| {
            // Every n-th decade on very long spans.
            let ticks = with(&[1.0]);
            let every = ticks.len().div_ceil(max_labels).max(1);
            ticks.into_iter().filter(|t| (t.round() as i64).rem_euclid(every as i64) == 0).collect()
        });
    let light =
        decades.flat_map(|k| (1..10).map(move |m| at(k, m as f64))).filter(within).collect();
    (bold, light)
}

/// Decimals that tell evenly spaced ticks apart (`0.0, 0.2, … 1.0`); `None` when the ticks
/// are too small or large for plain decimals, or not evenly spaced.
pub(super) fn decimals(ticks: &[f64]) -> Option<usize> {
    let step = (ticks.get(1)? - ticks.first()?).abs();
    let largest = ticks.iter().fold(0f64, |m, t| m.max(t.abs()));
    if !(1e-3..1e5).contains(&step) || largest >= 1e5 {
        return None;
    }
    Some((-step.log10().floor()).max(0.0) as usize)
}

/// A tick label: `decimals` fixed decimals when given, else plain trimmed decimals for ordinary
/// magnitudes and `1e-4` style beyond them.
pub(super) fn format_tick(v: f64, decimals: Option<usize>) -> String {
    let a = v.abs();
    if let Some(d) = decimals {
        // `-0.0` would print as "-0.0".
        return format!("{:.d$}", if a < 1e-12 { 0.0 } else { v });
    }
    if a == 0.0 {
        return "0".into();
    }
    // Slack for powers of ten computed as 0.000999…
    if !(0.999e-3..1e5).contains(&a) {
        return format!("{v:.1e}").replace(".0e", "e");
    }
    let s = format!("{v:.4}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// A value label on a bar: two decimals for rates, fewer for larger numbers.
pub(super) fn format_value(v: f64) -> String {
    match v.abs() {
        a if a < 10.0 => format!("{v:.2}"),
        a if a < 100.0 => format!("{v:.1}"),
        _ => format!("{v:.0}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round() {
        let ticks = nice_ticks(0.0, 1.0, 8);
        let labels: Vec<String> = ticks.iter().map(|t| format_tick(*t, decimals(&ticks))).collect();
        assert_eq!(labels, ["0.0", "0.2", "0.4", "0.6", "0.8", "1.0"]);
        assert_eq!(
            nice_ticks(-0.5, 1000.5, 10),
            (0..=5).map(|k| k as f64 * 200.0).collect::<Vec<_>>()
        );
        let (bold, light) = log_ticks(-3.2, 0.4, 12);
        let labels: Vec<String> = bold.iter().map(|t| format_tick(10f64.powf(*t), None)).collect();
        assert_eq!(
            labels,
            ["0.001", "0.002", "0.005", "0.01", "0.02", "0.05", "0.1", "0.2", "0.5", "1", "2"]
        );
        let (bold, _) = log_ticks(-9.5, 1.0, 12);
        assert_eq!(bold, vec![-9.0, -8.0, -7.0, -6.0, -5.0, -4.0, -3.0, -2.0, -1.0, 0.0, 1.0]);
        assert!(light.len() > 20);
    }

    #[test]
    fn labels_read_well() {
        assert_eq!(format_tick(0.0001, None), "1e-4");
        assert_eq!(format_tick(0.25, None), "0.25");
        assert_eq!(format_tick(2000.0, decimals(&[0.0, 1000.0])), "2000");
        assert_eq!(format_tick(2.5e-4, decimals(&[0.0, 5e-5])), "2.5e-4");
        assert_eq!(format_value(0.7366), "0.74");
        assert_eq!(format_value(42.0), "42.0");
    }
}
