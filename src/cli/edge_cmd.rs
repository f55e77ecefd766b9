//! `torqued edge`: the edge agent (`run`), its operator's commands (`status`, `arm`, `stop`),
//! and the bus tools (`bus-load`, `check`, `bus-hub`).

use anyhow::{bail, Result};
use torqued::canopen::busload::{frame_bits, Verdict};
use torqued::edge::config::EdgeConfig;
use torqued::epos4::cst::{self, Feedback};

#[derive(clap::Subcommand, Debug)]
pub enum EdgeCommand {
    /// Run the agent: bring the drives up, attach a session on the server, cycle. Disarmed
    /// (no torque) until `torqued edge arm`. Stops every drive on Ctrl-C / SIGTERM.
    Run {
        #[arg(long, env = "TORQUED_EDGE_CONFIG")]
        config: std::path::PathBuf,
        /// Log format on stderr.
        #[arg(long, value_enum, default_value = "text", env = "TORQUED_LOG_FORMAT")]
        log_format: torqued::server::config::LogFormat,
        /// Log filter (tracing-subscriber EnvFilter syntax).
        #[arg(long, default_value = "info", env = "TORQUED_LOG")]
        log: String,
        /// Run the agent's threads on these cores only (comma-separated, as `taskset -c`; the
        /// cycle thread then pins itself to `[agent] cpu_core` if set). Beside the server, give
        /// both the same core: docs/operations.md, *Real-time tuning*. [default: every core]
        #[arg(long, env = "TORQUED_CPUS", value_delimiter = ',')]
        cpus: Vec<usize>,
    },
    /// Print a running agent's status (JSON).
    Status {
        /// The agent's control endpoint ([agent] control_listen).
        #[arg(long, default_value = "127.0.0.1:9310")]
        agent: String,
    },
    /// Ask a running agent to arm: enable every drive and apply the server's torques. Needs
    /// the agent's operator token: from --token-file, else the agent's config
    /// ([agent] operator_token_file), else the file the agent made for its port.
    Arm {
        #[arg(long, default_value = "127.0.0.1:9310")]
        agent: String,
        /// The operator token's file.
        #[arg(long, env = "TORQUED_OPERATOR_TOKEN_FILE")]
        token_file: Option<std::path::PathBuf>,
        /// Read `[agent] operator_token_file` from this edge config.
        #[arg(long, conflicts_with = "token_file")]
        config: Option<std::path::PathBuf>,
    },
    /// Quick-stop a running agent's drives now.
    Stop {
        #[arg(long, default_value = "127.0.0.1:9310")]
        agent: String,
    },
    /// Worst-case CAN bus load of the cyclic exchange (SYNC, one RPDO and the TPDOs per drive).
    BusLoad(BusLoadArgs),
    /// A user-space CAN bus: relays slcan frames between TCP clients (the agent, simulated
    /// drives, python-can's `slcan` on `socket://HOST:PORT`). Runs until killed.
    BusHub {
        #[arg(long, default_value = "127.0.0.1:7000")]
        listen: std::net::SocketAddr,
    },
    /// Check an edge config file (`examples/edge-epos4.toml`) and print what it sets up.
    Check {
        #[arg(long)]
        config: std::path::PathBuf,
    },
}

#[derive(clap::Args, Debug)]
pub struct BusLoadArgs {
    /// Take drives, rate, bit rate and feedback from an edge config file instead.
    #[arg(long, conflicts_with_all = ["drives", "rate", "bitrate", "feedback"])]
    config: Option<std::path::PathBuf>,
    /// Drives on the bus.
    #[arg(long, default_value_t = 4)]
    drives: usize,
    /// Cycles per second (SYNC rate).
    #[arg(long, default_value_t = 1000.0)]
    rate: f64,
    /// Bus bit rate, bit/s.
    #[arg(long, default_value_t = 1_000_000.0)]
    bitrate: f64,
    /// What each drive reports per cycle.
    #[arg(long, value_enum, default_value = "full")]
    feedback: FeedbackArg,
    /// Print exactly one JSON object.
    #[arg(long)]
    json: bool,
}

/// `--feedback` on the command line (the protocol crate knows nothing of clap).
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum FeedbackArg {
    Minimal,
    Full,
}

impl From<FeedbackArg> for Feedback {
    fn from(f: FeedbackArg) -> Self {
        match f {
            FeedbackArg::Minimal => Feedback::Minimal,
            FeedbackArg::Full => Feedback::Full,
        }
    }
}

