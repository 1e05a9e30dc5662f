//! One module per subcommand.

pub mod args;
pub mod bench_model;
pub mod boxes;
pub mod collect;
pub mod dataset;
pub mod eval;
pub mod experiment;
pub mod flows;
pub mod nn;
pub mod plot;
pub mod rollout;
pub mod serve;
pub mod sim;
pub mod teleop;
pub mod train;
pub mod view;
pub mod viz;
pub mod worldmodel;

/// An error and its causes on one line: `outer: cause: root`.
pub fn one_line(err: &anyhow::Error) -> String {
    err.chain().map(|c| c.to_string()).collect::<Vec<_>>().join(": ")
}

/// Default `--workers`: all cores.
pub fn default_workers() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// Prints a command's result: `result` as one line of JSON with `--json`, else what `text`
/// prints for people.
pub fn print_result<T: serde::Serialize>(
    json: bool,
    result: &T,
    text: impl FnOnce() -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string(result)?);
        Ok(())
    } else {
        text()
    }
}

/// A progress bar on stderr for `len` items of long work (hidden when stderr is not a terminal).
pub fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed} < {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_prefix(what.to_string());
    bar
}

/// A policy preset by name (`configs/<name>.toml` as built in code) or a preset TOML file.
pub fn load_preset(name: &str) -> anyhow::Result<vip_nn::policies::PolicyConfig> {
    use anyhow::Context;
    if let Some(config) = vip_nn::policies::preset(name) {
        return Ok(config);
    }
    let path = std::path::PathBuf::from(name);
    if path.exists() {
        return vip_nn::policies::PolicyConfig::from_file(&path)
            .with_context(|| format!("reading preset {}", path.display()));
    }
    anyhow::bail!(
        "unknown preset `{name}` (known: {}; or give a TOML file)",
        vip_nn::policies::PRESETS.join(", ")
    )
}
