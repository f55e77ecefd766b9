//! The machine's own floor for a round trip: a raw TCP ping-pong between two processes over
//! loopback, no gRPC, no HTTP/2, no async runtime — paced exactly like the gRPC phases (the same
//! [`super::streams::pace`] thread and schedule), so the ratios against it say what the stack
//! adds to what the machine costs anyway.
//!
//! The partner is this binary again (`torqued loadgen-tcp-echo`, hidden): it listens on an
//! ephemeral loopback port, prints it, and echoes fixed-size frames on one thread per
//! connection with `TCP_NODELAY`. The client side is one blocking thread per stream: wait for
//! the tick, write a frame (the seq in its first 8 bytes), read the echo, record the RTT.
//!
//! With `--unix PATH` (for `loadgen --unix`) the same partner also echoes on a Unix domain
//! socket there: the floor of the co-located transport, measured the same way.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use tokio::sync::mpsc;

use super::report::Phase;
use super::streams::{threaded_phase, StreamResult};

/// The frame's size: about what an encoded state sample takes on the wire.
pub(super) const FRAME_BYTES: usize = 96;

/// Where a floor's partner listens.
#[derive(Clone, Debug)]
pub(super) enum FloorAddr {
    Tcp(String),
    Unix(PathBuf),
}

/// Echoes fixed-size frames until the peer closes.
fn echo_frames(mut s: impl Read + Write) {
    let mut frame = [0u8; FRAME_BYTES];
    while s.read_exact(&mut frame).is_ok() {
        if s.write_all(&frame).is_err() {
            break;
        }
    }
}

/// `torqued loadgen-tcp-echo [--unix PATH]`: echo every frame back until the parent closes stdin
/// or kills it.
pub fn serve_echo(unix: Option<&Path>) -> Result<()> {
    let listener = TcpListener::bind("127.0.0.1:0").context("binding 127.0.0.1:0")?;
    let unix_listener = unix
        .map(|p| UnixListener::bind(p).with_context(|| format!("binding {}", p.display())))
        .transpose()?;
    println!("tcp-echo: listening on {}", listener.local_addr()?);
    if let Some(p) = unix {
        println!("tcp-echo: listening on unix:{}", p.display());
    }
    std::io::stdout().flush()?;
    // The parent's end of stdin closing (it exited) ends this process too.
    std::thread::spawn(|| {
        let mut sink = Vec::new();
        let _ = std::io::stdin().read_to_end(&mut sink);
        std::process::exit(0);
    });
    if let Some(u) = unix_listener {
        std::thread::spawn(move || {
            for conn in u.incoming() {
                let Ok(s) = conn else { continue };
                std::thread::spawn(move || echo_frames(s));
            }
        });
    }
    for conn in listener.incoming() {
        let Ok(s) = conn else { continue };
        std::thread::spawn(move || {
            let _ = s.set_nodelay(true);
            echo_frames(s)
        });
    }
    Ok(())
}

/// The echo partner process: killed when dropped.
pub(super) struct EchoChild {
    child: Child,
    pub(super) addr: FloorAddr,
    /// Its Unix socket, when started with one.
    pub(super) unix: Option<FloorAddr>,
}

impl EchoChild {
    /// Starts the partner, on TCP and, with `unix`, also on a Unix socket at that path.
    pub(super) fn start(unix: Option<&Path>) -> Result<Self> {
        let exe = std::env::current_exe().context("locating the torqued binary")?;
        let mut cmd = Command::new(exe);
        cmd.arg("loadgen-tcp-echo");
        if let Some(p) = unix {
            cmd.arg("--unix").arg(p);
        }
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("starting `torqued loadgen-tcp-echo`")?;
        let mut addrs = super::server_child::read_addresses(
            &mut child,
            1 + usize::from(unix.is_some()),
            "tcp-echo: listening on ",
            "the echo partner",
        )?;
        let unix = addrs
            .get(1)
            .and_then(|a| torqued::wire::unix_path(a))
            .map(FloorAddr::Unix);
        Ok(Self {
            addr: FloorAddr::Tcp(addrs.swap_remove(0)),
            unix,
            child,
        })
    }
}

impl Drop for EchoChild {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A floor connection: TCP (with `TCP_NODELAY`) or a Unix socket, a read timeout on both (a
/// lost echo partner must not hang the run).
enum FloorConn {
    Tcp(TcpStream),
    Unix(UnixStream),
}

impl FloorConn {
    fn connect(addr: &FloorAddr) -> Result<Self> {
        let timeout = Some(Duration::from_secs(2));
        Ok(match addr {
            FloorAddr::Tcp(a) => {
                let s = TcpStream::connect(a)
                    .with_context(|| format!("connecting to the echo partner at {a}"))?;
                s.set_nodelay(true).context("TCP_NODELAY")?;
                s.set_read_timeout(timeout)?;
                FloorConn::Tcp(s)
            }
            FloorAddr::Unix(p) => {
                let s = UnixStream::connect(p).with_context(|| {
                    format!("connecting to the echo partner at unix:{}", p.display())
                })?;
                s.set_read_timeout(timeout)?;
                FloorConn::Unix(s)
            }
        })
    }

    fn round_trip(&mut self, frame: &mut [u8; FRAME_BYTES]) -> std::io::Result<()> {
        match self {
            FloorConn::Tcp(s) => {
                s.write_all(frame)?;
                s.read_exact(frame)
            }
            FloorConn::Unix(s) => {
                s.write_all(frame)?;
                s.read_exact(frame)
            }
        }
    }
}

/// One stream's ping-pong on its own thread, ticked by `ticks`.
fn floor_stream(
    mut s: FloorConn,
    epoch: Instant,
    period: Duration,
    mut ticks: mpsc::UnboundedReceiver<u64>,
) -> Result<StreamResult> {
    let mut r = StreamResult::new();
    let mut frame = [0u8; FRAME_BYTES];
    while let Some(k) = ticks.blocking_recv() {
        frame[..8].copy_from_slice(&k.to_le_bytes());
        let t0 = epoch.elapsed();
        if s.round_trip(&mut frame).is_err() {
            break;
        }
        let rtt_ns = (epoch.elapsed() - t0).as_nanos().max(1) as u64;
        if u64::from_le_bytes(frame[..8].try_into().unwrap_or([0; 8])) != k {
            r.reordered += 1;
        }
        r.answered(rtt_ns, 1, period)?;
    }
    Ok(r)
}

/// One floor phase: `streams` connections to the partner, `n` ticks each on the gRPC phases'
/// schedule.
pub(super) fn phase(addr: &FloorAddr, streams: usize, n: u64, period: Duration) -> Result<Phase> {
    let mut conns = Vec::with_capacity(streams);
    for _ in 0..streams {
        conns.push((FloorConn::connect(addr)?, 1));
    }
    threaded_phase(conns, n, period, None, floor_stream)
}
