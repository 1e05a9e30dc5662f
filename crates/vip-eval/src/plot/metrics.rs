//! The curves of a training run's `metrics.jsonl`.

use std::collections::BTreeMap;
use std::path::Path;

use super::line::{draw_lines, usable_lines};
use super::*;

/// Height of one metric's panel; the picture stacks the panels.
const PANEL_HEIGHT: u32 = 380;

/// Draws the curves of `run_dir/metrics.jsonl` into one PNG at `out`: one panel per key,
/// stacked top to bottom, over `step`.
///
/// A key selects the field of that name and every field below it (`loss` draws `loss`,
/// `loss.l1`, `loss.nll`, …); an empty `keys` means [`DEFAULT_METRIC_KEYS`]. A panel has a log y
/// axis when its values are all positive and span more than a decade. Lines repeated after a
/// resume replace the earlier values of their steps; a malformed last line (a write in progress)
/// is ignored.
pub fn plot_metrics(run_dir: &Path, out: &Path, keys: &[&str]) -> Result<(), PlotError> {
    let file = run_dir.join("metrics.jsonl");
    let rows = read_metrics(&file)?;
    let keys = if keys.is_empty() { DEFAULT_METRIC_KEYS } else { keys };
    let mut panels = Vec::with_capacity(keys.len());
    for key in keys {
        let below = format!("{key}.");
        let mut by_field: BTreeMap<&str, BTreeMap<i64, f64>> = BTreeMap::new();
        for (step, fields) in &rows {
            for (name, value) in fields {
                if name == key || name.starts_with(&below) {
                    by_field.entry(name.as_str()).or_default().insert(*step, *value);
                }
            }
        }
        if by_field.is_empty() {
            let mut known: Vec<&str> =
                rows.iter().flat_map(|(_, f)| f.keys().map(String::as_str)).collect();
            known.sort_unstable();
            known.dedup();
            return Err(PlotError::Metrics {
                path: file,
                reason: format!("no numeric `{key}` (fields: {})", known.join(", ")),
            });
        }
        // The key itself first, then its components in name order.
        let mut series: Vec<Series> = by_field
            .into_iter()
            .map(|(name, steps)| {
                Series::new(name, steps.into_iter().map(|(s, v)| (s as f64, v)).collect())
            })
            .collect();
        series.sort_by_key(|s| s.name != *key);
        let values =
            series.iter().flat_map(|s| s.points.iter().map(|p| p.1)).filter(|v| v.is_finite());
        let (lo, hi) =
            values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let log_y = lo > 0.0 && hi / lo > 10.0;
        panels.push(LineChart {
            title: key.to_string(),
            x_label: "step".into(),
            y_label: key.to_string(),
            log_y,
            series,
            size: PictureSize { width: 1000, height: PANEL_HEIGHT },
        });
    }
    let mut lines = Vec::with_capacity(panels.len());
    for panel in &panels {
        lines.push(
            usable_lines(panel)
                .map_err(|e| PlotError::Metrics { path: file.clone(), reason: e.to_string() })?,
        );
    }
    let size = PictureSize { width: 1000, height: PANEL_HEIGHT * panels.len() as u32 };
    render(out, size, |root| {
        for ((area, panel), panel_lines) in
            root.split_evenly((panels.len(), 1)).iter().zip(&panels).zip(&lines)
        {
            draw_lines(area, panel, panel_lines)?;
        }
        Ok(())
    })
}

/// One line of `metrics.jsonl`: its step and its numeric fields.
pub type MetricsLine = (i64, BTreeMap<String, f64>);

/// The lines of a metrics file that have a numeric `step` and at least one numeric field (a
/// malformed last line, a write in progress, is ignored).
pub fn read_metrics(file: &Path) -> Result<Vec<MetricsLine>, PlotError> {
    let text = std::fs::read_to_string(file)
        .map_err(|error| PlotError::Io(vip_core::IoError::new(file, error)))?;
    let lines: Vec<(usize, &str)> =
        text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()).collect();
    let mut rows = Vec::with_capacity(lines.len());
    for (i, &(number, line)) in lines.iter().enumerate() {
        let value: serde_json::Value = match serde_json::from_str(line) {
            Ok(value) => value,
            Err(_) if i + 1 == lines.len() => break,
            Err(e) => {
                return Err(PlotError::Metrics {
                    path: file.to_path_buf(),
                    reason: format!("line {}: {e}", number + 1),
                })
            }
        };
        let Some(object) = value.as_object() else { continue };
        let Some(step) = object.get("step").and_then(serde_json::Value::as_f64) else { continue };
        let fields: BTreeMap<String, f64> = object
            .iter()
            .filter(|(k, _)| k.as_str() != "step")
            .filter_map(|(k, v)| v.as_f64().map(|v| (k.clone(), v)))
            .collect();
        if !fields.is_empty() {
            rows.push((step as i64, fields));
        }
    }
    if rows.is_empty() {
        return Err(PlotError::Metrics {
            path: file.to_path_buf(),
            reason: "no line with a numeric `step` and numeric values".into(),
        });
    }
    Ok(rows)
}
