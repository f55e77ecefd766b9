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
//!
//! `--unix` adds the same three phases over Unix domain sockets in a private temporary
//! directory (the floor's partner and the server child each listen on one there too), in the
//! same interleaving: tcp, echo, control, unix floor, unix echo, unix control, framed, tcp, …
//! (framed: the framed Control stream over the server's socket, or with `--batch` a framed
//! batch per connection).
//!
//! `--batch` puts each connection's sessions on one ControlBatch stream (a message of samples
//! per tick); its EchoStream phase echoes messages of the same size and its floor runs a
//! ping-pong per stream, so the ratios still compare like with like.

mod framed;
mod report;
mod server_child;
mod streams;
mod tcp_floor;

pub use tcp_floor::serve_echo;

use std::time::Duration;

use anyhow::{bail, Context, Result};
use torqued::client::{Client, ClientConfig, ClientTls};
use torqued::runtime_threads::{self, RuntimeThreads};

use report::{
    print_report, FramesRatios, FramesReport, Percentiles, Phase, Ratios, RatiosOut, Report,
    UnixRatios, UnixReport,
};
use server_child::ServerChild;
use streams::{phase, Connection, Load, StreamPlan};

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
    /// Seconds of load per phase (TCP floor, EchoStream, Control), interleaved in slices of
    /// --slice seconds: tcp, echo, control, tcp, echo, control, …
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Seconds per slice of the interleaving (so machine noise hits the three phases alike); a
    /// shorter --duration is one slice.
    #[arg(long, default_value_t = 1.0)]
    slice: f64,
    /// A running server (`http://HOST:PORT` or `https://…` with --ca); default: start one.
    #[arg(long)]
    target: Option<String>,
    /// Bearer token for --target (visible in `ps`: prefer --token-file or the environment).
    #[arg(long, env = "TORQUED_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// A file whose first line is the bearer token for --target.
    #[arg(long, env = "TORQUED_TOKEN_FILE", conflicts_with = "token")]
    token_file: Option<std::path::PathBuf>,
    /// CA certificate (PEM) that signed the server's, for an https --target.
    #[arg(long, requires = "target")]
    ca: Option<std::path::PathBuf>,
    /// Server name to check the certificate against [default: the target's host].
    #[arg(long, requires = "ca")]
    domain: Option<String>,
    /// Also measure the co-located transport, in the same interleaved run: a Unix-socket
    /// ping-pong floor, EchoStream and Control over the server child's Unix socket, and the
    /// framed stream over it (a framed batch with --batch) (own server only).
    #[arg(long, conflicts_with = "target")]
    unix: bool,
    /// Each connection's sessions share one ControlBatch stream: one message per tick carries
    /// all their samples (at most 64), one message answers them; EchoStream echoes messages of
    /// the same size. Pass --connections, or every batch carries one session.
    #[arg(long)]
    batch: bool,
    /// Print exactly one JSON object.
    #[arg(long)]
    json: bool,
}

/// The run's private directory (mode 0700): its Unix sockets and the server child's config,
/// removed when dropped.
struct RunDir(std::path::PathBuf);

impl RunDir {
    fn create() -> Result<Self> {
        use std::os::unix::fs::DirBuilderExt;
        let dir = std::env::temp_dir().join(format!("torqued-loadgen-{}", std::process::id()));
        // A directory left by an earlier run with the same pid (it was killed) is stale.
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::DirBuilder::new()
            .mode(0o700)
            .create(&dir)
            .with_context(|| format!("creating {}", dir.display()))?;
        Ok(Self(dir))
    }
}

impl Drop for RunDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The streams of a phase: a Control stream per session, spread round-robin over the connections;
/// or, with `batch`, one ControlBatch stream per connection carrying the sessions that fall to it.
fn plan_streams(connections: &[Connection], sessions: usize, batch: bool) -> Vec<StreamPlan> {
    let c = connections.len();
    if batch {
        (0..c)
            .map(|j| StreamPlan {
                conn: connections[j].clone(),
                // Sessions j, j + c, j + 2c, … fall to connection j.
                sessions: (sessions - j).div_ceil(c),
            })
            .collect()
    } else {
        (0..sessions)
            .map(|i| StreamPlan {
                conn: connections[i % c].clone(),
                sessions: 1,
            })
            .collect()
    }
}

