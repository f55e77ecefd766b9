//! The agent's async side: one session on a `torqued serve`, one Control stream; every state
//! sample the cycle publishes goes out, every torque command that comes back is handed to the
//! cycle (newest wins). On any failure the link is marked down (the cycle then stops the arm:
//! "server lost"), and it reconnects with exponential backoff (0.1 s doubling to 5 s),
//! re-attaching the same session while the server still has it. A resumed link never re-arms:
//! only an operator does.
//!
//! **Bumpless arm.** The session keeps stepping while the arm is disarmed (the stream must stay
//! up for an arm to be accepted), so its controller memory winds up if the arm is moved by
//! hand, and its hold stays at the old pose. So the first sample the link sends after the
//! cycle accepted an arm ([`JointState::arms`] changed) is marked `restart`: the session
//! empties its controller memory there and, started `from-state` (the agent's default,
//! `[server] start`), holds where the arm now is, or blends from the measured state into its
//! trajectory. That sample is published while the drives are still being enabled, so no torque
//! computed before the restart is ever applied. A marker on the stream rather than a new
//! session per arm: the session, its id and a run's handover stay as they are, and the restart
//! costs nothing but the flag.
//!
//! An experiment run ([`super::experiments`]) opens its own sessions and *hands their streams
//! over* ([`Handover`]): the link switches at the sample the handover names (the next one, or
//! the one that ends a hold), so the cycle never waits for a session to be created. Each stream has its own clock (0 at its first sample; the deadlines
//! it returns are moved back to the agent's clock), and a handed-over stream may record what
//! it sends and gets back ([`Recorder`]) for the run's results.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::task::Poll;
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};

use super::{JointState, Shared, TorqueCommand};
use crate::client::frames::{AsyncFramedReader, AsyncFramedWriter, FramedError};
use crate::client::{Client, ClientConfig, ClientError, ControlSender, ControlStream};
use crate::edge::config::EdgeConfig;
use crate::model::MAX_JOINTS;
use crate::trajectory::Case;
use crate::wire::proto::v1 as pb;

/// How the link opens its session.
#[derive(Debug, Clone)]
pub struct LinkConfig {
    pub client: ClientConfig,
    pub request: pb::CreateSessionRequest,
    /// Joints the samples carry.
    pub dof: usize,
    /// Send velocities (full feedback) or let the server estimate them.
    pub send_velocity: bool,
    /// The server's Unix socket, when the link's own sessions run on framed streams
    /// (`[server] stream = "framed"`, a unix: url's default); `None`: gRPC Control streams.
    /// Sessions are created over gRPC either way; a run's streams are opened the same way
    /// ([`LinkStream::open`]).
    pub framed_socket: Option<std::path::PathBuf>,
}

impl LinkConfig {
    /// From the agent's config: the `paper-arm` model on the server, DFONTSM-STA with the
    /// config's gain preset, the cycle's period, the envelope's torque limits, deadlines of 1.5
    /// periods, the config's trajectory (`hold`: where the arm is) and start (`from-state` by
    /// default).
    pub fn from_edge(c: &EdgeConfig, client: ClientConfig) -> Self {
        let period_s = f64::from(c.cycle_ms) * 1e-3;
        let mut request = crate::client::preset_request(&c.gains);
        request.control_period_s = period_s;
        request.deadline_offset_s = 1.5 * period_s;
        let full = c.feedback == crate::epos4::cst::Feedback::Full;
        request.velocity_source = if full {
            pb::VelocitySource::Client
        } else {
            pb::VelocitySource::Estimated
        } as i32;
        request.torque_limits_nm = c.envelope.torque_limit_nm[..c.joints.len()].to_vec();
        request.initial_trajectory = Case::preset(&c.trajectory)
            .and_then(|case| crate::wire::convert::trajectory_to_proto(&case.trajectory));
        request.start = crate::wire::convert::start_to_proto(c.start) as i32;
        let framed_socket = match c.server_stream {
            crate::edge::config::ServerStream::Framed => crate::wire::unix_path(&c.server_url),
            crate::edge::config::ServerStream::Grpc => None,
        };
        Self {
            client,
            request,
            dof: c.joints.len(),
            send_velocity: full,
            framed_socket,
        }
    }
}