pub fn run(cmd: &EdgeCommand) -> Result<()> {
    match cmd {
        EdgeCommand::BusLoad(args) => match &args.config {
            Some(path) => {
                let c = EdgeConfig::load(path)?;
                let from_file = BusLoadArgs {
                    config: None,
                    drives: c.joints.len(),
                    rate: c.cycle_hz,
                    bitrate: f64::from(c.bitrate),
                    feedback: match c.feedback {
                        Feedback::Minimal => FeedbackArg::Minimal,
                        Feedback::Full => FeedbackArg::Full,
                    },
                    json: args.json,
                };
                bus_load(&from_file)
            }
            None => bus_load(args),
        },
        EdgeCommand::Check { config } => check(config),
        EdgeCommand::Run {
            config,
            log_format,
            log,
            cpus,
        } => run_agent(config, *log_format, log, cpus),
        EdgeCommand::Status { agent } => operator(agent, "GET", "/status"),
        EdgeCommand::Arm {
            agent,
            token_file,
            config,
        } => arm(agent, token_file.as_deref(), config.as_deref()),
        EdgeCommand::Stop { agent } => operator(agent, "POST", "/stop"),
        EdgeCommand::BusHub { listen } => {
            use anyhow::Context;
            let listener = std::net::TcpListener::bind(listen)
                .with_context(|| format!("--listen {listen}: cannot bind"))?;
            let hub = torqued::edge::bus::hub::Hub::start(listener).context("starting the hub")?;
            // One line on stdout with the address, as `torqued serve` prints.
            println!("torqued edge bus-hub: listening on {}", hub.addr());
            loop {
                std::thread::park();
            }
        }
    }
}

fn check(path: &std::path::Path) -> Result<()> {
    let c = EdgeConfig::load(path)?;
    let load = c.bus_load();
    println!(
        "{}: ok — agent {} at {} Hz ({} ms), {} joints, {:?} on {} bit/s, {:.1} % bus load{}",
        path.display(),
        c.agent_node,
        c.cycle_hz,
        c.cycle_ms,
        c.joints.len(),
        c.transport,
        c.bitrate,
        100.0 * load.fraction(c.cycle_hz, f64::from(c.bitrate)),
        if load.verdict(c.cycle_hz, f64::from(c.bitrate)) == Verdict::Warn {
            " (warning: above 60 %)"
        } else {
            ""
        }
    );
    for (j, joint) in c.joints.iter().enumerate() {
        let u = &joint.units;
        println!(
            "  joint {j}: {}, gear {} (η {}), {} increments/turn, direction {:+}, ±{} N·m, 1 ‰ = {:.4} N·m",
            joint.node,
            u.gear_ratio,
            u.gearbox_efficiency,
            u.increments_per_motor_turn,
            u.direction,
            u.torque_limit_nm,
            u.per_mille_to_torque_nm(1).abs()
        );
        println!(
            "    envelope ±{:.2} N·m vs the drive: rated {:.2} N·m, peak {:.2} N·m at the joint \
             ({:.0} % of peak, {:.2}× rated); output current limit 0x3001.02 = {:.3} × nominal current",
            u.torque_limit_nm,
            joint.rated_joint_torque_nm(),
            joint.deliverable_torque_nm(),
            100.0 * u.torque_limit_nm / joint.deliverable_torque_nm(),
            u.torque_limit_nm / joint.rated_joint_torque_nm(),
            joint.current_limit_ratio(),
        );
        let ends = match joint.stop {
            torqued::edge::config::StopPolicy::Disable => format!(
                "quick stop ramp, then Switch on disabled (agent sends Disable voltage by {:.2} s)",
                joint.powered_stop_s()
            ),
            torqued::edge::config::StopPolicy::Hold { hold_s } => format!(
                "quick stop ramp, powered in Quick stop active for {hold_s} s, then Disable voltage"
            ),
        };
        let setup = joint.drive_setup(&c.setup);
        println!(
            "    stop = \"{}\": {ends}; 0x605A = {}, 0x605E = {}, 0x6085 = {} rpm/s \
             ({} rad/s² at the joint), 0x6007 = {}",
            joint.stop.name(),
            setup.quick_stop_option.code(),
            setup.fault_reaction.code(),
            setup.quick_stop_deceleration_rpm_s,
            joint.stop_deceleration_rad_s2,
            setup.abort_connection(),
        );
    }
    Ok(())
}

