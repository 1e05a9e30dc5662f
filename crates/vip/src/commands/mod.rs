//! One module per subcommand.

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
pub mod train;

/// An error and its causes on one line: `outer: cause: root`.
pub fn one_line(err: &anyhow::Error) -> String {
    err.chain().map(|c| c.to_string()).collect::<Vec<_>>().join(": ")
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

/// Parses `WIDTHxHEIGHT` (both positive) for clap.
pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s.split_once('x').ok_or_else(|| format!("size `{s}` is not WIDTHxHEIGHT"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<usize>()
            .ok()
            .filter(|&n| n > 0)
            .ok_or_else(|| format!("size `{s}` is not WIDTHxHEIGHT (positive integers)"))
    };
    Ok((parse(w)?, parse(h)?))
}

/// `--preset`: a preset name (the registry's, `vip_nn::policies::PRESETS`, listed by `--help`)
/// or a preset TOML file; [`load_preset`] reads it.
#[derive(Clone, Debug)]
pub struct PresetArg;

impl clap::builder::TypedValueParser for PresetArg {
    type Value = String;

    fn parse_ref(
        &self,
        cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &std::ffi::OsStr,
    ) -> Result<String, clap::Error> {
        clap::builder::NonEmptyStringValueParser::new().parse_ref(cmd, arg, value)
    }

    fn possible_values(
        &self,
    ) -> Option<Box<dyn Iterator<Item = clap::builder::PossibleValue> + '_>> {
        Some(Box::new(
            vip_nn::policies::PRESETS.iter().map(|n| clap::builder::PossibleValue::new(*n)),
        ))
    }
}

/// `--policy`: a policy kind that has a paper-size preset (`vip_nn::policies::PAPER_PRESETS`).
pub fn policy_kind_parser() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(
        vip_nn::policies::PAPER_PRESETS.iter().map(|(k, _)| *k),
    )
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