/// An attached Control stream for the link to use from the first state sample at or after
/// `at_s` (agent clock; `f64::NEG_INFINITY`: the next one). A newer handover replaces one
/// still pending.
pub struct Handover {
    pub session_id: String,
    pub stream: LinkStream,
    pub at_s: f64,
    /// Whether a reconnect may re-attach this session. A run's sessions may not (a re-armed
    /// arm must not resume a run's trajectory); the link then opens a fresh idle session.
    pub reattach: bool,
    /// Record the samples of this stream (the run itself).
    pub recorder: Option<Recorder>,
    /// Told when the link switched: at which sample time, and the session it left.
    pub started: oneshot::Sender<Switched>,
}

/// What a [`Handover`] replaced.
#[derive(Debug, Clone)]
pub struct Switched {
    /// The agent's clock at the stream's first sample (its time 0).
    pub t0_s: f64,
    /// The session the link used before (the caller may close it).
    pub replaced: Option<String>,
}

/// Records the samples of a stream with their torques (matched by seq), in chunks, until the
/// stream's clock passes `until_s`; then it sends the last chunk and drops its sender, which
/// tells the receiver the recording is complete.
pub struct Recorder {
    dof: usize,
    until_s: f64,
    chunk: pb::RunSamples,
    out: Option<mpsc::Sender<pb::RunSamples>>,
}

/// Samples per chunk (≈ 160 KiB for 4 joints).
const CHUNK_SAMPLES: usize = 500;

impl Recorder {
    pub fn new(dof: usize, until_s: f64, out: mpsc::Sender<pb::RunSamples>) -> Self {
        Self {
            dof,
            until_s,
            chunk: empty_chunk(dof),
            out: Some(out),
        }
    }

    /// One sample (stream time `t_s`) and the torque that answered it.
    fn record(&mut self, t_s: f64, s: &JointState, t: &pb::TorqueCommand) {
        if self.out.is_none() {
            return;
        }
        if t_s > self.until_s + 1e-9 {
            self.close();
            return;
        }
        let n = self.dof;
        let c = &mut self.chunk;
        c.t_s.push(t_s);
        c.q_rad.extend_from_slice(&s.q_rad[..n]);
        c.qd_rad_s.extend_from_slice(&s.qd_rad_s[..n]);
        let none = pb::Diagnostics::default();
        let d = t.diagnostics.as_ref().unwrap_or(&none);
        let at = |v: &[f64], j: usize| v.get(j).copied().unwrap_or(0.0);
        for j in 0..n {
            c.tau_nm.push(at(&t.tau_nm, j));
            c.s.push(at(&d.s, j));
            c.k_star.push(at(&d.k_star, j));
            c.clipped.push(d.clipped.get(j).copied().unwrap_or(false));
        }
        if c.t_s.len() >= CHUNK_SAMPLES {
            self.flush();
        }
    }

    fn flush(&mut self) {
        if self.chunk.t_s.is_empty() {
            return;
        }
        let full = std::mem::replace(&mut self.chunk, empty_chunk(self.dof));
        if let Some(out) = &self.out {
            // The run task forwards chunks as they come; a full channel means it is gone.
            if out.try_send(full).is_err() {
                tracing::warn!("experiment recorder: the run is no longer listening");
                self.out = None;
            }
        }
    }

    /// Sends what is left and ends the recording.
    fn close(&mut self) {
        self.flush();
        self.out = None;
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.close();
    }
}

/// A chunk with room for [`CHUNK_SAMPLES`] samples (allocated once per chunk, not per sample).
fn empty_chunk(dof: usize) -> pb::RunSamples {
    let cap = CHUNK_SAMPLES * dof;
    pb::RunSamples {
        t_s: Vec::with_capacity(CHUNK_SAMPLES),
        q_rad: Vec::with_capacity(cap),
        qd_rad_s: Vec::with_capacity(cap),
        tau_nm: Vec::with_capacity(cap),
        s: Vec::with_capacity(cap),
        k_star: Vec::with_capacity(cap),
        clipped: Vec::with_capacity(cap),
        ..Default::default()
    }
}

