//! `vip view`: the web viewer for datasets, runs, evaluations and experiment reports.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use vip_view::server::{serve, App};
use vip_view::source::discover;

/// Arguments of `vip view`.
#[derive(Args, Debug)]
pub struct ViewArgs {
    /// Folders to show: LeRobot v3 datasets (ours, LeRobot's, DROID), training runs, evaluations,
    /// experiments, or folders holding them (searched four levels deep). Default: the current
    /// folder.
    paths: Vec<PathBuf>,
    /// Port on 127.0.0.1 (0: any free port). The address is printed first.
    #[arg(long, default_value_t = 8080)]
    port: u16,
}

/// Runs `vip view` until Ctrl+C.
pub fn run(a: ViewArgs) -> Result<()> {
    let paths = if a.paths.is_empty() { vec![PathBuf::from(".")] } else { a.paths };
    let sources = discover(&paths)?;
    serve(App::view(sources.clone()), a.port, |addr| {
        println!("vip view: http://{addr}/");
        for s in &sources {
            println!("  {:<10} {}", format!("{:?}", s.kind).to_lowercase(), s.name);
        }
        println!("Ctrl+C stops it.");
        let _ = std::io::stdout().flush();
    })?;
    Ok(())
}
