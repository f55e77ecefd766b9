//! `torqued loadgen`: N sessions driven with paced state samples; round-trip latency, late and
//! lost replies, achieved rate, server CPU, and in the same run the same load on EchoStream (the
//! transport's floor, no controller), so the controller's share shows as a ratio.
//!
//! Without `--target` it starts its own `torqued serve` child on an ephemeral loopback port (a
//! separate process: in-process, the two would share one runtime and measure each other).
//!
//! One pacing thread ticks every stream on an absolute schedule (see [`pace`]); stream i of N is
//! offset by i/N of a period, so the load is spread over the period as independent arms would
//! spread it. Each stream has a sender task, which sends a sample per tick and logs its send
//! time, and a reader, which takes the RTT of each reply against the send time of its seq.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use hdrhistogram::Histogram;
use prost::Message;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use torqued::client::{preset_request, Client, ClientConfig, ClientTls};
use torqued::wire::proto::v1 as pb;

#[derive(clap::Args, Debug)]
pub struct LoadgenArgs {
    /// Concurrent sessions, one Control stream each.
    #[arg(long, default_value_t = 1)]
    sessions: usize,
    /// State samples per second per session.
    #[arg(long, default_value_t = 1000.0)]
    rate: f64,
    /// HTTP/2 connections the sessions share, round-robin [default: one per session, as separate
    /// edge agents would have].
    #[arg(long)]
    connections: Option<usize>,
    /// Seconds of load per phase (the echo phase, then the control phase).
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// A running server (`http://HOST:PORT` or `https://…` with --ca); default: start one.
    #[arg(long)]
    target: Option<String>,
    /// Bearer token for --target.
    #[arg(long, env = "TORQUED_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// CA certificate (PEM) that signed the server's, for an https --target.
    #[arg(long, requires = "target")]
    ca: Option<std::path::PathBuf>,
    /// Server name to check the certificate against [default: the target's host].
    #[arg(long, requires = "ca")]
    domain: Option<String>,
    /// Print exactly one JSON object.
    #[arg(long)]
    json: bool,
}

/// A latency summary, microseconds.
#[derive(serde::Serialize, Debug, Clone, Copy)]
struct Percentiles {
    p50: f64,
    p90: f64,
    p99: f64,
    p999: f64,
    max: f64,
}

impl Percentiles {
    fn of(h: &Histogram<u64>) -> Self {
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
struct Phase {
    rtt: Histogram<u64>,
    sent: u64,
    received: u64,
    late: u64,
    reordered: u64,
    rejected: u64,
    elapsed: Duration,
    server_cpu_s: Option<f64>,
    own_cpu_s: Option<f64>,
}

impl Phase {
    fn percent(&self, cpu_s: Option<f64>) -> Option<f64> {
        cpu_s.map(|s| 100.0 * s / self.elapsed.as_secs_f64())
    }
}

#[derive(serde::Serialize)]
struct Report {
    target: String,
    sessions: usize,
    connections: usize,
    rate_hz: f64,
    duration_s: f64,
    rtt_us: Percentiles,
    echo_rtt_us: Percentiles,
    /// rtt_us.p99 / echo_rtt_us.p99.
    p99_ratio: f64,
    /// Control replies whose RTT exceeded one period (1 / rate).
    late: u64,
    /// Control samples sent but never answered.
    lost: u64,
    reordered: u64,
    rejected: u64,
    sent: u64,
    received: u64,
    /// Replies per second per session in the control phase.
    achieved_hz: f64,
    /// The server's CPU time over the control phase, percent of one core (own server only).
    server_cpu_percent: Option<f64>,
    /// The same over the echo phase.
    echo_server_cpu_percent: Option<f64>,
    /// This load generator's own CPU time over the control phase, percent of one core.
    loadgen_cpu_percent: Option<f64>,
    echo_lost: u64,
}

fn histogram() -> Histogram<u64> {
    // 1 ns .. 60 s at 3 significant digits.
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid bounds")
}

/// The server child: killed (SIGTERM, then SIGKILL) when dropped.
struct ServerChild {
    child: Child,
    addr: String,
}

impl ServerChild {
    fn start(sessions: usize) -> Result<Self> {
        let exe = std::env::current_exe().context("locating the torqued binary")?;
        let mut child = Command::new(exe)
            .args(["serve", "--listen", "127.0.0.1:0", "--log", "warn"])
            .args(["--max-sessions", &sessions.max(1).to_string()])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("starting `torqued serve`")?;
        let stdout = child.stdout.take().context("the server's stdout")?;
        let mut line = String::new();
        BufReader::new(stdout)
            .read_line(&mut line)
            .context("reading the server's address")?;
        let Some(addr) = line.trim().strip_prefix("torqued serve: listening on ") else {
            let _ = child.kill();
            bail!(
                "the server printed '{}' instead of its address",
                line.trim()
            );
        };
        Ok(Self {
            addr: addr.to_string(),
            child,
        })
    }

    /// User + system CPU seconds of the server so far.
    fn cpu_s(&self) -> Option<f64> {
        cpu_s_of(&self.child.id().to_string())
    }
}

/// User + system CPU seconds of a process so far (Linux /proc; `None` elsewhere).
fn cpu_s_of(pid: &str) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name, which is in parentheses and may contain spaces.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / clock_ticks_per_s())
}

