//! What a load run measured: latency percentiles, per-phase counts, the JSON report and its
//! printed form.

use std::time::Duration;

use hdrhistogram::Histogram;

/// A latency summary, microseconds.
#[derive(serde::Serialize, Debug, Clone, Copy)]
pub(super) struct Percentiles {
    pub(super) p50: f64,
    pub(super) p90: f64,
    pub(super) p99: f64,
    pub(super) p999: f64,
    pub(super) max: f64,
}

impl Percentiles {
    pub(super) fn of(h: &Histogram<u64>) -> Self {
        let us = |ns: u64| ns as f64 / 1e3;
        Self {
            p50: us(h.value_at_quantile(0.50)),
            p90: us(h.value_at_quantile(0.90)),
            p99: us(h.value_at_quantile(0.99)),
            p999: us(h.value_at_quantile(0.999)),
            max: us(h.max()),
        }
    }
}

/// One phase's counts, summed over its streams.
pub(super) struct Phase {
    pub(super) rtt: Histogram<u64>,
    pub(super) sent: u64,
    pub(super) received: u64,
    pub(super) late: u64,
    pub(super) reordered: u64,
    pub(super) rejected: u64,
    pub(super) elapsed: Duration,
    pub(super) server_cpu_s: Option<f64>,
    pub(super) own_cpu_s: Option<f64>,
}

impl Phase {
    pub(super) fn empty() -> Self {
        Self {
            rtt: histogram(),
            sent: 0,
            received: 0,
            late: 0,
            reordered: 0,
            rejected: 0,
            elapsed: Duration::ZERO,
            server_cpu_s: None,
            own_cpu_s: None,
        }
    }

    pub(super) fn percent(&self, cpu_s: Option<f64>) -> Option<f64> {
        cpu_s.map(|s| 100.0 * s / self.elapsed.as_secs_f64())
    }

    /// The server's CPU time per answered sample, µs.
    pub(super) fn server_us_per_sample(&self) -> Option<f64> {
        let answered = self.received + self.rejected;
        self.server_cpu_s
            .filter(|_| answered > 0)
            .map(|s| 1e6 * s / answered as f64)
    }

    /// Adds one stream's results (it was sent `n` samples).
    pub(super) fn add(&mut self, r: &super::streams::StreamResult, n: u64) -> anyhow::Result<()> {
        self.rtt
            .add(&r.rtt)
            .map_err(|e| anyhow::anyhow!("merging histograms: {e}"))?;
        self.sent += n;
        self.received += r.received;
        self.late += r.late;
        self.reordered += r.reordered;
        self.rejected += r.rejected;
        Ok(())
    }

    /// Adds another slice of the same phase (the interleaved run: a b c a b c …) to the first.
    pub(super) fn merge(&mut self, o: &Phase) -> anyhow::Result<()> {
        self.rtt
            .add(&o.rtt)
            .map_err(|e| anyhow::anyhow!("merging histograms: {e}"))?;
        self.sent += o.sent;
        self.received += o.received;
        self.late += o.late;
        self.reordered += o.reordered;
        self.rejected += o.rejected;
        self.elapsed += o.elapsed;
        // A slice without a figure makes the total unknown.
        let sum = |a: Option<f64>, b: Option<f64>| a.zip(b).map(|(a, b)| a + b);
        self.server_cpu_s = sum(self.server_cpu_s, o.server_cpu_s);
        self.own_cpu_s = sum(self.own_cpu_s, o.own_cpu_s);
        Ok(())
    }
}

/// Ratios of the three round trips measured in the same interleaved run.
#[derive(serde::Serialize, Debug, Clone, Copy)]
pub(super) struct Ratios {
    pub(super) control_over_echo_p50: f64,
    pub(super) echo_over_tcp_p50: f64,
    pub(super) control_over_tcp_p50: f64,
    pub(super) control_over_echo_p99: f64,
    pub(super) echo_over_tcp_p99: f64,
    pub(super) control_over_tcp_p99: f64,
}

impl Ratios {
    pub(super) fn of(tcp: &Percentiles, echo: &Percentiles, control: &Percentiles) -> Self {
        Self {
            control_over_echo_p50: control.p50 / echo.p50,
            echo_over_tcp_p50: echo.p50 / tcp.p50,
            control_over_tcp_p50: control.p50 / tcp.p50,
            control_over_echo_p99: control.p99 / echo.p99,
            echo_over_tcp_p99: echo.p99 / tcp.p99,
            control_over_tcp_p99: control.p99 / tcp.p99,
        }
    }
}

