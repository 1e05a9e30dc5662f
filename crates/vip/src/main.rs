//! `vip`: the one binary. Parses arguments and calls the crates; each subcommand lives in
//! its own module under `commands/`.

mod commands;

use clap::{Parser, Subcommand};

/// Vision-instructed pre-training (VIP) for robot manipulation policies.
#[derive(Parser, Debug)]
#[command(name = "vip", version, about, long_about = None, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// The MuJoCo tabletop simulator: scripted expert, rendering, benchmarks.
    Sim(commands::sim::SimArgs),
    /// Collect scripted-expert demonstrations as a LeRobot v3.0 dataset.
    Collect(commands::collect::CollectArgs),
    /// Inspect, validate and benchmark LeRobot v3.0 datasets.
    Dataset(commands::dataset::DatasetArgs),
    /// Sparse point flows: extract into a dataset's flows/ sidecar, draw, benchmark.
    Flows(commands::flows::FlowsArgs),
    /// Target boxes of a dataset from an ONNX object detector (YOLOv8/v10), as a box file for `vip finetune --boxes`.
    Boxes(commands::boxes::BoxesArgs),
    /// VIP pre-training: future frame + progressively masked point flows as the instruction.
    Pretrain(commands::train::PretrainArgs),
    /// Fine-tuning with the target crop as the instruction (from a pre-trained checkpoint or from scratch).
    Finetune(commands::train::FinetuneArgs),
    /// Run an experiment grid that mirrors a paper table (collect, flows, train, eval) and write its report.
    Experiment(commands::experiment::ExperimentArgs),
    /// Plot a training run's curves (metrics.jsonl) to PNG.
    Plot(commands::plot::PlotArgs),
    /// Evaluate a checkpoint in the simulator: success rate, speed, robustness, videos.
    Eval(commands::eval::EvalArgs),
    /// Neural-net tools: run the DINOv2 encoder on an image.
    Nn(commands::nn::NnArgs),
    /// A world model predicting a camera's future frame (the paper's Table 2 "Future" instruction): train, judge.
    Worldmodel(commands::worldmodel::WorldModelArgs),
    /// Figures of a policy's inside: attention maps over the cameras (the paper's Fig. 1).
    Viz(commands::viz::VizArgs),
    /// Benchmarks: a policy preset's forward and training-step time; a policy server under load.
    Bench(commands::bench_model::BenchArgs),
    /// Serve a policy checkpoint to robots over openpi's WebSocket protocol (openpi-client works as is).
    Serve(commands::serve::ServeArgs),
    /// Drive the simulator through a running `vip serve`: success like `vip eval`, round-trip latency.
    Rollout(commands::rollout::RolloutArgs),
    /// A web viewer for datasets, training runs (live), evaluations and experiment reports.
    View(commands::view::ViewArgs),
    /// Drive the simulator from the browser (keyboard, gamepad) and record demonstrations as a dataset.
    Teleop(commands::teleop::TeleopArgs),
}

fn main() {
    // burn's `Device::default()` (where burn makes tensors without being told a device, e.g. an
    // optimiser state while it loads) is a GPU backend when one is compiled in. Every model here
    // names its device (`--device`), so the default stays the CPU: a wgpu build resumes a run on
    // `--device cpu` without opening a GPU. Set before any thread starts.
    if std::env::var_os("BURN_DEVICE").is_none() {
        // The first statement of main: no other thread exists yet to read the environment.
        std::env::set_var("BURN_DEVICE", "flex");
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("VIP_LOG")
                .unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sim(args) => commands::sim::run(args),
        Command::Collect(args) => commands::collect::run(args),
        Command::Dataset(args) => commands::dataset::run(args),
        Command::Flows(args) => commands::flows::run(args),
        Command::Boxes(args) => commands::boxes::run(args),
        Command::Pretrain(args) => commands::train::pretrain(args),
        Command::Finetune(args) => commands::train::finetune(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::Plot(args) => commands::plot::run(args),
        Command::Experiment(args) => commands::experiment::run(args),
        Command::Nn(args) => commands::nn::run(args),
        Command::Viz(args) => commands::viz::run(args),
        Command::Worldmodel(args) => commands::worldmodel::run(args),
        Command::Bench(args) => commands::bench_model::run(args),
        Command::Serve(args) => commands::serve::run(args),
        Command::Rollout(args) => commands::rollout::run(args),
        Command::View(args) => commands::view::run(args),
        Command::Teleop(args) => commands::teleop::run(args),
    };
    if let Err(err) = result {
        // One line a user can act on: the outermost context, then its causes.
        eprintln!("error: {}", commands::one_line(&err));
        std::process::exit(1);
    }
}
