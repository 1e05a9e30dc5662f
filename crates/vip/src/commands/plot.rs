//! `vip plot`: a training run's curves (loss components, learning rate, …) as one PNG.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use vip_eval::plot::{plot_metrics, DEFAULT_METRIC_KEYS};

/// Arguments of `vip plot`.
#[derive(Args, Debug)]
pub struct PlotArgs {
    /// Run folder (holds metrics.jsonl).
    run: PathBuf,
    /// Output PNG (default: RUN/curves.png).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Metrics to draw, one panel each; a key also draws its `key.*` parts (default: loss, lr).
    #[arg(long, value_delimiter = ',')]
    keys: Vec<String>,
}

/// Runs `vip plot`.
pub fn run(a: PlotArgs) -> Result<()> {
    let out = a.out.clone().unwrap_or_else(|| a.run.join("curves.png"));
    let keys: Vec<&str> = if a.keys.is_empty() {
        DEFAULT_METRIC_KEYS.to_vec()
    } else {
        a.keys.iter().map(String::as_str).collect()
    };
    plot_metrics(&a.run, &out, &keys)?;
    println!("{}", out.display());
    Ok(())
}