/// The session the link is on: its id, the agent's clock at its time 0, and whether a
/// reconnect may re-attach it.
#[derive(Debug, Clone)]
struct Current {
    id: String,
    t0_s: f64,
    reattach: bool,
}

/// Runs [`run`] on a thread of its own ("torqued-link"), on a current-thread runtime: the link
/// task and its connection's task then share one thread, so a sample crosses one thread
/// hand-off on its way out (the cycle's wake-up of this thread) and one on its way back (the
/// cycle reading the command), none inside the link. With `rt_priority` > 0 the thread runs
/// under SCHED_FIFO at that priority where the process may (a refusal is a warning; it runs
/// on under the normal scheduler).
pub fn spawn_thread(
    cfg: LinkConfig,
    shared: Arc<Shared>,
    handovers: Option<mpsc::Receiver<Handover>>,
    rt_priority: u8,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    std::thread::Builder::new()
        .name("torqued-link".into())
        .spawn(move || {
            let rt = crate::edge::config::Realtime {
                priority: rt_priority,
                cpu_core: None,
                lock_memory: false,
            };
            for w in super::realtime::apply(&rt) {
                tracing::warn!("link thread: {w}");
            }
            runtime.block_on(run(cfg, shared, handovers));
        })
}

/// Runs until the shared shutdown flag: connect, create or re-attach, stream, reconnect; takes
/// over the streams sent on `handovers` (`None`: no experiments).
pub async fn run(
    cfg: LinkConfig,
    shared: Arc<Shared>,
    mut handovers: Option<mpsc::Receiver<Handover>>,
) {
    let mut current: Option<Current> = None;
    // The cycle's arm count as of the last sample sent (it starts at 0, never armed); kept
    // over reconnects, so an arm is a restart once, on whichever stream is up.
    let mut arms_sent = 0;
    let mut backoff = Duration::from_millis(100);
    while !ended(&shared) {
        let started = Instant::now();
        let result = one_session(&cfg, &shared, &mut current, &mut handovers, &mut arms_sent).await;
        shared.link_up.store(false, Ordering::Release);
        if ended(&shared) {
            break;
        }
        match result {
            Ok(()) => tracing::warn!("server ended the Control stream; reconnecting"),
            Err(e) => tracing::warn!(error = %e, "server link lost; reconnecting"),
        }
        shared.stats.reconnects.fetch_add(1, Ordering::Relaxed);
        if started.elapsed() > Duration::from_secs(10) {
            backoff = Duration::from_millis(100);
        }
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs(5));
    }
}

/// Resolves when the cycle has published a state newer than `seen`.
async fn next_state(shared: &Shared, seen: u64) -> u64 {
    std::future::poll_fn(|cx| {
        shared.state_waker.register(cx.waker());
        let v = shared.state.version();
        if v != seen {
            Poll::Ready(v)
        } else {
            Poll::Pending
        }
    })
    .await
}

async fn next_handover(h: &mut Option<mpsc::Receiver<Handover>>) -> Option<Handover> {
    match h {
        Some(rx) => rx.recv().await,
        None => std::future::pending().await,
    }
}

/// The agent is shutting down, or its cycle thread is dead or stuck: a server must not go on
/// streaming to an arm nothing drives (the stream ends, so its session sees the agent gone).
fn ended(shared: &Shared) -> bool {
    shared.shutdown.load(Ordering::Acquire) || shared.cycle_fault().is_some()
}

