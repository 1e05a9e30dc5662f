//! `vip teleop`: drive the simulator from the browser and record demonstrations.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{anyhow, Result};
use clap::Args;
use vip_sim::task::TaskKind;
use vip_view::server::{serve, App};
use vip_view::teleop::{Teleop, TeleopConfig};

use super::collect::RecordingArgs;

/// Arguments of `vip teleop`.
#[derive(Args, Debug)]
pub struct TeleopArgs {
    /// Task: move_box, transport_box or stack_boxes (its instruction and success test, as for
    /// the scripted expert).
    #[arg(long)]
    task: TaskKind,
    /// Output dataset folder; must not exist. Written when the session finishes (the page's
    /// Finish button, or Ctrl+C here) with the episodes saved; nothing is written if none was.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    recording: RecordingArgs,
    /// Port on 127.0.0.1 (0: any free port). The address is printed first.
    #[arg(long, default_value_t = 8080)]
    port: u16,
}

/// Runs `vip teleop` until the session finishes.
pub fn run(a: TeleopArgs) -> Result<()> {
    let teleop = Arc::new(Teleop::start(TeleopConfig {
        task: a.task,
        out: a.out,
        image_size: a.recording.image_size,
        seed: a.recording.seed,
        storage: a.recording.storage.into(),
    })?);
    let served = serve(App::teleop(teleop.clone()), a.port, |addr| {
        println!("vip teleop: http://{addr}/");
        println!("Open it in a browser; Finish there (or Ctrl+C here) writes the saved episodes.");
        let _ = std::io::stdout().flush();
    });
    // Whatever stopped the server, what was saved is written.
    let closed = teleop.close();
    served?;
    println!("{}", closed.map_err(|e| anyhow!(e))?);
    Ok(())
}
