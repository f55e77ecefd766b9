//! The edge agent (`torqued edge run`): next to the arm, it owns the CAN bus, brings the EPOS4
//! drives up, runs the cyclic exchange on a dedicated thread, streams the joint states to a
//! `torqued serve` session and writes the torques it gets back, inside the safety envelope of
//! its config.
//!
//! Three parts, joined only by lock-free slots ([`crate::edge::handoff::Latest`]) and atomics:
//! - the cycle thread: the OS real-time settings ([`realtime`]), the bring-up of every drive
//!   ([`bring_up`], which yields the [`bring_up::Operational`] bus a cycle needs), then
//!   [`cycle`], one cycle per period as read → update → write (ros2_control style):
//!   SYNC/RPDO/heartbeat on the bus around the pure [`cycle_logic`] (the CiA 402 enabling, the
//!   watchdogs and [`crate::safety::Supervisor`]), configured by [`cycle_config`].
//!   It never waits for the network: it takes the newest torque command there is.
//! - [`link`]: the async gRPC side: a session on the server, one Control stream, reconnects
//!   with backoff. It never touches the bus.
//! - [`operator`]: the operator's endpoint (HTTP on loopback): `GET /status`, `POST /arm`,
//!   `POST /stop`, `GET /metrics`.
//! - [`experiments`] (with an `[experiments]` section): the arm registered with the server's
//!   `AgentService`; assigned runs go through their own sessions, handed over to the link.
//!
//! A stop (any fault, a lost server, K missed deadlines, a limit, an operator) is a quick stop
//! of every drive; torque comes back only after an explicit arm (`torqued edge arm`).
//!
//! The cycle thread is watched ([`watchdog`]): if it dies or stalls, the agent reports
//! `faulted`, tells the server it is not ready, and [`run`] ends with an error (the drives'
//! heartbeat consumers stop the drives, which no longer hear the agent).

pub mod bring_up;
pub mod bus;
pub mod config;
pub mod cycle;
pub mod cycle_config;
pub mod cycle_logic;
pub mod experiments;
pub mod handoff;
pub mod link;
pub mod operator;
pub mod operator_auth;
pub mod realtime;
mod report;
pub mod watchdog;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use futures_util::task::AtomicWaker;

pub use report::{Phase, Refusal, Report};

use crate::edge::handoff::Latest;
use crate::model::MAX_JOINTS;
use crate::telemetry::Histogram;

/// Words of a state sample: seq, t_s, q_rad × 7, qd_rad_s × 7, arms.
pub const STATE_WORDS: usize = 3 + 2 * MAX_JOINTS;
/// Words of a torque command: seq, deadline_s, tau_nm × 7.
pub const COMMAND_WORDS: usize = 2 + MAX_JOINTS;

/// One joint-state sample, cycle thread → link.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointState {
    pub seq: u64,
    pub t_s: f64,
    pub q_rad: [f64; MAX_JOINTS],
    pub qd_rad_s: [f64; MAX_JOINTS],
    /// Arms accepted so far, as of this sample. The link marks the first sample it sends after
    /// this changes as a session restart ([`link`]): the bumpless arm.
    pub arms: u64,
}

impl JointState {
    fn words(&self) -> [u64; STATE_WORDS] {
        let mut w = [0u64; STATE_WORDS];
        w[0] = self.seq;
        w[1] = self.t_s.to_bits();
        for j in 0..MAX_JOINTS {
            w[2 + j] = self.q_rad[j].to_bits();
            w[2 + MAX_JOINTS + j] = self.qd_rad_s[j].to_bits();
        }
        w[2 + 2 * MAX_JOINTS] = self.arms;
        w
    }

    fn from_words(w: &[u64; STATE_WORDS]) -> Self {
        Self {
            seq: w[0],
            t_s: f64::from_bits(w[1]),
            q_rad: std::array::from_fn(|j| f64::from_bits(w[2 + j])),
            qd_rad_s: std::array::from_fn(|j| f64::from_bits(w[2 + MAX_JOINTS + j])),
            arms: w[2 + 2 * MAX_JOINTS],
        }
    }
}