/// The same over the Unix socket (`--unix`), and the two transports against each other.
#[derive(serde::Serialize, Debug, Clone, Copy)]
pub(super) struct UnixRatios {
    pub(super) unix_control_over_unix_echo_p50: f64,
    pub(super) unix_echo_over_unix_floor_p50: f64,
    pub(super) unix_control_over_unix_floor_p50: f64,
    /// Control over the Unix socket against Control over TCP.
    pub(super) unix_control_over_control_p50: f64,
    /// The Unix-socket floor against the TCP floor.
    pub(super) unix_floor_over_tcp_p50: f64,
    pub(super) unix_control_over_unix_echo_p99: f64,
    pub(super) unix_echo_over_unix_floor_p99: f64,
    pub(super) unix_control_over_unix_floor_p99: f64,
    pub(super) unix_control_over_control_p99: f64,
    pub(super) unix_floor_over_tcp_p99: f64,
    /// The framed stream's (Control, or a framed batch with `--batch`).
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub(super) frames: Option<FramesRatios>,
}

/// The framed stream against the Unix-socket floor and against gRPC on the same socket
/// (Control, or with `--batch` a framed batch against ControlBatch).
#[derive(serde::Serialize, Debug, Clone, Copy)]
pub(super) struct FramesRatios {
    pub(super) unix_frames_over_unix_floor_p50: f64,
    pub(super) unix_frames_over_unix_control_p50: f64,
    pub(super) unix_frames_over_unix_floor_p99: f64,
    pub(super) unix_frames_over_unix_control_p99: f64,
}

impl FramesRatios {
    pub(super) fn of(floor: &Percentiles, control: &Percentiles, frames: &Percentiles) -> Self {
        Self {
            unix_frames_over_unix_floor_p50: frames.p50 / floor.p50,
            unix_frames_over_unix_control_p50: frames.p50 / control.p50,
            unix_frames_over_unix_floor_p99: frames.p99 / floor.p99,
            unix_frames_over_unix_control_p99: frames.p99 / control.p99,
        }
    }
}

/// `--unix`: the framed stream over the server's Unix socket (Control; with `--batch` a framed
/// batch per connection).
#[derive(serde::Serialize)]
pub(super) struct FramesReport {
    pub(super) unix_frames_rtt_us: Percentiles,
    pub(super) unix_frames_late: u64,
    pub(super) unix_frames_lost: u64,
    pub(super) unix_frames_reordered: u64,
    pub(super) unix_frames_rejected: u64,
    pub(super) unix_frames_sent: u64,
    pub(super) unix_frames_received: u64,
    pub(super) unix_frames_server_cpu_us_per_sample: Option<f64>,
}

impl FramesReport {
    pub(super) fn of(p: &Phase, rtt: Percentiles) -> Self {
        Self {
            unix_frames_rtt_us: rtt,
            unix_frames_late: p.late,
            unix_frames_lost: p.sent - p.received - p.rejected,
            unix_frames_reordered: p.reordered,
            unix_frames_rejected: p.rejected,
            unix_frames_sent: p.sent,
            unix_frames_received: p.received,
            unix_frames_server_cpu_us_per_sample: p.server_us_per_sample(),
        }
    }
}

impl UnixRatios {
    pub(super) fn of(
        tcp: &Percentiles,
        control: &Percentiles,
        floor: &Percentiles,
        echo: &Percentiles,
        unix_control: &Percentiles,
    ) -> Self {
        Self {
            unix_control_over_unix_echo_p50: unix_control.p50 / echo.p50,
            unix_echo_over_unix_floor_p50: echo.p50 / floor.p50,
            unix_control_over_unix_floor_p50: unix_control.p50 / floor.p50,
            unix_control_over_control_p50: unix_control.p50 / control.p50,
            unix_floor_over_tcp_p50: floor.p50 / tcp.p50,
            unix_control_over_unix_echo_p99: unix_control.p99 / echo.p99,
            unix_echo_over_unix_floor_p99: echo.p99 / floor.p99,
            unix_control_over_unix_floor_p99: unix_control.p99 / floor.p99,
            unix_control_over_control_p99: unix_control.p99 / control.p99,
            unix_floor_over_tcp_p99: floor.p99 / tcp.p99,
            frames: None,
        }
    }
}

