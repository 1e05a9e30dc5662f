//! Contact sheet of `pretrain_mix`: one row per episode, the four cameras at the start and
//! the front camera while the expert carries the object (the frame where it is highest).
//!
//! ```text
//! cargo run --release -p vip --example pretrain_mix_sheet -- docs/contact_sheet_pretrain_mix.png [EPISODES] [FIRST_SEED]
//! ```

use std::path::PathBuf;

use vip_data::media::RgbImage;
use vip_sim::camera::{CameraRig, RenderOptions};
use vip_sim::env::TabletopEnv;
use vip_sim::expert::run_expert_episode;
use vip_sim::task::TaskKind;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let out =
        PathBuf::from(args.next().unwrap_or_else(|| "docs/contact_sheet_pretrain_mix.png".into()));
    let episodes: u64 = args.next().map_or(6, |a| a.parse().expect("EPISODES is a number"));
    let first: u64 = args.next().map_or(0, |a| a.parse().expect("FIRST_SEED is a number"));
    let (w, h, gap) = (192, 140, 2);
    let mut env = TabletopEnv::new(TaskKind::PretrainMix)?;
    let mut rig = CameraRig::new(&mut env, w, h, RenderOptions::default())?;
    let cols = 5;
    let mut sheet = RgbImage::new(cols * w + (cols - 1) * gap, episodes as usize * (h + gap) - gap);
    sheet.data.fill(255);
    for (row, seed) in (first..first + episodes).enumerate() {
        let y = row * (h + gap);
        let mut highest = f64::NEG_INFINITY;
        let outcome = run_expert_episode(&mut env, seed, |env, _, _| {
            if env.steps() == 0 {
                for (c, cam) in rig.render(env)?.cameras.iter().enumerate() {
                    sheet.blit(&cam.rgb, w, h, c * (w + gap), y);
                }
            }
            let z = env.cube_pos(env.instruction().target)[2];
            if env.steps() % 5 == 0 && z > highest {
                highest = z;
                let carry = rig.render_camera(env, 0)?;
                sheet.blit(&carry.rgb, w, h, 4 * (w + gap), y);
            }
            Ok(())
        })?;
        println!(
            "seed {seed}: {} — expert {}",
            env.layout().text(),
            if outcome.success { "succeeded" } else { "failed" }
        );
    }
    sheet.save_png(&out)?;
    println!("{}", out.display());
    Ok(())
}