async fn shutdown_requested(shared: &Shared) {
    while !ended(shared) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

async fn one_session(
    cfg: &LinkConfig,
    shared: &Shared,
    current: &mut Option<Current>,
    handovers: &mut Option<mpsc::Receiver<Handover>>,
    arms_sent: &mut u64,
) -> Result<(), ClientError> {
    let mut client = Client::connect(&cfg.client).await?;
    let now = match current.clone() {
        Some(c) if c.reattach && client.get_session(&c.id).await.is_ok() => c,
        _ => {
            let created = client.create_session(cfg.request.clone()).await?;
            for w in &created.warnings {
                tracing::warn!(warning = %w, "session");
            }
            let id = created.session.map(|s| s.id).unwrap_or_default();
            tracing::info!(session = %id, "session created");
            // The idle session runs on the agent's own clock.
            Current {
                id,
                t0_s: 0.0,
                reattach: true,
            }
        }
    };
    *current = Some(now.clone());
    let opened = tokio::time::timeout(OPEN_LIMIT, LinkStream::open(cfg, &mut client, &now.id));
    let (mut tx, mut inbound) = opened
        .await
        .map_err(|_| ClientError::Silent(OPEN_LIMIT))??
        .split();
    let mut t0_s = now.t0_s;
    let mut recorder: Option<Recorder> = None;
    let mut pending: Option<Handover> = None;
    shared.link_up.store(true, Ordering::Release);
    tracing::info!(
        session = %now.id, framed = cfg.framed_socket.is_some(),
        "Control stream attached"
    );
    let mut seen = shared.state.version();
    // Each sample sent, and when, by seq modulo the ring (round trips, the recorder).
    let mut sent = [None::<(JointState, Instant)>; 64];
    // When the first sample sent since the last answer went out: a server that answers nothing
    // for SILENCE_LIMIT is lost (gRPC's keepalive would notice in 10–20 s; a framed stream has
    // none, and a hung server would leave the link up).
    let mut unanswered_since: Option<Instant> = None;
    let n = cfg.dof;
    loop {
        tokio::select! {
            v = next_state(shared, seen) => {
                shared.stats.link_wake.observe(shared.since_state_published());
                seen = v;
                let Some((read, s)) = shared.latest_state_versioned() else { continue };
                // The cycle may have published again between the wake-up and the read: wait
                // past what was read, or the next wake-up sends this same sample twice (the
                // server refuses the second: "state.t_s … is not at least half a period after").
                seen = seen.max(read);
                if let Some(h) = pending.take_if(|h| s.t_s >= h.at_s) {
                    // Switch before this sample: it is the new stream's time 0.
                    (tx, inbound) = h.stream.split();
                    t0_s = s.t_s;
                    recorder = h.recorder;
                    let replaced = current
                        .replace(Current { id: h.session_id.clone(), t0_s, reattach: h.reattach })
                        .map(|c| c.id);
                    tracing::debug!(session = %h.session_id, "Control stream handed over");
                    let _ = h.started.send(Switched { t0_s, replaced });
                }
                let qd: &[f64] = if cfg.send_velocity { &s.qd_rad_s[..n] } else { &[] };
                // The first sample of an arm restarts the session (the module's doc).
                let restart = s.arms != *arms_sent;
                let send = tx.send_sample(s.seq, s.t_s - t0_s, &s.q_rad[..n], qd, restart);
                tokio::time::timeout(SILENCE_LIMIT, send)
                    .await
                    .map_err(|_| ClientError::Silent(SILENCE_LIMIT))??;
                unanswered_since.get_or_insert_with(Instant::now);
                *arms_sent = s.arms;
                sent[(s.seq % 64) as usize] = Some((s, Instant::now()));
            }
            h = next_handover(handovers) => match h {
                Some(h) => pending = Some(h),
                // Nobody can hand over any more.
                None => *handovers = None,
            },
            msg = inbound.message() => {
                let Some(msg) = msg? else { return Ok(()) };
                unanswered_since = None;
                match msg {
                    pb::control_response::Msg::Torque(t) => {
                        if let Some((s, at)) = &sent[(t.seq % 64) as usize] {
                            if s.seq == t.seq {
                                shared.stats.round_trip.observe(at.elapsed());
                                if let Some(r) = &mut recorder {
                                    r.record(s.t_s - t0_s, s, &t);
                                }
                            }
                        }
                        let mut tau_nm = [f64::NAN; MAX_JOINTS];
                        for (dst, src) in tau_nm.iter_mut().zip(&t.tau_nm) {
                            *dst = *src;
                        }
                        if t.tau_nm.len() != n {
                            // A command for another arm is no command: leave NaNs, which the
                            // supervisor refuses (stop) rather than guessing.
                            tracing::error!(got = t.tau_nm.len(), want = n, "torque command has the wrong joint count");
                        }
                        shared.publish_command(&TorqueCommand {
                            seq: t.seq,
                            deadline_s: t.deadline_s + t0_s,
                            tau_nm,
                        });
                    }
                    pb::control_response::Msg::Event(e) => {
                        tracing::warn!(kind = e.kind, field = %e.field, message = %e.message, seq = e.seq, "server event");
                    }
                    pb::control_response::Msg::Attached(_) => {}
                }
            }
            () = silent(unanswered_since) => return Err(ClientError::Silent(SILENCE_LIMIT)),
            () = shutdown_requested(shared) => return Ok(()),
        }
    }
}

/// How long the link waits for the server before it counts it lost: an answer to a sample sent,
/// or a sample to go out. Far above any round trip (≤ a few ms), far below gRPC's keepalive
/// (10 s + 20 s).
const SILENCE_LIMIT: Duration = Duration::from_secs(2);

/// How long a stream may take to open (an attach is one round trip; a loaded server may be slow
/// to take a new connection).
const OPEN_LIMIT: Duration = Duration::from_secs(10);

/// Resolves once SILENCE_LIMIT has passed since `since` (never while nothing is unanswered).
async fn silent(since: Option<Instant>) {
    match since {
        Some(t) => tokio::time::sleep_until((t + SILENCE_LIMIT).into()).await,
        None => std::future::pending().await,
    }
}

/// The sending half of the stream the link is on: gRPC, or framed over the server's Unix
/// socket.
enum Outbound {
    Grpc(ControlSender),
    Framed(AsyncFramedWriter),
}

/// The receiving half.
enum Inbound {
    Grpc(tonic::Streaming<pb::ControlResponse>),
    Framed(AsyncFramedReader),
}

/// An attached Control stream for the link: gRPC, or framed over the server's Unix socket.
pub enum LinkStream {
    Grpc(ControlStream),
    Framed(AsyncFramedWriter, AsyncFramedReader),
}

impl LinkStream {
    /// Attaches `session_id` the way `cfg` says: framed when it names the server's socket,
    /// else on a gRPC Control stream of `client`.
    pub async fn open(
        cfg: &LinkConfig,
        client: &mut Client,
        session_id: &str,
    ) -> Result<Self, ClientError> {
        Ok(match &cfg.framed_socket {
            None => LinkStream::Grpc(client.open(session_id).await?),
            Some(path) => {
                let token = cfg.client.token.as_deref();
                let (tx, rx, _) =
                    crate::client::frames::open_async(path, token, session_id).await?;
                LinkStream::Framed(tx, rx)
            }
        })
    }

    fn split(self) -> (Outbound, Inbound) {
        match self {
            LinkStream::Grpc(stream) => {
                let (tx, rx) = stream.split();
                (Outbound::Grpc(tx), Inbound::Grpc(rx))
            }
            LinkStream::Framed(tx, rx) => (Outbound::Framed(tx), Inbound::Framed(rx)),
        }
    }
}

impl Outbound {
    async fn send_sample(
        &mut self,
        seq: u64,
        t_s: f64,
        q_rad: &[f64],
        qd_rad_s: &[f64],
        restart: bool,
    ) -> Result<(), ClientError> {
        match self {
            Outbound::Grpc(tx) => tx.send_sample(seq, t_s, q_rad, qd_rad_s, restart).await,
            Outbound::Framed(tx) => Ok(tx.send_sample(seq, t_s, q_rad, qd_rad_s, restart).await?),
        }
    }
}

impl Inbound {
    /// The next server message; `None` when the server ended the stream without an error.
    /// Cancel-safe (the link's `select!` drops it whenever another branch wins).
    async fn message(&mut self) -> Result<Option<pb::control_response::Msg>, ClientError> {
        match self {
            Inbound::Grpc(rx) => Ok(rx.message().await?.and_then(|m| m.msg)),
            Inbound::Framed(rx) => match rx.message().await {
                Ok(m) => Ok(Some(m)),
                Err(FramedError::Frame(crate::wire::frames::FrameError::Closed)) => Ok(None),
                Err(e) => Err(e.into()),
            },
        }
    }
}
