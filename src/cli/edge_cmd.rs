//! `torqued edge`: the edge agent's commands. `bus-load`, `check` and `bus-hub` exist; the agent
//! itself (issue 5) is not built.

use anyhow::{bail, Result};
use torqued::canopen::busload::{frame_bits, CycleLoad, Feedback, Verdict};
use torqued::edge_config::EdgeConfig;

#[derive(clap::Subcommand, Debug)]
pub enum EdgeCommand {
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
    feedback: Feedback,
    /// Print exactly one JSON object.
    #[arg(long)]
    json: bool,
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
                    feedback: c.feedback,
                    json: args.json,
                };
                bus_load(&from_file)
            }
            None => bus_load(args),
        },
        EdgeCommand::Check { config } => check(config),
        EdgeCommand::BusHub { listen } => {
            use anyhow::Context;
            let listener = std::net::TcpListener::bind(listen)
                .with_context(|| format!("--listen {listen}: cannot bind"))?;
            let hub = torqued::bus_hub::Hub::start(listener).context("starting the hub")?;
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
    }
    println!("  the agent that runs this config is not built yet (issue 5)");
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
    let load = CycleLoad::new(a.drives, a.feedback);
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
