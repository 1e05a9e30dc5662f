//! Renders each chart kind to PNG and checks the pictures decode, have the asked size and are
//! not blank; `VIP_PLOT_EXAMPLES=dir` also keeps copies there (how `docs/plots/` was made).

use std::collections::HashSet;
use std::path::Path;

use vip_eval::plot::{
    bar_chart, line_chart, plot_metrics, BarChart, BarSeries, LineChart, PlotError, Series,
};

/// `(width, height, distinct colours)` of a PNG.
fn inspect(path: &Path) -> (u32, u32, usize) {
    let decoder = png::Decoder::new(std::fs::File::open(path).expect("png exists"));
    let mut reader = decoder.read_info().expect("png header");
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("png data");
    let channels = info.color_type.samples();
    let colours: HashSet<&[u8]> = buf[..info.buffer_size()].chunks(channels).collect();
    (info.width, info.height, colours.len())
}

fn keep_example(path: &Path, name: &str) {
    if let Some(dir) = std::env::var_os("VIP_PLOT_EXAMPLES") {
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(path, Path::new(&dir).join(name)).unwrap();
    }
}

/// A loss that falls over three decades with noise, like a real run.
fn loss_curve(start: f64, rate: f64) -> Vec<(f64, f64)> {
    (0..=400)
        .map(|i| {
            let step = i as f64 * 25.0;
            let wiggle = 1.0 + 0.15 * ((i as f64) * 0.7).sin() * ((i as f64) * 0.13).cos();
            (step, start * (-rate * step).exp() * wiggle + 2e-4)
        })
        .collect()
}

#[test]
fn line_chart_with_log_axis() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nested/loss.png");
    let mut spec = LineChart::new("Pre-training loss", "step", "loss");
    spec.log_y = true;
    spec.series = vec![
        Series::new("loss.l1", loss_curve(0.8, 6e-4)),
        // A NaN and a zero (unplottable on log y) are skipped, not fatal.
        Series::new(
            "loss.flow",
            [loss_curve(2.5, 4e-4), vec![(50.0, f64::NAN), (75.0, 0.0)]].concat(),
        ),
    ];
    line_chart(&path, &spec).unwrap();
    let (w, h, colours) = inspect(&path);
    assert_eq!((w, h), (1000, 600));
    assert!(colours > 10, "only {colours} colours");
    // Written atomically: nothing but the picture is left in the folder.
    let names: Vec<_> = std::fs::read_dir(path.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["loss.png"]);
    keep_example(&path, "example_line.png");
}

#[test]
fn grouped_bars_with_errors_and_a_missing_value() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bars.png");
    let tasks = ["move_box", "stack_boxes", "push_cube", "open_drawer"];
    let mut spec = BarChart::new(
        "Success rate per task (50 episodes)",
        "success rate",
        tasks.iter().map(|t| t.to_string()).collect(),
    );
    spec.y_max = Some(1.0);
    let wilson = |p: f64| Some(((p - 0.12).max(0.0), (p + 0.1).min(1.0)));
    spec.series = vec![
        BarSeries {
            name: "ours (pre-trained)".into(),
            values: vec![Some(0.74), Some(0.52), Some(0.9), Some(0.98)],
            errors: vec![wilson(0.74), wilson(0.52), wilson(0.9), wilson(0.98)],
        },
        BarSeries {
            name: "ours (scratch)".into(),
            values: vec![Some(0.46), Some(0.18), Some(0.62), Some(0.0)],
            errors: vec![wilson(0.46), wilson(0.18), wilson(0.62), wilson(0.0)],
        },
        BarSeries::new("paper VIRT", vec![Some(0.8), None, Some(0.86), Some(0.95)]),
    ];
    bar_chart(&path, &spec).unwrap();
    let (w, h, colours) = inspect(&path);
    assert_eq!((w, h), (1000, 600));
    assert!(colours > 10, "only {colours} colours");
    keep_example(&path, "example_bars.png");
}

#[test]
fn metrics_of_a_run() {
    let dir = tempfile::tempdir().unwrap();
    let mut lines = String::new();
    for step in (0..=2000).step_by(20) {
        let s = step as f64;
        let lr =
            3e-4 * (s / 200.0).min(1.0) * (0.5 + 0.5 * (std::f64::consts::PI * s / 2000.0).cos());
        let (l1, nll) = (0.6 * (-s / 500.0).exp() + 0.01, 2.0 * (-s / 300.0).exp() + 0.002);
        lines += &format!(
            "{{\"step\":{step},\"loss\":{},\"loss.l1\":{l1},\"loss.nll\":{nll},\"lr\":{lr},\"samples_per_s\":{},\"data_wait_fraction\":0.05}}\n",
            l1 + nll,
            120.0 + (s / 50.0).sin()
        );
    }
    // A resume repeats steps (the later values win) and a crash may cut the last line short.
    lines += "{\"step\":2000,\"loss\":0.02,\"lr\":0.0}\n{\"step\":2020,\"lo";
    std::fs::write(dir.path().join("metrics.jsonl"), lines).unwrap();
    let out = dir.path().join("curves.png");
    plot_metrics(dir.path(), &out, &[]).unwrap();
    let (w, h, colours) = inspect(&out);
    assert_eq!((w, h), (1000, 760));
    assert!(colours > 10);
    keep_example(&out, "example_metrics.png");

    plot_metrics(dir.path(), &out, &["loss", "lr", "samples_per_s", "data_wait_fraction"]).unwrap();
    assert_eq!(inspect(&out).1, 4 * 380);
    let err = plot_metrics(dir.path(), &out, &["grad_norm"]).unwrap_err();
    assert!(
        err.to_string().contains("grad_norm") && err.to_string().contains("metrics.jsonl"),
        "{err}"
    );
}

#[test]
fn errors_say_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.png");

    let mut spec = LineChart::new("t", "x", "y");
    assert!(matches!(line_chart(&path, &spec), Err(PlotError::Empty(_))));
    spec.series = vec![Series::new("flat", vec![(0.0, f64::NAN)])];
    let err = line_chart(&path, &spec).unwrap_err();
    assert!(matches!(err, PlotError::Empty(_)) && err.to_string().contains("flat"), "{err}");
    spec.log_y = true;
    spec.series = vec![Series::new("zeros", vec![(0.0, 0.0), (1.0, -1.0)])];
    assert!(line_chart(&path, &spec).unwrap_err().to_string().contains("positive"));

    let mut bars = BarChart::new("t", "y", vec!["a".into(), "b".into()]);
    bars.series = vec![BarSeries::new("short", vec![Some(1.0)])];
    assert!(matches!(bar_chart(&path, &bars), Err(PlotError::Invalid(_))));
    bars.series = vec![BarSeries::new("none", vec![None, None])];
    assert!(matches!(bar_chart(&path, &bars), Err(PlotError::Empty(_))));

    let err = plot_metrics(dir.path(), &path, &[]).unwrap_err();
    assert!(matches!(err, PlotError::Io(_)) && err.to_string().contains("metrics.jsonl"), "{err}");
    std::fs::write(dir.path().join("metrics.jsonl"), "{\"step\":1,\"note\":\"hi\"}\n\n").unwrap();
    let err = plot_metrics(dir.path(), &path, &[]).unwrap_err();
    assert!(
        matches!(err, PlotError::Metrics { .. }) && err.to_string().contains("metrics.jsonl"),
        "{err}"
    );
    assert!(!path.exists());
}