/// Opens `n` connections, connection i on client thread i mod their number: its HTTP/2 task
/// runs there, and so will its streams' tasks ([`StreamPlan`]), as the edge agent's link keeps
/// its connection on a thread of its own.
async fn connect_all(
    cfg: &ClientConfig,
    n: usize,
    threads: &RuntimeThreads,
) -> Result<Vec<Connection>> {
    let mut connections = Vec::with_capacity(n);
    for i in 0..n {
        let (runtime, own) = (threads.handle(i).clone(), cfg.clone());
        let client = runtime
            .spawn(async move { Client::connect(&own).await })
            .await
            .context("the connecting task")?
            .with_context(|| format!("connecting to {}", cfg.url))?;
        connections.push(Connection { client, runtime });
    }
    Ok(connections)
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
    if !(args.slice.is_finite() && args.slice > 0.0) {
        bail!("--slice: must be > 0 s, got {}", args.slice);
    }
    let per_connection = args.sessions.div_ceil(n_connections);
    if args.batch && per_connection > torqued::server::MAX_BATCH_SESSIONS {
        bail!(
            "--batch: {} sessions on {n_connections} connection(s) puts {per_connection} on one \
             ControlBatch stream, more than its {}: raise --connections",
            args.sessions,
            torqued::server::MAX_BATCH_SESSIONS
        );
    }
    // A run shorter than a slice is one slice.
    let slice_s = args.slice.min(args.duration);
    let n = (args.rate * args.duration).round().max(1.0) as u64;
    let per_slice = (args.rate * slice_s).round().max(1.0) as u64;
    let slices = n.div_ceil(per_slice);
    let period = Duration::from_secs_f64(1.0 / args.rate);
    let run_dir = RunDir::create()?;
    let server_socket = args.unix.then(|| run_dir.0.join("torqued.sock"));
    let server = match &args.target {
        Some(_) => None,
        None => Some(ServerChild::start(
            args.sessions,
            args.sessions.div_ceil(n_connections),
            &run_dir.0,
            server_socket.as_deref(),
        )?),
    };
    let url = match (&args.target, &server) {
        (Some(t), _) => t.clone(),
        (None, Some(s)) => format!("http://{}", s.addr),
        (None, None) => unreachable!("a server was started"),
    };
    let mut cfg = ClientConfig::plaintext(url.clone());
    cfg.token = match &args.token_file {
        Some(f) => Some(super::read_token_file(f)?),
        None => args.token.clone(),
    };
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
    let floor_socket = args.unix.then(|| run_dir.0.join("floor.sock"));
    let floor = tcp_floor::EchoChild::start(floor_socket.as_deref())?;
    let unix_url = server.as_ref().and_then(|s| s.unix_addr.clone());
    if args.unix && (unix_url.is_none() || floor.unix.is_none()) {
        bail!("--unix: the server child or the floor's partner did not report a Unix socket");
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let client_threads = RuntimeThreads::spawn(runtime_threads::default_count(), "loadgen-client")
        .context("starting the client threads")?;
    let report = rt.block_on(async {
        let connections = connect_all(&cfg, n_connections, &client_threads).await?;
        let clients = plan_streams(&connections, args.sessions, args.batch);
        // The same sessions and connections again over the Unix socket (`--unix`).
        let mut unix_clients = Vec::new();
        if let Some(u) = &unix_url {
            let ucfg = ClientConfig::plaintext(u.clone());
            let conns = connect_all(&ucfg, n_connections, &client_threads).await?;
            unix_clients = plan_streams(&conns, args.sessions, args.batch);
        }
        let say = |m: String| {
            if !args.json {
                eprintln!("{m}");
            }
        };
        say(format!(
            "torqued loadgen: {} session(s) on {n_connections} connection(s){} × {} Hz for {} s \
             per phase against {url}{}",
            args.sessions,
            if args.batch {
                format!(", {} ControlBatch stream(s)", clients.len())
            } else {
                String::new()
            },
            args.rate,
            args.duration,
            if server.is_some() {
                " (own server)"
            } else {
                ""
            }
        ));
        if let Some(u) = &unix_url {
            say(format!("and over the Unix socket {u}"));
        }
        let echo_load = Load::Echo { batch: args.batch };
        let control_load = if args.batch {
            Load::Batch
        } else {
            Load::Control
        };
        // a b c a b c …: the machine's noise lands on the three alike.
        let (mut tcp, mut echo, mut control): (Option<Phase>, Option<Phase>, Option<Phase>) =
            (None, None, None);
        let (mut ufloor, mut uecho, mut ucontrol): (Option<Phase>, Option<Phase>, Option<Phase>) =
            (None, None, None);
        // The framed stream over the same socket: Control, or with --batch a framed batch per
        // connection.
        let mut uframes: Option<Phase> = None;
        let framed_socket = server_socket.clone();
        let add = |acc: &mut Option<Phase>, p: Phase| -> Result<()> {
            match acc {
                None => *acc = Some(p),
                Some(a) => a.merge(&p)?,
            }
            Ok(())
        };
        for slice in 0..slices {
            let k = per_slice.min(n - slice * per_slice);
            say(format!(
                "slice {}/{slices}: TCP floor, EchoStream, Control{} ({k} samples each per stream)",
                slice + 1,
                match (&unix_url, &framed_socket) {
                    (Some(_), Some(_)) => {
                        ", the three over the Unix socket, and framed over it"
                    }
                    (Some(_), None) => ", and the three over the Unix socket",
                    _ => "",
                }
            ));
            let addr = floor.addr.clone();
            let streams = clients.len();
            let t =
                tokio::task::spawn_blocking(move || tcp_floor::phase(&addr, streams, k, period))
                    .await
                    .context("the TCP floor phase")??;
            add(&mut tcp, t)?;
            add(
                &mut echo,
                phase(&clients, echo_load, k, period, server.as_ref()).await?,
            )?;
            add(
                &mut control,
                phase(&clients, control_load, k, period, server.as_ref()).await?,
            )?;
            if let Some(addr) = floor.unix.clone() {
                let streams = unix_clients.len();
                let t = tokio::task::spawn_blocking(move || {
                    tcp_floor::phase(&addr, streams, k, period)
                })
                .await
                .context("the Unix-socket floor phase")??;
                add(&mut ufloor, t)?;
                add(
                    &mut uecho,
                    phase(&unix_clients, echo_load, k, period, server.as_ref()).await?,
                )?;
                add(
                    &mut ucontrol,
                    phase(&unix_clients, control_load, k, period, server.as_ref()).await?,
                )?;
            }
            if let Some(socket) = &framed_socket {
                // Each stream's sessions, created over gRPC on its connection.
                let mut made = Vec::with_capacity(unix_clients.len());
                for plan in &unix_clients {
                    let mut c = plan.conn.client.clone();
                    let mut ids = Vec::with_capacity(plan.sessions);
                    for _ in 0..plan.sessions {
                        ids.push(streams::create_session(&mut c, period).await?);
                    }
                    made.push((c, ids));
                }
                let plan = framed::FramedPlan {
                    socket: socket.clone(),
                    token: cfg.token.clone(),
                    server_pid: server.as_ref().map(|s| s.child.id().to_string()),
                    streams: made.iter().map(|(_, ids)| ids.clone()).collect(),
                    batch: args.batch,
                };
                let f = tokio::task::spawn_blocking(move || framed::phase(&plan, k, period))
                    .await
                    .context("the framed phase")??;
                add(&mut uframes, f)?;
                for (c, ids) in &mut made {
                    for id in ids.iter() {
                        let _ = c.close_session(id).await;
                    }
                }
            }
        }
        let (Some(tcp), Some(echo), Some(control)) = (tcp, echo, control) else {
            bail!("no slice ran");
        };
        let rtt = Percentiles::of(&control.rtt);
        let echo_rtt = Percentiles::of(&echo.rtt);
        let tcp_rtt = Percentiles::of(&tcp.rtt);
        let (unix, unix_ratios) = match (ufloor, uecho, ucontrol, &unix_url) {
            (Some(f), Some(e), Some(c), Some(u)) => {
                let floor_rtt = Percentiles::of(&f.rtt);
                let echo_rtt = Percentiles::of(&e.rtt);
                let control_rtt = Percentiles::of(&c.rtt);
                let mut ratios =
                    UnixRatios::of(&tcp_rtt, &rtt, &floor_rtt, &echo_rtt, &control_rtt);
                let frames = uframes.map(|p| {
                    let frames_rtt = Percentiles::of(&p.rtt);
                    ratios.frames = Some(FramesRatios::of(&floor_rtt, &control_rtt, &frames_rtt));
                    FramesReport::of(&p, frames_rtt)
                });
                let report = UnixReport {
                    unix_floor_rtt_us: floor_rtt,
                    unix_echo_rtt_us: echo_rtt,
                    unix_rtt_us: control_rtt,
                    unix_target: u.clone(),
                    unix_late: c.late,
                    unix_lost: c.sent - c.received - c.rejected,
                    unix_reordered: c.reordered,
                    unix_rejected: c.rejected,
                    unix_sent: c.sent,
                    unix_received: c.received,
                    unix_server_cpu_percent: c.percent(c.server_cpu_s),
                    unix_server_cpu_us_per_sample: c.server_us_per_sample(),
                    unix_echo_lost: e.sent - e.received,
                    unix_floor_lost: f.sent - f.received,
                    frames,
                };
                (Some(report), Some(ratios))
            }
            _ => (None, None),
        };
        anyhow::Ok(Report {
            target: url.clone(),
            sessions: args.sessions,
            connections: n_connections,
            batch: args.batch,
            streams: clients.len(),
            rate_hz: args.rate,
            duration_s: args.duration,
            rtt_us: rtt,
            echo_rtt_us: echo_rtt,
            tcp_rtt_us: tcp_rtt,
            ratios: RatiosOut {
                tcp: Ratios::of(&tcp_rtt, &echo_rtt, &rtt),
                unix: unix_ratios,
            },
            slice_s,
            slices,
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
            server_cpu_us_per_sample: control.server_us_per_sample(),
            echo_server_cpu_us_per_sample: echo.server_us_per_sample(),
            loadgen_cpu_percent: control.percent(control.own_cpu_s),
            echo_lost: echo.sent - echo.received,
            tcp_lost: tcp.sent - tcp.received,
            unix,
        })
    })?;
    // The connections close before the server child is stopped.
    rt.block_on(client_threads.stop());
    drop(server);
    drop(floor);
    drop(run_dir);
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_report(&report);
    }
    Ok(())
}