/// One torque command, link → cycle thread.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TorqueCommand {
    /// The sample it answers.
    pub seq: u64,
    pub deadline_s: f64,
    pub tau_nm: [f64; MAX_JOINTS],
}

impl TorqueCommand {
    fn words(&self) -> [u64; COMMAND_WORDS] {
        let mut w = [0u64; COMMAND_WORDS];
        w[0] = self.seq;
        w[1] = self.deadline_s.to_bits();
        for j in 0..MAX_JOINTS {
            w[2 + j] = self.tau_nm[j].to_bits();
        }
        w
    }

    fn from_words(w: &[u64; COMMAND_WORDS]) -> Self {
        Self {
            seq: w[0],
            deadline_s: f64::from_bits(w[1]),
            tau_nm: std::array::from_fn(|j| f64::from_bits(w[2 + j])),
        }
    }
}

/// Counters and histograms of the agent (atomics: recording is a few relaxed adds).
#[derive(Default)]
pub struct Stats {
    pub cycles: AtomicU64,
    /// Cycles without a fresh torque while running.
    pub misses: AtomicU64,
    pub stops: AtomicU64,
    /// Frames or lines the transport could not use, and send/receive failures.
    pub bus_errors: AtomicU64,
    /// Cycles that woke more than half a period late.
    pub overruns: AtomicU64,
    /// Wake-up time minus the scheduled cycle start.
    pub jitter: Histogram,
    /// The cycle's own work: read, update, write, feedback, publish.
    pub work: Histogram,
    /// The cycle published a state → the link sent it (the link's wake-up).
    pub link_wake: Histogram,
    /// State sample sent → its torque command received (link side).
    pub round_trip: Histogram,
    /// The longest run of consecutive cycles without a fresh torque while running (a stop for
    /// missed deadlines ends one at `max_misses + 1`).
    pub longest_miss_streak: AtomicU64,
    pub reconnects: AtomicU64,
}

/// Nanoseconds on the monotonic clock since the first call in this process: a time the cycle
/// thread and the link can exchange in one atomic word.
fn monotonic_ns() -> u64 {
    static EPOCH: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
    let epoch = EPOCH.get_or_init(std::time::Instant::now);
    epoch.elapsed().as_nanos().min(u128::from(u64::MAX)) as u64
}

/// What the three parts share.
#[derive(Default)]
pub struct Shared {
    pub state: Latest<STATE_WORDS>,
    pub command: Latest<COMMAND_WORDS>,
    pub report: Latest<{ report::WORDS }>,
    /// Wakes the link when the cycle has published a state.
    pub state_waker: AtomicWaker,
    /// When the cycle last published a state ([`monotonic_ns`]), for the link's wake-up time.
    state_published_ns: AtomicU64,
    /// A Control stream is attached and answering.
    pub link_up: AtomicBool,
    /// Incremented by each operator request; the cycle acts on changes.
    pub arm_requests: AtomicU64,
    pub stop_requests: AtomicU64,
    pub shutdown: AtomicBool,
    /// The cycle thread's heartbeat: advanced by every cycle and while a lockstep cycle waits
    /// for the server's answer, so the [`watchdog`] tells a live thread from a dead or stuck one.
    pub cycle_beats: AtomicU64,
    /// [`watchdog::CycleFault`] as a word (0: none), set once the watchdog has found one.
    cycle_fault: AtomicU64,
    pub stats: Stats,
}