/// `--unix`: the three phases again over Unix domain sockets, in the same interleaved run.
#[derive(serde::Serialize)]
pub(super) struct UnixReport {
    /// The raw ping-pong over a Unix socket between the same two processes' kind (the floor).
    pub(super) unix_floor_rtt_us: Percentiles,
    /// EchoStream over the server's Unix socket.
    pub(super) unix_echo_rtt_us: Percentiles,
    /// Control over the server's Unix socket.
    pub(super) unix_rtt_us: Percentiles,
    pub(super) unix_target: String,
    pub(super) unix_late: u64,
    pub(super) unix_lost: u64,
    pub(super) unix_reordered: u64,
    pub(super) unix_rejected: u64,
    pub(super) unix_sent: u64,
    pub(super) unix_received: u64,
    pub(super) unix_server_cpu_percent: Option<f64>,
    /// The server's CPU per answered sample over the Unix Control phase, µs.
    pub(super) unix_server_cpu_us_per_sample: Option<f64>,
    pub(super) unix_echo_lost: u64,
    pub(super) unix_floor_lost: u64,
    /// The framed stream (Control; with `--batch` a framed batch per connection).
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub(super) frames: Option<FramesReport>,
}

#[derive(serde::Serialize)]
pub(super) struct Report {
    pub(super) target: String,
    pub(super) sessions: usize,
    pub(super) connections: usize,
    /// `--batch`: each connection's sessions on one ControlBatch stream.
    pub(super) batch: bool,
    /// Streams per phase: one per session, or one per connection with `--batch` (the TCP floor
    /// runs as many ping-pongs).
    pub(super) streams: usize,
    pub(super) rate_hz: f64,
    pub(super) duration_s: f64,
    pub(super) rtt_us: Percentiles,
    pub(super) echo_rtt_us: Percentiles,
    /// The raw TCP ping-pong between two processes on loopback (the machine's floor).
    pub(super) tcp_rtt_us: Percentiles,
    /// The ratios, with the Unix socket's (`unix_*`) among them under `--unix`.
    pub(super) ratios: RatiosOut,
    /// How the phases were interleaved: slices of this many seconds, tcp / echo / control.
    pub(super) slice_s: f64,
    pub(super) slices: u64,
    /// rtt_us.p99 / echo_rtt_us.p99.
    pub(super) p99_ratio: f64,
    /// Control replies whose RTT exceeded one period (1 / rate).
    pub(super) late: u64,
    /// Control samples sent but never answered.
    pub(super) lost: u64,
    pub(super) reordered: u64,
    pub(super) rejected: u64,
    pub(super) sent: u64,
    pub(super) received: u64,
    /// Replies per second per session in the control phase.
    pub(super) achieved_hz: f64,
    /// The server's CPU time over the control phase, percent of one core (own server only).
    pub(super) server_cpu_percent: Option<f64>,
    /// The same over the echo phase.
    pub(super) echo_server_cpu_percent: Option<f64>,
    /// The server's CPU time over the control phase per answered sample, µs (own server only).
    pub(super) server_cpu_us_per_sample: Option<f64>,
    /// The same over the echo phase, per sample its payloads stood for.
    pub(super) echo_server_cpu_us_per_sample: Option<f64>,
    /// This load generator's own CPU time over the control phase, percent of one core.
    pub(super) loadgen_cpu_percent: Option<f64>,
    pub(super) echo_lost: u64,
    pub(super) tcp_lost: u64,
    /// Only with `--unix`: its keys sit beside the others (`unix_rtt_us`, `unix_lost`, …).
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub(super) unix: Option<UnixReport>,
}

/// `ratios` in the JSON: the TCP ones, and the Unix socket's beside them under `--unix`.
#[derive(serde::Serialize)]
pub(super) struct RatiosOut {
    #[serde(flatten)]
    pub(super) tcp: Ratios,
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub(super) unix: Option<UnixRatios>,
}

pub(super) fn histogram() -> Histogram<u64> {
    // 1 ns .. 60 s at 3 significant digits.
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid bounds")
}