fn run_agent(
    path: &std::path::Path,
    log_format: torqued::server::config::LogFormat,
    log: &str,
    cpus: &[usize],
) -> Result<()> {
    use anyhow::Context;
    let c = EdgeConfig::load(path)?;
    super::serve_cmd::init_logging(log_format, log)?;
    // Before any thread starts, so that all of them inherit it.
    super::serve_cmd::pin_process(cpus)?;
    let load = c.bus_load();
    if load.verdict(c.cycle_hz, f64::from(c.bitrate)) == Verdict::Warn {
        tracing::warn!(
            load_percent = 100.0 * load.fraction(c.cycle_hz, f64::from(c.bitrate)),
            "bus load above 60 %: little room for SDO, EMCY and retransmissions"
        );
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let drives = c.joints.len();
    let transport = format!("{:?}", c.transport);
    rt.block_on(torqued::edge::run(
        c,
        super::serve_cmd::shutdown_signal(),
        |addr| {
            // One line on stdout, as `torqued serve` prints, for scripts and tests.
            println!(
                "torqued edge: {drives} drives ready on {transport}, control endpoint on {addr}"
            );
        },
    ))
    .with_context(|| format!("{}", path.display()))?;
    Ok(())
}

/// `torqued edge arm`: the operator token from the same place the agent has it.
fn arm(
    agent: &str,
    token_file: Option<&std::path::Path>,
    config: Option<&std::path::Path>,
) -> Result<()> {
    use anyhow::Context;
    use torqued::edge::operator_auth::{default_token_path, OperatorToken};
    let path = match (token_file, config) {
        (Some(f), _) => f.to_path_buf(),
        (None, Some(c)) => match EdgeConfig::load(c)?.operator_token_file {
            Some(f) => f,
            None => bail!(
                "{}: has no [agent] operator_token_file: the agent made a token of its own; \
                 leave out --config",
                c.display()
            ),
        },
        (None, None) => {
            let addr: std::net::SocketAddr = agent
                .parse()
                .with_context(|| format!("--agent '{agent}': want HOST:PORT"))?;
            default_token_path(addr.port())
        }
    };
    let token = OperatorToken::read(&path).context(
        "the operator token (give --token-file, or --config with the agent's edge config)",
    )?;
    operator_with(agent, "POST", "/arm", Some(token.as_str()))
}

/// One request to a running agent's endpoint; prints the body.
fn operator(agent: &str, method: &str, path: &str) -> Result<()> {
    operator_with(agent, method, path, None)
}

fn operator_with(agent: &str, method: &str, path: &str, token: Option<&str>) -> Result<()> {
    use anyhow::Context;
    let (status, body) = torqued::edge::operator::request(agent, method, path, token)
        .with_context(|| format!("--agent {agent}: is `torqued edge run` running there?"))?;
    if !status.contains(" 200 ") {
        bail!("{agent}{path}: {status}: {}", body.trim());
    }
    println!("{}", body.trim());
    Ok(())
}

fn bus_load(a: &BusLoadArgs) -> Result<()> {
    if a.drives == 0 || a.drives > 127 {
        bail!("--drives: must be in 1..=127, got {}", a.drives);
    }
    if !(a.rate.is_finite() && a.rate > 0.0 && a.rate <= 10_000.0) {
        bail!("--rate: must be in (0, 10000] Hz, got {}", a.rate);
    }
    if !(a.bitrate.is_finite() && a.bitrate >= 10_000.0 && a.bitrate <= 1_000_000.0) {
        bail!(
            "--bitrate: classic CAN runs at 10 kbit/s to 1 Mbit/s, got {}",
            a.bitrate
        );
    }
    let load = cst::cycle_load(a.drives, a.feedback.into());
    let fraction = load.fraction(a.rate, a.bitrate);
    let verdict = load.verdict(a.rate, a.bitrate);
    let verdict_name = match verdict {
        Verdict::Ok => "ok",
        Verdict::Warn => "warn",
        Verdict::Refuse => "refuse",
    };
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "bits_per_cycle": load.bits_per_cycle(),
                "load_percent": 100.0 * fraction,
                "verdict": verdict_name,
            })
        );
        return Ok(());
    }
    for (what, bytes) in &load.frames {
        println!("{:>4} bits  {what} ({bytes} bytes)", frame_bits(*bytes));
    }
    println!(
        "{} bits per cycle (worst case, with bit stuffing) × {} Hz = {:.1} % of {} bit/s",
        load.bits_per_cycle(),
        a.rate,
        100.0 * fraction,
        a.bitrate
    );
    match verdict {
        Verdict::Ok => println!("fits (≤ 60 %)"),
        Verdict::Warn => {
            println!("warning: above 60 %: little room for SDO, EMCY and retransmissions")
        }
        Verdict::Refuse => println!(
            "too much: above 80 %, the agent will refuse it; lower the rate, use --feedback \
             minimal, or split the drives over two buses"
        ),
    }
    Ok(())
}