impl Shared {
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }

    /// The newest state sample, if any.
    pub fn latest_state(&self) -> Option<JointState> {
        self.latest_state_versioned().map(|(_, s)| s)
    }

    /// The newest state sample with its version (see [`handoff::Latest::read`]).
    pub fn latest_state_versioned(&self) -> Option<(u64, JointState)> {
        self.state
            .read()
            .map(|(v, w)| (v, JointState::from_words(&w)))
    }

    pub(crate) fn publish_state(&self, s: &JointState) {
        // Before the state, so a link that sees the state sees this time or a later one.
        self.state_published_ns
            .store(monotonic_ns(), Ordering::Release);
        self.state.publish(&s.words());
        self.state_waker.wake();
    }

    /// How long ago the cycle last published a state (the link's wake-up, when it just woke).
    pub(crate) fn since_state_published(&self) -> std::time::Duration {
        let at = self.state_published_ns.load(Ordering::Acquire);
        std::time::Duration::from_nanos(monotonic_ns().saturating_sub(at))
    }

    pub(crate) fn publish_command(&self, c: &TorqueCommand) {
        self.command.publish(&c.words());
    }

    /// The newest command and its version.
    pub fn latest_command(&self) -> Option<(u64, TorqueCommand)> {
        self.command
            .read()
            .map(|(v, w)| (v, TorqueCommand::from_words(&w)))
    }

    /// The newest report of the cycle thread.
    pub fn report(&self) -> Option<Report> {
        self.report.read().map(|(_, w)| Report::from_words(&w))
    }

    /// Asks for an arm; the cycle decides (and reports a refusal).
    pub fn request_arm(&self) {
        self.arm_requests.fetch_add(1, Ordering::AcqRel);
    }

    pub fn request_stop(&self) {
        self.stop_requests.fetch_add(1, Ordering::AcqRel);
    }

    /// The cycle thread died or stalled: nothing the cycle reports can be trusted any more.
    pub fn cycle_fault(&self) -> Option<watchdog::CycleFault> {
        watchdog::CycleFault::from_word(self.cycle_fault.load(Ordering::Acquire))
    }

    pub(crate) fn set_cycle_fault(&self, fault: watchdog::CycleFault) {
        self.cycle_fault.store(fault.word(), Ordering::Release);
    }

    /// The agent's phase as one word: `faulted` (the cycle thread is dead or stuck), `starting`
    /// (no report yet), or the cycle's own (`disarmed`, `enabling`, `running`, `stopped`).
    pub fn phase_name(&self) -> &'static str {
        if self.cycle_fault().is_some() {
            return "faulted";
        }
        self.report().map_or("starting", |r| r.phase_name())
    }

    /// One beat of the cycle thread (for [`watchdog::watch`]).
    pub(crate) fn beat(&self) {
        self.cycle_beats.fetch_add(1, Ordering::Release);
    }
}

/// Why the agent could not run.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error("{0}")]
    Config(String),
    #[error("opening the bus: {0}")]
    Bus(#[from] crate::edge::bus::BusError),
    #[error("{0}")]
    BringUp(#[from] bring_up::NotOperational),
    #[error("control endpoint {addr}: {source}")]
    Control {
        addr: String,
        source: std::io::Error,
    },
    #[error("the cycle thread: {0}")]
    Thread(String),
    #[error("{0}; the drives' heartbeat consumers quick-stop them")]
    Cycle(watchdog::CycleFault),
}

/// The client settings of the agent's link, from its config (reads the CA file for TLS).
pub fn client_config(
    c: &crate::edge::config::EdgeConfig,
) -> Result<crate::client::ClientConfig, AgentError> {
    let mut client = crate::client::ClientConfig::plaintext(c.server_url.clone());
    if let Some(t) = &c.token {
        client = client.with_token(t.clone());
    }
    if let Some(ca) = &c.ca_file {
        let tls = crate::client::ClientTls::from_ca_file(
            std::path::Path::new(ca),
            c.domain.clone(),
            &c.server_url,
        )
        .map_err(|e| AgentError::Config(format!("server.ca_file '{ca}': {e}")))?;
        client = client.with_tls(tls);
    }
    Ok(client)
}

/// Opens the config's transport and spawns the cycle thread on it: real-time settings, the
/// bring-up of every drive (its result is returned once known), then cycles until
/// `shared.shutdown`.
pub fn spawn_cycle(
    cfg: &crate::edge::config::EdgeConfig,
    shared: Arc<Shared>,
) -> Result<std::thread::JoinHandle<()>, AgentError> {
    use crate::edge::config::Transport;
    let cycle_cfg = cycle_config::CycleConfig::from_edge(cfg);
    match &cfg.transport {
        Transport::Sim => {
            let clock = if cfg.lockstep {
                crate::edge::bus::sim::SimClock::Virtual
            } else {
                crate::edge::bus::sim::SimClock::Real
            };
            let bus = crate::edge::bus::sim::SimBus::for_joints(
                crate::model::ArmModel::paper_arm(),
                &cfg.joints,
                &cfg.sim_initial_q_rad,
                cycle_cfg.period,
                clock,
            )
            .map_err(|e| AgentError::Config(format!("sim: {e}")))?;
            start_thread(bus, cycle_cfg, cfg.realtime, shared)
        }
        Transport::SlcanTcp { address } => {
            let bus = crate::edge::bus::SlcanBus::tcp(address, cfg.bitrate)?;
            start_thread(bus, cycle_cfg, cfg.realtime, shared)
        }
        Transport::SlcanSerial { device } => {
            let bus = crate::edge::bus::SlcanBus::serial(device, cfg.bitrate)?;
            start_thread(bus, cycle_cfg, cfg.realtime, shared)
        }
        Transport::Socketcan { interface } => {
            let bus = crate::edge::bus::SocketCanBus::open(interface)?;
            start_thread(bus, cycle_cfg, cfg.realtime, shared)
        }
    }
}

pub(crate) fn start_thread<B: crate::edge::bus::CanBus + 'static>(
    bus: B,
    cfg: cycle_config::CycleConfig,
    rt: crate::edge::config::Realtime,
    shared: Arc<Shared>,
) -> Result<std::thread::JoinHandle<()>, AgentError> {
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let handle = std::thread::Builder::new()
        .name("torqued-cycle".into())
        .spawn(move || {
            for w in realtime::apply(&rt) {
                tracing::warn!("{w}");
            }
            let up = bring_up::bring_up(bus, cfg, &mut |node, _| {
                tracing::info!(%node, "drive ready: configured, mapping read back, operational");
            });
            let started = up
                .map_err(AgentError::from)
                .and_then(|up| cycle::Cycle::new(up, shared).map_err(AgentError::Config));
            match started {
                Ok(c) => {
                    let _ = ready_tx.send(Ok(()));
                    c.run();
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            }
        })
        .map_err(|e| AgentError::Thread(e.to_string()))?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(handle),
        Ok(Err(e)) => {
            let _ = handle.join();
            Err(e)
        }
        Err(_) => Err(AgentError::Thread("ended during the bring-up".into())),
    }
}