pub(super) fn print_report(r: &Report) {
    let row = |name: &str, p: &Percentiles| {
        println!(
            "{name:<8} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
            p.p50, p.p90, p.p99, p.p999, p.max
        )
    };
    println!(
        "RTT (µs)       p50       p90       p99     p99.9       max   ({} interleaved slices of {} s: tcp, echo, control{})",
        r.slices,
        r.slice_s,
        match &r.unix {
            Some(u) if u.frames.is_some() => ", u-floor, u-echo, u-ctl, u-frames",
            Some(_) => ", u-floor, u-echo, u-ctl",
            None => "",
        }
    );
    row("control", &r.rtt_us);
    row("echo", &r.echo_rtt_us);
    row("tcp", &r.tcp_rtt_us);
    if let Some(u) = &r.unix {
        row("u-ctl", &u.unix_rtt_us);
        row("u-echo", &u.unix_echo_rtt_us);
        row("u-floor", &u.unix_floor_rtt_us);
        if let Some(f) = &u.frames {
            row("u-frames", &f.unix_frames_rtt_us);
        }
    }
    let q = &r.ratios.tcp;
    println!(
        "ratios p50: control/echo {:.2}, echo/tcp {:.2}, control/tcp {:.2};  p99: control/echo {:.2}, echo/tcp {:.2}, control/tcp {:.2}",
        q.control_over_echo_p50, q.echo_over_tcp_p50, q.control_over_tcp_p50,
        q.control_over_echo_p99, q.echo_over_tcp_p99, q.control_over_tcp_p99
    );
    if let Some(u) = &r.ratios.unix {
        println!(
            "unix ratios p50: u-ctl/u-echo {:.2}, u-echo/u-floor {:.2}, u-ctl/u-floor {:.2}, u-ctl/control {:.2};  p99: u-ctl/u-echo {:.2}, u-echo/u-floor {:.2}, u-ctl/u-floor {:.2}, u-ctl/control {:.2}",
            u.unix_control_over_unix_echo_p50, u.unix_echo_over_unix_floor_p50,
            u.unix_control_over_unix_floor_p50, u.unix_control_over_control_p50,
            u.unix_control_over_unix_echo_p99, u.unix_echo_over_unix_floor_p99,
            u.unix_control_over_unix_floor_p99, u.unix_control_over_control_p99
        );
        if let Some(f) = &u.frames {
            println!(
                "framed ratios p50: u-frames/u-floor {:.2}, u-frames/u-ctl {:.2};  p99: u-frames/u-floor {:.2}, u-frames/u-ctl {:.2}",
                f.unix_frames_over_unix_floor_p50, f.unix_frames_over_unix_control_p50,
                f.unix_frames_over_unix_floor_p99, f.unix_frames_over_unix_control_p99
            );
        }
    }
    println!(
        "late (RTT > {:.0} µs): {} of {}   lost: {}   reordered: {}   rejected: {}",
        1e6 / r.rate_hz,
        r.late,
        r.sent,
        r.lost,
        r.reordered,
        r.rejected
    );
    if let Some(u) = &r.unix {
        println!(
            "unix: late {} of {}   lost: {}   reordered: {}   rejected: {}   (echo lost {}, floor lost {})",
            u.unix_late,
            u.unix_sent,
            u.unix_lost,
            u.unix_reordered,
            u.unix_rejected,
            u.unix_echo_lost,
            u.unix_floor_lost
        );
        if let Some(f) = &u.frames {
            println!(
                "unix frames: late {} of {}   lost: {}   reordered: {}   rejected: {}   server CPU per sample {}",
                f.unix_frames_late,
                f.unix_frames_sent,
                f.unix_frames_lost,
                f.unix_frames_reordered,
                f.unix_frames_rejected,
                f.unix_frames_server_cpu_us_per_sample
                    .map_or("not measured".to_string(), |c| format!("{c:.2} µs"))
            );
        }
    }
    println!("achieved: {:.1} Hz per session", r.achieved_hz);
    let pct = |c: Option<f64>| c.map_or("not measured".to_string(), |c| format!("{c:.1} %"));
    println!(
        "CPU, % of one core: server {} (echo phase {}), loadgen {}",
        pct(r.server_cpu_percent),
        pct(r.echo_server_cpu_percent),
        pct(r.loadgen_cpu_percent)
    );
    let us = |c: Option<f64>| c.map_or("not measured".to_string(), |c| format!("{c:.2} µs"));
    println!(
        "server CPU per sample: control {} (echo phase {}){}",
        us(r.server_cpu_us_per_sample),
        us(r.echo_server_cpu_us_per_sample),
        if r.batch {
            format!(
                ", {} sessions on {} ControlBatch stream(s)",
                r.sessions, r.streams
            )
        } else {
            String::new()
        }
    );
}