impl Drop for ServerChild {
    fn drop(&mut self) {
        let pid = self.child.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        for _ in 0..200 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn clock_ticks_per_s() -> f64 {
    Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(100.0)
}

/// The sample sent at step k: the benchmark sinusoid with a small tracking error.
fn sample(k: u64, period_s: f64) -> (f64, [f64; 4], [f64; 4]) {
    let t = k as f64 * period_s;
    let w = 2.0 * std::f64::consts::PI * 0.25;
    let amp = [0.5, 0.4, 0.6, 0.8];
    let q = std::array::from_fn(|j| amp[j] * (w * t).sin() + 0.01 * (3.0 * t + j as f64).sin());
    let qd = std::array::from_fn(|j| amp[j] * w * (w * t).cos());
    (t, q, qd)
}

/// Send times of one stream, nanoseconds since the phase's start (0 = not sent).
fn send_log(n: u64) -> Arc<Vec<AtomicU64>> {
    Arc::new((0..n).map(|_| AtomicU64::new(0)).collect())
}

struct StreamResult {
    rtt: Histogram<u64>,
    received: u64,
    late: u64,
    reordered: u64,
    rejected: u64,
}

/// A stream of answers: `(seq, accepted)`, `None` at its end.
trait Replies {
    async fn next_reply(&mut self) -> Result<Option<(u64, bool)>, tonic::Status>;
}

struct ControlReplies(tonic::Streaming<pb::ControlResponse>);

impl Replies for ControlReplies {
    async fn next_reply(&mut self) -> Result<Option<(u64, bool)>, tonic::Status> {
        loop {
            match self.0.message().await?.and_then(|m| m.msg) {
                None => return Ok(None),
                Some(pb::control_response::Msg::Torque(t)) => return Ok(Some((t.seq, true))),
                Some(pb::control_response::Msg::Event(e))
                    if e.kind == pb::EventKind::SampleRejected as i32 =>
                {
                    return Ok(Some((e.seq, false)))
                }
                Some(_) => continue,
            }
        }
    }
}

struct EchoReplies(tonic::Streaming<pb::EchoResponse>);

impl Replies for EchoReplies {
    async fn next_reply(&mut self) -> Result<Option<(u64, bool)>, tonic::Status> {
        Ok(self.0.message().await?.map(|m| (seq_of(&m.payload), true)))
    }
}

/// The seq an echo payload carries in its first 8 bytes.
fn seq_of(payload: &[u8]) -> u64 {
    let mut seq = [0u8; 8];
    let len = payload.len().min(8);
    seq[..len].copy_from_slice(&payload[..len]);
    u64::from_le_bytes(seq)
}

/// Reads replies until `n` answers arrived or the stream went quiet for 2 s after the last send.
async fn read_replies(
    replies: &mut impl Replies,
    n: u64,
    sent_at: &[AtomicU64],
    start: Instant,
    period: Duration,
    done_sending: &tokio::sync::Notify,
) -> Result<StreamResult> {
    let mut r = StreamResult {
        rtt: histogram(),
        received: 0,
        late: 0,
        reordered: 0,
        rejected: 0,
    };
    let mut expected = 0u64;
    let mut sending = true;
    while r.received + r.rejected < n {
        let reply = if sending {
            tokio::select! {
                m = replies.next_reply() => m,
                _ = done_sending.notified() => { sending = false; continue; }
            }
        } else {
            match tokio::time::timeout(Duration::from_secs(2), replies.next_reply()).await {
                Ok(m) => m,
                Err(_) => break,
            }
        };
        let Some((seq, accepted)) = reply? else { break };
        let now = start.elapsed().as_nanos() as u64;
        let Some(t0) = sent_at.get(seq as usize).map(|a| a.load(Ordering::Acquire)) else {
            bail!("the server answered seq {seq}, which was never sent");
        };
        if seq != expected {
            r.reordered += 1;
        }
        expected = seq + 1;
        if !accepted {
            r.rejected += 1;
            continue;
        }
        let rtt = now.saturating_sub(t0).max(1);
        r.rtt.record(rtt).context("recording an RTT")?;
        if rtt > period.as_nanos() as u64 {
            r.late += 1;
        }
        r.received += 1;
    }
    Ok(r)
}

/// Sends the ticks of every stream from one thread: tick k of stream i of m is due at
/// t0 + (k + i/m)·period (an absolute schedule: a late wake-up does not lower the rate). A thread
/// with `std::thread::sleep` paces to tens of microseconds; tokio's timer has 1 ms ticks, which
/// would send every stream's sample in one burst per millisecond.
fn pace(t0: Instant, period: Duration, n: u64, ticks: Vec<mpsc::UnboundedSender<u64>>) {
    let m = ticks.len() as f64;
    for k in 0..n {
        for (i, tx) in ticks.iter().enumerate() {
            let due = t0 + period.mul_f64(k as f64 + i as f64 / m);
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
            let _ = tx.send(k);
        }
    }
}

/// What a stream task is given: its ticks, the phase's clock, and the barrier at which every
/// stream is ready before the pacing starts.
struct StreamCtx {
    n: u64,
    epoch: Instant,
    period: Duration,
    ticks: mpsc::UnboundedReceiver<u64>,
    ready: Arc<tokio::sync::Barrier>,
}

/// Logs the send time of tick k: nanoseconds since the epoch (0 means never sent).
fn log_send(sent_at: &[AtomicU64], k: u64, epoch: Instant) {
    sent_at[k as usize].store(epoch.elapsed().as_nanos().max(1) as u64, Ordering::Release);
}

async fn control_stream(mut client: Client, ctx: StreamCtx) -> Result<StreamResult> {
    let StreamCtx {
        n,
        epoch,
        period,
        mut ticks,
        ready,
    } = ctx;
    let opened = async {
        let mut req = preset_request("paper-sim");
        req.control_period_s = period.as_secs_f64();
        let id = client
            .create_session(req)
            .await
            .context("CreateSession")?
            .session
            .context("CreateSession returned no session")?
            .id;
        let stream = client.open(&id).await.context("opening Control")?;
        anyhow::Ok((id, stream))
    }
    .await;
    // Every stream passes the barrier, ready or not, so that a failure cannot hang the others.
    ready.wait().await;
    let (id, stream) = opened?;
    let (sender, inbound) = stream.split();
    let sent_at = send_log(n);
    let done = Arc::new(tokio::sync::Notify::new());
    let (log, notify) = (sent_at.clone(), done.clone());
    let period_s = period.as_secs_f64();
    let sending = tokio::spawn(async move {
        while let Some(k) = ticks.recv().await {
            let (t, q, qd) = sample(k, period_s);
            log_send(&log, k, epoch);
            if sender.send_state(k, t, &q, &qd).await.is_err() {
                break;
            }
        }
        notify.notify_one();
        sender
    });
    let result = read_replies(
        &mut ControlReplies(inbound),
        n,
        &sent_at,
        epoch,
        period,
        &done,
    )
    .await;
    let sender = sending.await.context("the sender task")?;
    drop(sender);
    let _ = client.close_session(&id).await;
    result
}

async fn echo_stream(mut client: Client, ctx: StreamCtx) -> Result<StreamResult> {
    let StreamCtx {
        n,
        epoch,
        period,
        mut ticks,
        ready,
    } = ctx;
    // The same bytes a state sample takes on the wire.
    let (t, q, qd) = sample(1, period.as_secs_f64());
    let payload = pb::ControlRequest {
        msg: Some(pb::control_request::Msg::State(pb::StateSample {
            seq: 1,
            t_s: t,
            q_rad: q.to_vec(),
            qd_rad_s: qd.to_vec(),
        })),
    }
    .encode_to_vec();
    let (tx, rx) = mpsc::channel::<pb::EchoRequest>(256);
    let opened = client
        .raw()
        .echo_stream(ReceiverStream::new(rx))
        .await
        .context("opening EchoStream");
    ready.wait().await;
    let inbound = opened?.into_inner();
    let sent_at = send_log(n);
    let done = Arc::new(tokio::sync::Notify::new());
    let (log, notify) = (sent_at.clone(), done.clone());
    let sending = tokio::spawn(async move {
        while let Some(k) = ticks.recv().await {
            log_send(&log, k, epoch);
            // The seq rides in the first 8 bytes (an encoded sample is longer than that).
            let mut p = payload.clone();
            p[..8].copy_from_slice(&k.to_le_bytes());
            if tx.send(pb::EchoRequest { payload: p }).await.is_err() {
                break;
            }
        }
        notify.notify_one();
        tx
    });
    let result = read_replies(&mut EchoReplies(inbound), n, &sent_at, epoch, period, &done).await;
    drop(sending.await.context("the sender task")?);
    result
}

/// Runs one phase on `sessions` streams at once.
async fn phase(
    clients: &[Client],
    echo: bool,
    n: u64,
    period: Duration,
    server: Option<&ServerChild>,
) -> Result<Phase> {
    let epoch = Instant::now();
    let ready = Arc::new(tokio::sync::Barrier::new(clients.len() + 1));
    let mut ticks = Vec::with_capacity(clients.len());
    let tasks: Vec<_> = clients
        .iter()
        .map(|c| {
            let (tx, rx) = mpsc::unbounded_channel();
            ticks.push(tx);
            let ctx = StreamCtx {
                n,
                epoch,
                period,
                ticks: rx,
                ready: ready.clone(),
            };
            let c = c.clone();
            tokio::spawn(async move {
                if echo {
                    echo_stream(c, ctx).await
                } else {
                    control_stream(c, ctx).await
                }
            })
        })
        .collect();
    // Sessions are created and attached before the clock starts.
    ready.wait().await;
    let start = Instant::now() + Duration::from_millis(5);
    let cpu0 = server.and_then(ServerChild::cpu_s);
    let own0 = cpu_s_of("self");
    let pacer = std::thread::spawn(move || pace(start, period, n, ticks));
    let mut total = Phase {
        rtt: histogram(),
        sent: 0,
        received: 0,
        late: 0,
        reordered: 0,
        rejected: 0,
        elapsed: Duration::ZERO,
        server_cpu_s: None,
        own_cpu_s: None,
    };
    for t in tasks {
        let r = t.await.context("a stream task")??;
        total.rtt.add(&r.rtt).context("merging histograms")?;
        total.sent += n;
        total.received += r.received;
        total.late += r.late;
        total.reordered += r.reordered;
        total.rejected += r.rejected;
    }
    total.elapsed = start.elapsed();
    if pacer.join().is_err() {
        bail!("the pacing thread panicked");
    }
    total.server_cpu_s = server
        .and_then(ServerChild::cpu_s)
        .zip(cpu0)
        .map(|(b, a)| b - a);
    total.own_cpu_s = cpu_s_of("self").zip(own0).map(|(b, a)| b - a);
    Ok(total)
}

pub fn run(args: &LoadgenArgs) -> Result<()> {
    if args.sessions == 0 || args.sessions > 10_000 {
        bail!("--sessions: must be in 1..=10000, got {}", args.sessions);
    }
    if !(args.rate.is_finite() && args.rate >= 1.0 && args.rate <= 100_000.0) {
        bail!("--rate: must be in [1, 100000] Hz, got {}", args.rate);
    }
    if !(args.duration.is_finite() && args.duration > 0.0 && args.duration <= 3600.0) {
        bail!("--duration: must be in (0, 3600] s, got {}", args.duration);
    }
    let n_connections = args.connections.unwrap_or(args.sessions);
    if n_connections == 0 || n_connections > args.sessions {
        bail!(
            "--connections: must be in 1..=--sessions ({}), got {n_connections}",
            args.sessions
        );
    }
    let n = (args.rate * args.duration).round().max(1.0) as u64;
    let period = Duration::from_secs_f64(1.0 / args.rate);
    let server = match &args.target {
        Some(_) => None,
        None => Some(ServerChild::start(args.sessions)?),
    };
    let url = match (&args.target, &server) {
        (Some(t), _) => t.clone(),
        (None, Some(s)) => format!("http://{}", s.addr),
        (None, None) => unreachable!("a server was started"),
    };
    let mut cfg = ClientConfig::plaintext(url.clone());
    cfg.token = args.token.clone();
    if let Some(ca) = &args.ca {
        let ca_pem = std::fs::read(ca).with_context(|| format!("--ca {}", ca.display()))?;
        let domain = match &args.domain {
            Some(d) => d.clone(),
            None => url
                .split("://")
                .nth(1)
                .and_then(|h| h.rsplit_once(':').map(|(host, _)| host.to_string()))
                .with_context(|| {
                    format!(
                        "--target {url}: no host to check the certificate against; pass --domain"
                    )
                })?,
        };
        cfg.tls = Some(ClientTls {
            ca_pem,
            domain,
            identity_pem: None,
        });
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let report =
        rt.block_on(async {
            let mut connections = Vec::with_capacity(n_connections);
            for _ in 0..n_connections {
                connections.push(Client::connect(&cfg).await?);
            }
            let clients: Vec<Client> = (0..args.sessions)
                .map(|i| connections[i % n_connections].clone())
                .collect();
            let say = |m: String| {
                if !args.json {
                    eprintln!("{m}");
                }
            };
            say(format!(
            "torqued loadgen: {} session(s) on {n_connections} connection(s) × {} Hz for {} s per \
             phase against {url}{}",
            args.sessions,
            args.rate,
            args.duration,
            if server.is_some() { " (own server)" } else { "" }
        ));
            say("phase 1/2: EchoStream (the transport's floor)…".into());
            let echo = phase(&clients, true, n, period, server.as_ref()).await?;
            say("phase 2/2: Control…".into());
            let control = phase(&clients, false, n, period, server.as_ref()).await?;
            let rtt = Percentiles::of(&control.rtt);
            let echo_rtt = Percentiles::of(&echo.rtt);
            anyhow::Ok(Report {
                target: url.clone(),
                sessions: args.sessions,
                connections: n_connections,
                rate_hz: args.rate,
                duration_s: args.duration,
                rtt_us: rtt,
                echo_rtt_us: echo_rtt,
                p99_ratio: rtt.p99 / echo_rtt.p99,
                late: control.late,
                lost: control.sent - control.received - control.rejected,
                reordered: control.reordered,
                rejected: control.rejected,
                sent: control.sent,
                received: control.received,
                achieved_hz: control.received as f64
                    / control.elapsed.as_secs_f64()
                    / args.sessions as f64,
                server_cpu_percent: control.percent(control.server_cpu_s),
                echo_server_cpu_percent: echo.percent(echo.server_cpu_s),
                loadgen_cpu_percent: control.percent(control.own_cpu_s),
                echo_lost: echo.sent - echo.received,
            })
        })?;
    drop(server);
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_report(&report);
    }
    Ok(())
}

fn print_report(r: &Report) {
    let row = |name: &str, p: &Percentiles| {
        println!(
            "{name:<8} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
            p.p50, p.p90, p.p99, p.p999, p.max
        )
    };
    println!("RTT (µs)       p50       p90       p99     p99.9       max");
    row("control", &r.rtt_us);
    row("echo", &r.echo_rtt_us);
    println!("control / echo at p99: {:.2}", r.p99_ratio);
    println!(
        "late (RTT > {:.0} µs): {} of {}   lost: {}   reordered: {}   rejected: {}",
        1e6 / r.rate_hz,
        r.late,
        r.sent,
        r.lost,
        r.reordered,
        r.rejected
    );
    println!("achieved: {:.1} Hz per session", r.achieved_hz);
    let pct = |c: Option<f64>| c.map_or("not measured".to_string(), |c| format!("{c:.1} %"));
    println!(
        "CPU, % of one core: server {} (echo phase {}), loadgen {}",
        pct(r.server_cpu_percent),
        pct(r.echo_server_cpu_percent),
        pct(r.loadgen_cpu_percent)
    );
}