/// How long a faulted agent lets the link drop its stream and the experiments' heartbeat say
/// "not ready" (it is checked every 50 ms) before the tasks end.
const FAULT_GRACE: std::time::Duration = std::time::Duration::from_millis(200);

/// The whole agent: the cycle thread, the link and the control endpoint, until `shutdown`
/// resolves; then a quick stop of every drive. `ready` hears the control endpoint's address
/// once every drive is up. If the cycle thread dies or stalls ([`watchdog`]), the status says
/// `faulted`, and this returns [`AgentError::Cycle`] without waiting for the thread.
pub async fn run(
    cfg: crate::edge::config::EdgeConfig,
    shutdown: impl std::future::Future<Output = ()>,
    ready: impl FnOnce(std::net::SocketAddr),
) -> Result<(), AgentError> {
    run_with(cfg, Shared::new(), spawn_cycle, shutdown, ready).await
}

/// [`run`] on `shared`, with the cycle thread started by `spawn` (tests start one that fails).
async fn run_with<S>(
    cfg: crate::edge::config::EdgeConfig,
    shared: Arc<Shared>,
    spawn: S,
    shutdown: impl std::future::Future<Output = ()>,
    ready: impl FnOnce(std::net::SocketAddr),
) -> Result<(), AgentError>
where
    S: FnOnce(
            &crate::edge::config::EdgeConfig,
            Arc<Shared>,
        ) -> Result<std::thread::JoinHandle<()>, AgentError>
        + Send
        + 'static,
{
    let client = client_config(&cfg)?;
    let listener = tokio::net::TcpListener::bind(&cfg.control_listen)
        .await
        .map_err(|source| AgentError::Control {
            addr: cfg.control_listen.clone(),
            source,
        })?;
    let control_addr = listener
        .local_addr()
        .map_err(|source| AgentError::Control {
            addr: cfg.control_listen.clone(),
            source,
        })?;
    let token = match &cfg.operator_token_file {
        Some(path) => operator_auth::OperatorToken::read(path),
        None => operator_auth::OperatorToken::create(&operator_auth::default_token_path(
            control_addr.port(),
        )),
    }
    .map_err(|e| AgentError::Config(format!("the operator token: {e}")))?;
    tracing::info!(
        control = %control_addr,
        token_file = %cfg.operator_token_file.clone().unwrap_or_else(|| operator_auth::default_token_path(control_addr.port())).display(),
        "operator endpoint: GET /status, POST /arm (with the operator token), POST /stop, GET /metrics"
    );
    // The bring-up blocks its thread until every drive is ready or one failed.
    let thread = {
        let (cfg, shared) = (cfg.clone(), shared.clone());
        tokio::task::spawn_blocking(move || spawn(&cfg, shared))
            .await
            .map_err(|e| AgentError::Thread(e.to_string()))??
    };
    tracing::info!(
        drives = cfg.joints.len(),
        "every drive ready; disarmed until an arm"
    );
    ready(control_addr);
    let link_cfg = link::LinkConfig::from_edge(&cfg, client);
    let (handovers, experiments) = match &cfg.experiments {
        None => (None, None),
        Some(arm) => {
            let (tx, rx) = tokio::sync::mpsc::channel(1);
            let ctx = experiments::RunContext {
                arm: arm.clone(),
                envelope: cfg.envelope,
                link: link_cfg.clone(),
                shared: shared.clone(),
                handovers: tx,
            };
            (Some(rx), Some(tokio::spawn(experiments::run(ctx))))
        }
    };
    // One below the cycle: on a shared core the cycle comes first.
    let link_priority = cfg.realtime.priority.saturating_sub(1);
    let link = link::spawn_thread(link_cfg, shared.clone(), handovers, link_priority)
        .map_err(|e| AgentError::Thread(format!("the link thread: {e}")))?;
    let control = tokio::spawn(operator::serve(listener, shared.clone(), token));
    let stats = tokio::spawn(log_stats(shared.clone()));
    let limit = watchdog::stall_limit(std::time::Duration::from_millis(u64::from(cfg.cycle_ms)));
    let fault = tokio::select! {
        () = shutdown => None,
        f = watchdog::watch(&shared, &thread, limit) => Some(f),
    };
    if let Some(mut f) = fault {
        shared.set_cycle_fault(f);
        tokio::time::sleep(FAULT_GRACE).await;
        // A panicking thread stands still while its panic is reported (a backtrace can take
        // longer than the stall limit): once it has ended, say what it was.
        if thread.is_finished() {
            f = watchdog::CycleFault::Died;
            shared.set_cycle_fault(f);
        }
        tracing::error!(
            reason = %f,
            heartbeat_timeout_ms = cfg.setup.heartbeat_timeout_ms,
            "cycle thread faulted: the drives no longer hear the agent, their heartbeat consumers quick-stop them; exiting"
        );
    }
    shared.shutdown.store(true, Ordering::Release);
    if fault.is_none() || thread.is_finished() {
        if let Ok(Err(panic)) = tokio::task::spawn_blocking(move || thread.join()).await {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            tracing::error!(panic = %what, "the cycle thread panicked");
        }
    }
    // A stuck thread is left behind (joining it could wait for ever); it ends with the process.
    control.abort();
    stats.abort();
    if let Some(x) = experiments {
        x.abort();
    }
    // The link sees the shutdown flag within its poll (20 ms) and ends.
    let _ = tokio::task::spawn_blocking(move || link.join()).await;
    match shared.cycle_fault() {
        Some(f) => Err(AgentError::Cycle(f)),
        None => Ok(()),
    }
}

/// One line a second at info: cycles, misses, stops, bus errors (never per cycle).
async fn log_stats(shared: Arc<Shared>) {
    let mut tick = tokio::time::interval(std::time::Duration::from_secs(1));
    tick.tick().await;
    loop {
        tick.tick().await;
        let s = &shared.stats;
        let phase = shared.phase_name();
        tracing::info!(
            phase,
            link_up = shared.link_up.load(Ordering::Relaxed),
            cycles = s.cycles.load(Ordering::Relaxed),
            misses = s.misses.load(Ordering::Relaxed),
            stops = s.stops.load(Ordering::Relaxed),
            bus_errors = s.bus_errors.load(Ordering::Relaxed),
            overruns = s.overruns.load(Ordering::Relaxed),
            "edge"
        );
    }
}
