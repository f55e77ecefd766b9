//! Command-line front end: parses arguments, loads inputs, calls the library, prints results.
//! Errors get their context here, once, and are printed by [`run`].

mod demo_cmd;
mod edge_cmd;
mod experiment_cmd;
mod health_cmd;
mod loadgen;
mod model_cmd;
mod plots;
mod reproduce_cmd;
mod serve_cmd;
mod sweep_cmd;
pub(crate) mod tune_cmd;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "torqued",
    version,
    about = "DFONTSM-STA sliding-mode control of a robot arm, as a service"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Evaluate the arm model at a state: mass matrix, c, g, friction, terminal point, rnea torque.
    Model(model_cmd::ModelArgs),
    /// Run the paper's comparison (DFONTSM-STA, FONTSM-STA, FONTSM) on the simulated arm.
    Reproduce(reproduce_cmd::ReproduceArgs),
    /// Robustness maps: the three controllers over a grid of one or two parameters (delay,
    /// mismatch, sensor resolution, control period, disturbance), the metric grid as table,
    /// CSV, JSON and PNGs.
    Sweep(sweep_cmd::SweepArgs),
    /// Host controller sessions over gRPC (torqued.v1.ControlService).
    Serve(serve_cmd::ServeArgs),
    /// Drive N sessions with paced state samples; report round-trip latency against the echo
    /// floor, late and lost replies, achieved rate and server CPU.
    Loadgen(loadgen::LoadgenArgs),
    /// The raw TCP echo partner of `torqued loadgen`'s floor (started by loadgen itself); with
    /// --unix PATH also on a Unix socket there (`loadgen --unix`).
    #[command(hide = true, name = "loadgen-tcp-echo")]
    LoadgenTcpEcho {
        #[arg(long)]
        unix: Option<std::path::PathBuf>,
    },
    /// The edge agent next to the arm (`run`), its operator's commands, and the CAN bus tools.
    #[command(subcommand)]
    Edge(edge_cmd::EdgeCommand),
    /// Ask a server's gRPC health service whether it serves (exit status 0 if so).
    Health(health_cmd::HealthArgs),
    /// Schedule experiments on a server and fetch their results (torqued.v1.ExperimentService).
    Experiment(experiment_cmd::ExperimentArgs),
    /// Tune a controller's gains by CMA-ES on the simulated arm (fixed budget and seed).
    Tune(tune_cmd::TuneArgs),
    /// The paper's comparison through the whole service, with no setup: an in-process server,
    /// a temporary store, an edge agent on simulated drives, the three tables and a report.
    Demo(demo_cmd::DemoArgs),
}

/// Parses the command line and runs it; prints any error with its causes.
pub fn run() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Model(args) => model_cmd::run(&args),
        Command::Reproduce(args) => reproduce_cmd::run(&args),
        Command::Sweep(args) => sweep_cmd::run(&args),
        Command::Serve(args) => serve_cmd::run(&args),
        Command::Loadgen(args) => loadgen::run(&args),
        Command::LoadgenTcpEcho { unix } => loadgen::serve_echo(unix.as_deref()),
        Command::Edge(cmd) => edge_cmd::run(&cmd),
        Command::Health(args) => health_cmd::run(&args),
        Command::Experiment(args) => experiment_cmd::run(&args),
        Command::Demo(args) => demo_cmd::run(&args),
        Command::Tune(args) => tune_cmd::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("torqued: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Where a command gets its arm model from.
#[derive(clap::Args, Debug)]
#[group(multiple = false)]
pub struct ModelSource {
    /// A built-in model (paper-arm).
    #[arg(long, default_value = "paper-arm")]
    pub preset: String,
    /// A model file (TOML, see examples/paper-arm.toml); overrides --preset.
    #[arg(long, value_name = "FILE")]
    pub model: Option<std::path::PathBuf>,
}

impl ModelSource {
    pub fn load(&self) -> anyhow::Result<torqued::model::ArmModel> {
        use anyhow::Context;
        match &self.model {
            Some(path) => Ok(torqued::model_file::load(path)?),
            None => torqued::model::ArmModel::preset(&self.preset).with_context(|| {
                format!(
                    "--preset: unknown model '{}' (built in: {})",
                    self.preset,
                    torqued::model::ArmModel::PRESETS.join(", ")
                )
            }),
        }
    }
}

/// `--model NAME|FILE`: a built-in model by name, else a model file (TOML).
pub(crate) fn model_from_flag(name_or_path: &str) -> anyhow::Result<torqued::model::ArmModel> {
    use anyhow::Context;
    if let Some(m) = torqued::model::ArmModel::preset(name_or_path) {
        return Ok(m);
    }
    let path = std::path::Path::new(name_or_path);
    anyhow::ensure!(
        path.exists(),
        "--model: '{name_or_path}' is neither a built-in model ({}) nor a file",
        torqued::model::ArmModel::PRESETS.join(", ")
    );
    torqued::model_file::load(path).context("--model")
}

/// A bearer token from a file: its first line (a token on the command line shows in `ps`).
pub(crate) fn read_token_file(path: &std::path::Path) -> anyhow::Result<String> {
    use anyhow::Context;
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("--token-file {}", path.display()))?;
    let token = text.lines().next().unwrap_or("").trim().to_string();
    anyhow::ensure!(
        !token.is_empty(),
        "--token-file {}: empty (the first line is the token)",
        path.display()
    );
    Ok(token)
}
