//! `torqued edge`: the edge agent's commands. Only `bus-load` exists yet; the agent itself
//! (issue 5) is not built.

use anyhow::{bail, Result};
use torqued::canopen::busload::{frame_bits, CycleLoad, Feedback, Verdict};

#[derive(clap::Subcommand, Debug)]
pub enum EdgeCommand {
    /// Worst-case CAN bus load of the cyclic exchange (SYNC, one RPDO and the TPDOs per drive).
    BusLoad(BusLoadArgs),
}

#[derive(clap::Args, Debug)]
pub struct BusLoadArgs {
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
        EdgeCommand::BusLoad(args) => bus_load(args),
    }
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
