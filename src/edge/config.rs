//! The edge agent's config file (`edge.toml`): the agent's node, the cycle, the server, the bus,
//! and per joint its drive's node, units and safety envelope. Parsed and checked as a whole
//! before anything touches a bus; errors name the file, the line and the key.
//!
//! `torqued edge run`, `check` and `bus-load --config` read it. Every key is commented in
//! `examples/edge-epos4.toml` and `examples/edge-sim.toml`, and tabulated in `docs/edge.md`.
//!
//! Every value an error can be about is a `Spanned` field, so its line comes from the parser
//! ([`crate::config_file`]); a key left out points at its table. Each section has its own
//! checking function, in the order the file documents them; the few rules that join two
//! sections (the bus load, the sim-only keys, the experiment poses) run after both are checked.

use std::ops::RangeInclusive;
use std::path::Path;

use serde::Deserialize;
use toml::Spanned;

use crate::canopen::busload::{CycleLoad, Verdict};
use crate::canopen::NodeId;
use crate::cia402::{FaultReaction, QuickStopOption};
use crate::config_file::{KeyError, Source};
use crate::epos4::cst::{self, Feedback};
use crate::epos4::{DriveSetup, JointUnits};
use crate::model::MAX_JOINTS;
use crate::safety::Envelope;
use crate::session::Start;

// The defaults of the keys a file may leave out (documented in examples/edge-*.toml).
const DEFAULT_MAX_MISSES: u32 = 5;
const DEFAULT_HEARTBEAT_TIMEOUT_MS: u16 = 100;
const DEFAULT_HEARTBEAT_PERIOD_MS: u16 = 50;
const DEFAULT_ENABLE_TIMEOUT_MS: u32 = 1000;
const DEFAULT_CONTROL_LISTEN: &str = "127.0.0.1:9310";
const DEFAULT_GAINS: &str = "paper-experiment";
const DEFAULT_TRAJECTORY: &str = "hold";
const DEFAULT_BITRATE_BIT_S: u32 = 1_000_000;
const DEFAULT_SPEED_LIMIT_RAD_S: f64 = 0.5;
const DEFAULT_SETTLE_S: f64 = 0.5;
const DEFAULT_RUN_MARGIN_S: f64 = 5.0;
const DEFAULT_FEEDBACK_TIMEOUT_CYCLES: u32 = 3;

// The bounds of the timing keys, for an arm cycled at 250 Hz – 1 kHz. Each bounds how long a
// fault can leave torque on the drives (docs/edge.md, "Worst-case time to zero torque").

/// The cycle period, ms: 1 kHz down to 250 Hz. Faster does not fit 0x60C2 (whole ms); slower,
/// every watchdog counted in cycles (ride-through, feedback) leaves torque on for longer than
/// the worst-case table promises, and the gain presets were tuned at 2 ms.
const CYCLE_PERIOD_MS: RangeInclusive<u32> = 1..=4;
/// The longest ride-through, max_misses × the period, ms: a stalled link holds a (ramped)
/// torque at most this long. 200 ms is 50 misses at 250 Hz, what the python-canopen drives need
/// (tests/canopen); at 500 Hz the default 5 misses are 10 ms.
const MAX_RIDE_THROUGH_MS: u32 = 200;
/// The drives' consumer timeout on the agent's heartbeat (0x1016), ms: a dead agent's last
/// torque stays on the drives this long. At least 20 ms, so the agent's own heartbeat (a
/// quarter of it, ≥ 5 ms) is never faster than a 4 ms cycle can send it.
const HEARTBEAT_TIMEOUT_MS: RangeInclusive<u16> = 20..=500;
/// The drives' heartbeat period (0x1017), ms: the agent declares a drive lost after 3 of them.
/// At least 10 ms: four drives' heartbeats stay below 3 % of a 1 Mbit/s bus.
const HEARTBEAT_PERIOD_MS: RangeInclusive<u16> = 10..=100;
/// How long an arm may take to enable every drive, ms. The supervisor does not run while
/// enabling (no torque is commanded), so a released brake lets a joint sag for up to this long.
const ENABLE_TIMEOUT_MS: RangeInclusive<u32> = 50..=2000;
/// Consecutive cycles a drive may leave a mapped TPDO unanswered before its feedback counts as
/// lost: at least 1 (one lost frame does not stop the arm), at most 10 (stale q, q̇ for 10
/// periods, 40 ms at 250 Hz).
const FEEDBACK_TIMEOUT_CYCLES: RangeInclusive<u32> = 1..=10;
/// The hold at the start pose before a run and at rest after it, s (under control: no fault
/// hides behind it; the bound keeps a typo from parking the arm for hours).
const SETTLE_S: RangeInclusive<f64> = 0.0..=crate::wire::run_timing::MAX_SETTLE_S;
/// How far past its plan a run may go before the agent aborts it, s: at least a few cycles and
/// the latency of a session's creation; at most ten minutes (the server allows twice this and
/// its own margin before it gives up on the agent).
const RUN_MARGIN_S: RangeInclusive<f64> = 0.1..=crate::wire::run_timing::MAX_RUN_MARGIN_S;

fn default_gains() -> String {
    DEFAULT_GAINS.into()
}
fn default_feedback() -> Feedback {
    Feedback::Full
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileAgent {
    node_id: Spanned<u8>,
    cycle_hz: Spanned<f64>,
    max_misses: Option<Spanned<u32>>,
    feedback_timeout_cycles: Option<Spanned<u32>>,
    heartbeat_timeout_ms: Option<Spanned<u16>>,
    heartbeat_period_ms: Option<Spanned<u16>>,
    enable_timeout_ms: Option<Spanned<u32>>,
    control_listen: Option<Spanned<String>>,
    /// The operator token's file (see `edge::operator_auth`).
    operator_token_file: Option<Spanned<String>>,
    rt_priority: Option<Spanned<u8>>,
    cpu_core: Option<usize>,
    #[serde(default)]
    lock_memory: bool,
    lockstep: Option<Spanned<bool>>,
    arm_on_start: Option<Spanned<bool>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileServer {
    url: Spanned<String>,
    /// "framed" (the default on a unix: url) or "grpc".
    stream: Option<Spanned<String>>,
    token: Option<Spanned<String>>,
    /// The bearer token's file (first line), instead of `token` in this file.
    token_file: Option<Spanned<String>>,
    #[serde(default = "default_gains")]
    gains: String,
    trajectory: Option<Spanned<String>>,
    start: Option<Spanned<String>>,
    ca_file: Option<String>,
    domain: Option<String>,
}

/// Where the CAN frames go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Transport {
    /// Simulated EPOS4 drives on the plant simulator (no hardware).
    Sim,
    /// Linux SocketCAN (`interface = "can0"`).
    Socketcan { interface: String },
    /// slcan over TCP (`address = "127.0.0.1:7000"`), e.g. the user-space bus hub.
    SlcanTcp { address: String },
    /// slcan over a serial device (`device = "/dev/ttyACM0"`).
    SlcanSerial { device: String },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileBus {
    /// sim, socketcan, slcan-tcp or slcan-serial.
    transport: Spanned<String>,
    interface: Option<String>,
    address: Option<String>,
    device: Option<String>,
    bitrate: Option<Spanned<u32>>,
    #[serde(default = "default_feedback")]
    feedback: Feedback,
    /// Run above 80 % bus load anyway.
    #[serde(default)]
    force: bool,
    /// sim only: where the simulated arm starts, rad (default all 0).
    initial_q_rad: Option<Spanned<Vec<f64>>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileJoint {
    node: u8,
    gear_ratio: f64,
    gearbox_efficiency: f64,
    increments_per_motor_turn: f64,
    direction: f64,
    #[serde(default)]
    zero_offset_increments: i32,
    motor_rated_torque_nm: f64,
    torque_limit_nm: f64,
    torque_rate_nm_s: f64,
    position_limits_rad: [f64; 2],
    velocity_limit_rad_s: f64,
    /// The motor torque the joint may demand at most (short peaks), N·m; default 2 × rated.
    motor_peak_torque_nm: Option<f64>,
    /// `hold` or `disable` (default).
    stop: Option<String>,
    /// With `stop = "hold"`: how long the drive stays powered in Quick stop active, s.
    stop_hold_s: Option<f64>,
    /// The quick stop ramp at the joint, rad/s² (written to 0x6085 as motor rpm/s).
    stop_deceleration_rad_s2: Option<f64>,
}

/// How long `stop = "hold"` keeps a stopped drive powered by default, s.
pub const DEFAULT_STOP_HOLD_S: f64 = 1.0;
/// The longest `stop_hold_s`, s: beyond it a stop is a hold, not a stop.
pub const MAX_STOP_HOLD_S: f64 = 60.0;
/// The quick stop ramp at the joint by default, rad/s².
pub const DEFAULT_STOP_DECELERATION_RAD_S2: f64 = 10.0;
/// The default motor peak torque, as a multiple of the rated torque: our policy (the EPOS4's
/// I²t protection lets a motor exceed its nominal current only briefly), not a vendor figure;
/// set `motor_peak_torque_nm` from the motor's datasheet and the drive's peak current.
pub const DEFAULT_PEAK_OVER_RATED: f64 = 2.0;
/// Margin on a `disable` stop's ramp before the agent sends Disable voltage itself, s.
pub const STOP_RAMP_MARGIN_S: f64 = 0.5;

/// How a joint's drive ends a stop (`stop = "hold" | "disable"`). Either way the agent drives
/// it to Switch on disabled (power stage off, brake engaged) in the end, explicitly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StopPolicy {
    /// Quick stop ramp, then Switch on disabled: 0x605A = 2; the agent sends Disable voltage
    /// itself if the drive has not got there within the ramp's time plus a margin.
    Disable,
    /// Quick stop ramp, then powered in Quick stop active for `hold_s` (0x605A = 6), then
    /// Disable voltage. For a joint that must not drop the moment it stops.
    Hold { hold_s: f64 },
}

impl StopPolicy {
    pub fn quick_stop_option(self) -> QuickStopOption {
        match self {
            StopPolicy::Disable => QuickStopOption::QuickStopRamp,
            StopPolicy::Hold { .. } => QuickStopOption::QuickStopRampStay,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            StopPolicy::Disable => "disable",
            StopPolicy::Hold { .. } => "hold",
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileExperiments {
    arm: Spanned<String>,
    speed_limit_rad_s: Option<Spanned<f64>>,
    rest_q_rad: Option<Spanned<Vec<f64>>>,
    settle_s: Option<Spanned<f64>>,
    run_margin_s: Option<Spanned<f64>>,
}

/// The agent's part in remote experiments (`[experiments]`): it registers its arm with the
/// server's `AgentService` and runs the experiments that target it.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentArm {
    /// The name experiments target.
    pub arm: String,
    /// The fastest joint speed of the moves to a run's start pose and back to rest, rad/s.
    pub speed_limit_rad_s: f64,
    /// Where the arm rests between runs, rad.
    pub rest_q_rad: Vec<f64>,
    /// How long the arm holds the start pose before a run, and rest after one, s.
    pub settle_s: f64,
    /// How far past its plan (the moves, the holds, the run) the agent lets a run go before it
    /// aborts it, s ([`crate::wire::run_timing`]).
    pub run_margin_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileEdge {
    agent: Spanned<FileAgent>,
    server: FileServer,
    experiments: Option<Spanned<FileExperiments>>,
    bus: Spanned<FileBus>,
    joint: Vec<Spanned<FileJoint>>,
}

/// One joint: its drive, its units and how it stops.
#[derive(Debug, Clone, PartialEq)]
pub struct JointConfig {
    pub node: NodeId,
    pub units: JointUnits,
    pub stop: StopPolicy,
    /// The quick stop ramp at the joint, rad/s².
    pub stop_deceleration_rad_s2: f64,
    /// The most motor torque the joint may demand, N·m (the envelope's limit stays below it
    /// through gear and efficiency).
    pub motor_peak_torque_nm: f64,
    /// The joint's velocity limit, rad/s (bounds a `disable` stop's ramp time).
    pub velocity_limit_rad_s: f64,
}

impl JointConfig {
    /// The torque the drive can deliver at the joint, N·m: the motor's peak torque through
    /// gear and efficiency.
    pub fn deliverable_torque_nm(&self) -> f64 {
        self.motor_peak_torque_nm * self.units.gear_ratio * self.units.gearbox_efficiency
    }

    /// The rated (continuous) torque at the joint, N·m.
    pub fn rated_joint_torque_nm(&self) -> f64 {
        self.units.motor_rated_torque_nm * self.units.gear_ratio * self.units.gearbox_efficiency
    }

    /// The output current limit to write (0x3001.02) as a multiple of the nominal current:
    /// the envelope's torque limit over the rated torque at the joint.
    pub fn current_limit_ratio(&self) -> f64 {
        self.units.torque_limit_nm / self.rated_joint_torque_nm()
    }

    /// The quick stop ramp as the drive counts it (0x6085): motor rpm/s, at least 1.
    pub fn quick_stop_deceleration_rpm_s(&self) -> u32 {
        let rpm_s =
            self.stop_deceleration_rad_s2 * self.units.gear_ratio * 60.0 / std::f64::consts::TAU;
        rpm_s.round().clamp(1.0, f64::from(u32::MAX)) as u32
    }

    /// How long a stop may keep this drive powered before the agent sends Disable voltage, s:
    /// the hold time, or the ramp from the velocity limit plus a margin.
    pub fn powered_stop_s(&self) -> f64 {
        match self.stop {
            StopPolicy::Hold { hold_s } => hold_s,
            StopPolicy::Disable => {
                self.velocity_limit_rad_s / self.stop_deceleration_rad_s2 + STOP_RAMP_MARGIN_S
            }
        }
    }

    /// The drive's setup: the agent's common settings with this joint's stop.
    pub fn drive_setup(&self, common: &DriveSetup) -> DriveSetup {
        DriveSetup {
            quick_stop_option: self.stop.quick_stop_option(),
            quick_stop_deceleration_rpm_s: self.quick_stop_deceleration_rpm_s(),
            ..*common
        }
    }
}

/// Real-time settings of the cycle thread; each degrades to a logged warning when the host
/// does not permit it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Realtime {
    /// SCHED_FIFO priority 1..=99; 0 leaves the thread under the normal scheduler. The link's
    /// thread runs one below it (`edge::link::spawn_thread`; at 1, the link stays normal).
    pub priority: u8,
    /// Pin the cycle thread to this core.
    pub cpu_core: Option<usize>,
    /// mlockall(MCL_CURRENT | MCL_FUTURE): no page faults in the cycle.
    pub lock_memory: bool,
}

/// A checked edge config.
#[derive(Debug, Clone, PartialEq)]
pub struct EdgeConfig {
    pub agent_node: NodeId,
    pub cycle_hz: f64,
    pub cycle_ms: u8,
    pub max_misses: u32,
    /// Consecutive cycles a drive may leave a mapped TPDO (TPDO1, and TPDO2 with full feedback)
    /// unanswered before the arm stops for lost feedback.
    pub feedback_timeout_cycles: u32,
    /// How long an arm may take to bring every drive to Operation enabled.
    pub enable_timeout_ms: u32,
    /// The agent's control endpoint (status, arm, stop, metrics): loopback only (it has no TLS).
    pub control_listen: String,
    /// The operator token's file (`POST /arm` needs the token); `None`: the agent makes one at
    /// start (`edge::operator_auth::default_token_path`).
    pub operator_token_file: Option<std::path::PathBuf>,
    pub realtime: Realtime,
    /// sim only: each cycle waits for the server's torque instead of the clock (deterministic).
    pub lockstep: bool,
    /// sim only: arm as soon as the drives and the session are ready.
    pub arm_on_start: bool,
    pub server_url: String,
    /// How the Control stream goes: framed on a `unix:` url (the default there), gRPC otherwise.
    pub server_stream: ServerStream,
    /// TLS: the CA that signed the server's certificate, and the name to check.
    pub ca_file: Option<String>,
    pub domain: Option<String>,
    /// The session's initial reference: `hold` (stay where the arm is) or a benchmark case.
    pub trajectory: String,
    /// How the session's start and every arm meet the reference (`from-state` by default).
    pub start: Start,
    /// sim only: the simulated arm's initial angles, rad.
    pub sim_initial_q_rad: Vec<f64>,
    pub token: Option<String>,
    pub gains: String,
    pub transport: Transport,
    pub bitrate: u32,
    pub feedback: Feedback,
    pub force: bool,
    pub joints: Vec<JointConfig>,
    pub envelope: Envelope,
    /// What every drive is set up with.
    pub setup: DriveSetup,
    /// `None`: the agent takes no experiments.
    pub experiments: Option<ExperimentArm>,
}

/// A config that cannot be used: `file:line: key: reason`.
pub type EdgeConfigError = KeyError;

/// `[agent]`, checked.
struct Agent {
    node: NodeId,
    cycle_hz: f64,
    cycle_ms: u8,
    max_misses: u32,
    feedback_timeout_cycles: u32,
    heartbeat_timeout_ms: u16,
    heartbeat_period_ms: u16,
    enable_timeout_ms: u32,
    control_listen: String,
    operator_token_file: Option<std::path::PathBuf>,
    realtime: Realtime,
}

/// How the agent's Control stream reaches the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServerStream {
    /// A gRPC Control stream (any url).
    Grpc,
    /// The framed Control stream over the server's Unix socket (`crate::wire::frames`): the
    /// same messages without HTTP/2, for a server on this host. Sessions are still created over
    /// gRPC on the same socket.
    Framed,
}

/// `[server]`, checked.
struct Server {
    url: String,
    stream: ServerStream,
    trajectory: String,
    start: Start,
    token: Option<String>,
}

/// `[bus]`, checked.
struct Bus {
    transport: Transport,
    bitrate_bit_s: u32,
}

/// The value of an optional key, or its default.
fn or_default<T: Clone>(value: Option<&Spanned<T>>, default: T) -> T {
    value.map_or(default, |v| v.get_ref().clone())
}

impl EdgeConfig {
    pub fn load(path: &Path) -> Result<Self, EdgeConfigError> {
        let shown = path.display().to_string();
        let text = crate::config_file::read(path).map_err(|e| KeyError {
            path: shown.clone(),
            line: 1,
            key: "file".into(),
            reason: format!("cannot read: {}", e.source),
        })?;
        Self::parse(&text, &shown)
    }

    pub fn parse(text: &str, path: &str) -> Result<Self, EdgeConfigError> {
        let src = Source::new(path, text);
        let f: FileEdge = src
            .parse()
            .map_err(|e| src.at_line(e.line, "syntax", e.message))?;
        let agent = agent(&src, &f.agent)?;
        let server = server(&src, &f.server)?;
        let (joints, envelope) = joints(&src, &f.joint, agent.node)?;
        let bus = bus(&src, &f.bus, agent.cycle_hz, joints.len())?;
        let sim_initial_q_rad = sim_only(
            &src,
            f.agent.get_ref(),
            &f.bus,
            &bus.transport,
            joints.len(),
        )?;
        let experiments = f
            .experiments
            .as_ref()
            .map(|x| experiments(&src, x, &envelope))
            .transpose()?;
        let token = server.token;
        let FileServer {
            gains,
            ca_file,
            domain,
            ..
        } = f.server;
        let file_bus = f.bus.into_inner();
        let file_agent = f.agent.into_inner();
        Ok(Self {
            experiments,
            enable_timeout_ms: agent.enable_timeout_ms,
            control_listen: agent.control_listen,
            operator_token_file: agent.operator_token_file,
            realtime: agent.realtime,
            lockstep: or_default(file_agent.lockstep.as_ref(), false),
            arm_on_start: or_default(file_agent.arm_on_start.as_ref(), false),
            ca_file,
            domain,
            trajectory: server.trajectory,
            start: server.start,
            sim_initial_q_rad,
            agent_node: agent.node,
            cycle_hz: agent.cycle_hz,
            cycle_ms: agent.cycle_ms,
            max_misses: agent.max_misses,
            feedback_timeout_cycles: agent.feedback_timeout_cycles,
            server_url: server.url,
            server_stream: server.stream,
            token,
            gains,
            transport: bus.transport,
            bitrate: bus.bitrate_bit_s,
            feedback: file_bus.feedback,
            force: file_bus.force,
            joints,
            envelope,
            // Each joint's stop settings are its own (`JointConfig::drive_setup`); these are
            // the default policy's.
            setup: DriveSetup {
                quick_stop_option: StopPolicy::Disable.quick_stop_option(),
                fault_reaction: FaultReaction::QuickStopRamp,
                quick_stop_deceleration_rpm_s: 10_000,
                master_node: agent.node,
                heartbeat_timeout_ms: agent.heartbeat_timeout_ms,
                heartbeat_period_ms: agent.heartbeat_period_ms,
                cycle_ms: agent.cycle_ms,
            },
        })
    }

    /// The bus load of this config's cyclic exchange.
    pub fn bus_load(&self) -> CycleLoad {
        cst::cycle_load(self.joints.len(), self.feedback)
    }
}

/// `[agent]`: the agent's node, the cycle, the heartbeats and the cycle thread.
fn agent(src: &Source<'_>, table: &Spanned<FileAgent>) -> Result<Agent, KeyError> {
    let agent_line = src.line_of(table);
    let a = table.get_ref();
    let node = NodeId::new(*a.node_id.get_ref())
        .map_err(|e| src.at(&a.node_id, "agent.node_id", e.to_string()))?;
    let cycle_hz = *a.cycle_hz.get_ref();
    let period_ms = 1000.0 / cycle_hz;
    let (lo_ms, hi_ms) = (*CYCLE_PERIOD_MS.start(), *CYCLE_PERIOD_MS.end());
    if !(cycle_hz.is_finite()
        && (period_ms - period_ms.round()).abs() < 1e-9
        && (f64::from(lo_ms)..=f64::from(hi_ms)).contains(&period_ms.round()))
    {
        return Err(src.at(
            &a.cycle_hz,
            "agent.cycle_hz",
            format!(
                "{cycle_hz} Hz: the period must be a whole number of ms (the EPOS4's \
                 interpolation period 0x60C2 counts ms) in {lo_ms}..={hi_ms} ms: 1000, 500 or 250"
            ),
        ));
    }
    let cycle_ms = period_ms.round() as u8;
    let max_misses = bounded(
        src,
        a.max_misses.as_ref(),
        DEFAULT_MAX_MISSES,
        &(0..=MAX_RIDE_THROUGH_MS / u32::from(cycle_ms)),
        agent_line,
        "agent.max_misses",
        &format!(
            "a stalled link holds a ramped torque for max_misses × {cycle_ms} ms, at most \
             {MAX_RIDE_THROUGH_MS} ms"
        ),
    )?;
    let feedback_timeout_cycles = bounded(
        src,
        a.feedback_timeout_cycles.as_ref(),
        DEFAULT_FEEDBACK_TIMEOUT_CYCLES,
        &FEEDBACK_TIMEOUT_CYCLES,
        agent_line,
        "agent.feedback_timeout_cycles",
        "cycles of stale position or velocity before a stop",
    )?;
    // The defaults are > 0, so a zero was written: point at the one that is.
    for heartbeat_ms in [&a.heartbeat_timeout_ms, &a.heartbeat_period_ms]
        .into_iter()
        .flatten()
    {
        if *heartbeat_ms.get_ref() == 0 {
            return Err(src.at(heartbeat_ms, "agent.heartbeat_*_ms", "must be > 0"));
        }
    }
    let heartbeat_timeout_ms = bounded(
        src,
        a.heartbeat_timeout_ms.as_ref(),
        DEFAULT_HEARTBEAT_TIMEOUT_MS,
        &HEARTBEAT_TIMEOUT_MS,
        agent_line,
        "agent.heartbeat_timeout_ms",
        "a dead agent's last torque stays on the drives this long",
    )?;
    let heartbeat_period_ms = bounded(
        src,
        a.heartbeat_period_ms.as_ref(),
        DEFAULT_HEARTBEAT_PERIOD_MS,
        &HEARTBEAT_PERIOD_MS,
        agent_line,
        "agent.heartbeat_period_ms",
        "a drive is declared lost after 3 periods without its heartbeat",
    )?;
    let rt_priority = or_default(a.rt_priority.as_ref(), 0);
    if let Some(p) = a.rt_priority.as_ref().filter(|p| *p.get_ref() > 99) {
        return Err(src.at(
            p,
            "agent.rt_priority",
            format!("{rt_priority}: SCHED_FIFO priorities are 1..=99 (0 = off)"),
        ));
    }
    if let Some(t) = a.enable_timeout_ms.as_ref().filter(|t| *t.get_ref() == 0) {
        return Err(src.at(t, "agent.enable_timeout_ms", "must be > 0"));
    }
    let enable_timeout_ms = bounded(
        src,
        a.enable_timeout_ms.as_ref(),
        DEFAULT_ENABLE_TIMEOUT_MS,
        &ENABLE_TIMEOUT_MS,
        agent_line,
        "agent.enable_timeout_ms",
        "the arm is unsupervised while its drives are enabled",
    )?;
    let control_listen = or_default(a.control_listen.as_ref(), DEFAULT_CONTROL_LISTEN.into());
    if let Some(c) = a.control_listen.as_ref() {
        match c.get_ref().parse::<std::net::SocketAddr>() {
            Err(_) => {
                return Err(src.at(
                    c,
                    "agent.control_listen",
                    format!("'{control_listen}' is not HOST:PORT"),
                ))
            }
            // No TLS on the operator endpoint: a token sent over a network would be anybody's.
            Ok(addr) if !addr.ip().is_loopback() => {
                return Err(src.at(
                    c,
                    "agent.control_listen",
                    format!(
                        "'{control_listen}' is not a loopback address: the operator endpoint \
                         has no TLS, so it listens on loopback only (reach it with `docker \
                         compose exec` or an SSH tunnel)"
                    ),
                ))
            }
            Ok(_) => {}
        }
    }
    let operator_token_file = match a.operator_token_file.as_ref() {
        None => None,
        Some(f) => {
            let path = std::path::PathBuf::from(f.get_ref());
            // Checked now, so a token nobody can use is a config error, not a surprise at arm.
            crate::edge::operator_auth::OperatorToken::read(&path)
                .map_err(|e| src.at(f, "agent.operator_token_file", e.to_string()))?;
            Some(path)
        }
    };
    Ok(Agent {
        node,
        cycle_hz,
        cycle_ms,
        max_misses,
        feedback_timeout_cycles,
        heartbeat_timeout_ms,
        heartbeat_period_ms,
        enable_timeout_ms,
        control_listen,
        operator_token_file,
        realtime: Realtime {
            priority: rt_priority,
            cpu_core: a.cpu_core,
            lock_memory: a.lock_memory,
        },
    })
}

/// An optional key's value, or its default; refused outside `bounds` (`why` says what the
/// bound protects), at the key's line, or at its table's when the default is what is out.
fn bounded<T>(
    src: &Source<'_>,
    value: Option<&Spanned<T>>,
    default: T,
    bounds: &RangeInclusive<T>,
    table_line: usize,
    key: &str,
    why: &str,
) -> Result<T, KeyError>
where
    T: Copy + PartialOrd + std::fmt::Display,
{
    let v = value.map_or(default, |v| *v.get_ref());
    if bounds.contains(&v) {
        return Ok(v);
    }
    Err(src.at_line(
        src.line_or(value, table_line),
        key,
        format!(
            "{v}: must be in {}..={} ({why})",
            bounds.start(),
            bounds.end()
        ),
    ))
}

/// `[server]`: where the session is opened, and its initial reference.
fn server(src: &Source<'_>, s: &FileServer) -> Result<Server, KeyError> {
    let url = s.url.get_ref();
    let unix = crate::wire::unix_path(url).is_some();
    if !url.starts_with("http://") && !url.starts_with("https://") && !unix {
        return Err(src.at(
            &s.url,
            "server.url",
            format!("'{url}' is not http://HOST:PORT, https://HOST:PORT or unix:PATH"),
        ));
    }
    let trajectory = or_default(s.trajectory.as_ref(), DEFAULT_TRAJECTORY.into());
    if let Some(t) = s.trajectory.as_ref() {
        let traj = t.get_ref().as_str();
        if traj != "hold" && !crate::trajectory::Case::PRESETS.contains(&traj) {
            return Err(src.at(
                t,
                "server.trajectory",
                format!(
                    "'{traj}': hold, or one of {}",
                    crate::trajectory::Case::PRESETS.join(", ")
                ),
            ));
        }
    }
    let start = match s.start.as_ref() {
        None => Start::FromState,
        Some(v) => Start::from_name(v.get_ref()).ok_or_else(|| {
            src.at(
                v,
                "server.start",
                format!(
                    "'{}': {} (from-state: every arm starts from where the arm is)",
                    v.get_ref(),
                    Start::NAMES.join(" or ")
                ),
            )
        })?,
    };
    let token = match (s.token.as_ref(), s.token_file.as_ref()) {
        (Some(_), Some(f)) => {
            return Err(src.at(f, "server.token_file", "give token or token_file, not both"))
        }
        (Some(t), None) => Some((t, t.get_ref().clone())),
        (None, Some(f)) => {
            let path = std::path::Path::new(f.get_ref());
            let read = std::fs::read_to_string(path)
                .map_err(|e| src.at(f, "server.token_file", e.to_string()))?;
            let token = read.lines().next().unwrap_or("").trim().to_string();
            if token.is_empty() {
                return Err(src.at(f, "server.token_file", "empty: the first line is the token"));
            }
            Some((f, token))
        }
        (None, None) => None,
    };
    if let Some((at, _)) = &token {
        if url.starts_with("http://") && !crate::client::is_loopback_url(url) {
            return Err(src.at(
                *at,
                "server.token",
                format!(
                    "a bearer token over plain http to '{url}' is readable by anyone on the \
                     network: use https (with ca_file) or a loopback url"
                ),
            ));
        }
    }
    let stream = match s.stream.as_ref().map(|v| (v, v.get_ref().as_str())) {
        None if unix => ServerStream::Framed,
        None | Some((_, "grpc")) => ServerStream::Grpc,
        Some((_, "framed")) if unix => ServerStream::Framed,
        Some((v, "framed")) => {
            return Err(src.at(
                v,
                "server.stream",
                format!(
                    "framed: only over the server's Unix socket (a unix:PATH url), not '{url}'"
                ),
            ))
        }
        Some((v, other)) => {
            return Err(src.at(
                v,
                "server.stream",
                format!("'{other}': framed (a unix: url's default) or grpc"),
            ))
        }
    };
    Ok(Server {
        url: url.clone(),
        stream,
        trajectory,
        start,
        token: token.map(|(_, t)| t),
    })
}

/// `[[joint]]`: per joint its drive, its units and its envelope. A joint's errors point at its
/// `[[joint]]` header: the key names the joint by index, and the header is where that index is
/// told apart (the tables are alike).
fn joints(
    src: &Source<'_>,
    tables: &[Spanned<FileJoint>],
    agent_node: NodeId,
) -> Result<(Vec<JointConfig>, Envelope), KeyError> {
    let n = tables.len();
    if !(1..=MAX_JOINTS).contains(&n) {
        // One too many: the first table beyond the limit.
        let line = tables.get(MAX_JOINTS).map_or(1, |t| src.line_of(t));
        return Err(src.at_line(
            line,
            "joint",
            format!("{n} [[joint]] tables; between 1 and {MAX_JOINTS} are supported"),
        ));
    }
    let mut envelope = Envelope::uniform(n, 1.0, 1.0, (-1.0, 1.0), 1.0);
    let mut joints = Vec::with_capacity(n);
    for (j, table) in tables.iter().enumerate() {
        let line = src.line_of(table);
        let fj = table.get_ref();
        let key = |k: &str| format!("joint[{j}].{k}");
        let node =
            NodeId::new(fj.node).map_err(|e| src.at_line(line, key("node"), e.to_string()))?;
        if node == agent_node {
            return Err(src.at_line(
                line,
                key("node"),
                format!("{node} is the agent's own node id"),
            ));
        }
        if let Some(other) = joints.iter().position(|o: &JointConfig| o.node == node) {
            return Err(src.at_line(
                line,
                key("node"),
                format!("{node} is already joint[{other}]'s"),
            ));
        }
        let units = JointUnits {
            gear_ratio: fj.gear_ratio,
            gearbox_efficiency: fj.gearbox_efficiency,
            increments_per_motor_turn: fj.increments_per_motor_turn,
            direction: fj.direction,
            zero_offset_increments: fj.zero_offset_increments,
            motor_rated_torque_nm: fj.motor_rated_torque_nm,
            torque_limit_nm: fj.torque_limit_nm,
        };
        units
            .validate(&format!("joint[{j}]"))
            .map_err(|e| src.at_line(line, e.field, e.reason))?;
        let bad = |k: &str, reason: String| src.at_line(line, key(k), reason);
        let stop = match fj.stop.as_deref() {
            None | Some("disable") => {
                if fj.stop_hold_s.is_some() {
                    return Err(bad("stop_hold_s", "only with stop = \"hold\"".into()));
                }
                StopPolicy::Disable
            }
            Some("hold") => {
                let hold_s = fj.stop_hold_s.unwrap_or(DEFAULT_STOP_HOLD_S);
                if !(0.0..=MAX_STOP_HOLD_S).contains(&hold_s) {
                    return Err(bad(
                        "stop_hold_s",
                        format!("must be in 0..={MAX_STOP_HOLD_S} s, got {hold_s}"),
                    ));
                }
                StopPolicy::Hold { hold_s }
            }
            Some(other) => {
                return Err(bad(
                    "stop",
                    format!("\"{other}\": expected \"hold\" or \"disable\""),
                ))
            }
        };
        let decel = fj
            .stop_deceleration_rad_s2
            .unwrap_or(DEFAULT_STOP_DECELERATION_RAD_S2);
        if !(decel.is_finite() && decel > 0.0) {
            return Err(bad(
                "stop_deceleration_rad_s2",
                format!("must be finite and > 0, got {decel}"),
            ));
        }
        let rated = fj.motor_rated_torque_nm;
        let peak = fj
            .motor_peak_torque_nm
            .unwrap_or(DEFAULT_PEAK_OVER_RATED * rated);
        if !(peak.is_finite() && peak >= rated) {
            return Err(bad(
                "motor_peak_torque_nm",
                format!("must be finite and ≥ motor_rated_torque_nm ({rated}), got {peak}"),
            ));
        }
        let joint = JointConfig {
            node,
            units,
            stop,
            stop_deceleration_rad_s2: decel,
            motor_peak_torque_nm: peak,
            velocity_limit_rad_s: fj.velocity_limit_rad_s,
        };
        if fj.torque_limit_nm > joint.deliverable_torque_nm() {
            return Err(bad(
                "torque_limit_nm",
                format!(
                    "{} N·m is more than the drive can deliver: motor peak {peak} N·m × gear {} × \
                     efficiency {} = {:.2} N·m ({:.1}× the rated {:.2} N·m at the joint); lower \
                     the limit or set motor_peak_torque_nm from the motor's datasheet",
                    fj.torque_limit_nm,
                    fj.gear_ratio,
                    fj.gearbox_efficiency,
                    joint.deliverable_torque_nm(),
                    fj.torque_limit_nm / joint.rated_joint_torque_nm(),
                    joint.rated_joint_torque_nm(),
                ),
            ));
        }
        envelope.torque_limit_nm[j] = fj.torque_limit_nm;
        envelope.torque_rate_limit_nm_s[j] = fj.torque_rate_nm_s;
        envelope.position_limits_rad[j] = (fj.position_limits_rad[0], fj.position_limits_rad[1]);
        envelope.velocity_limit_rad_s[j] = fj.velocity_limit_rad_s;
        joints.push(joint);
    }
    envelope.validate().map_err(|e| {
        // The count was checked above, so a `dof` error cannot reach here; line 1 if it did.
        let line = e
            .joint
            .and_then(|j| tables.get(j))
            .map_or(1, |t| src.line_of(t));
        src.at_line(line, e.field(), e.reason)
    })?;
    Ok((joints, envelope))
}

/// `[bus]`: the transport, its bit rate, and whether the cycle fits on it.
fn bus(
    src: &Source<'_>,
    table: &Spanned<FileBus>,
    cycle_hz: f64,
    joint_count: usize,
) -> Result<Bus, KeyError> {
    let bus_line = src.line_of(table);
    let b = table.get_ref();
    let kind = b.transport.get_ref();
    // A transport's own key that was left out: at the [bus] header, where it belongs.
    let need = |v: &Option<String>, k: &str| {
        v.clone().ok_or_else(|| {
            src.at_line(
                bus_line,
                format!("bus.{k}"),
                format!("required for transport = \"{kind}\""),
            )
        })
    };
    let transport = match kind.as_str() {
        "sim" => Transport::Sim,
        "socketcan" => Transport::Socketcan {
            interface: need(&b.interface, "interface")?,
        },
        "slcan-tcp" => Transport::SlcanTcp {
            address: need(&b.address, "address")?,
        },
        "slcan-serial" => Transport::SlcanSerial {
            device: need(&b.device, "device")?,
        },
        other => {
            return Err(src.at(
                &b.transport,
                "bus.transport",
                format!("'{other}': one of sim, socketcan, slcan-tcp, slcan-serial"),
            ))
        }
    };
    let bitrate_bit_s = or_default(b.bitrate.as_ref(), DEFAULT_BITRATE_BIT_S);
    if crate::canopen::slcan::bitrate_command(bitrate_bit_s).is_none() {
        return Err(src.at_line(
            src.line_or(b.bitrate.as_ref(), bus_line),
            "bus.bitrate",
            format!("{bitrate_bit_s} bit/s is not a CAN bit rate (10k … 1M)"),
        ));
    }
    let load = cst::cycle_load(joint_count, b.feedback);
    let bitrate = f64::from(bitrate_bit_s);
    if load.verdict(cycle_hz, bitrate) == Verdict::Refuse && !b.force {
        return Err(src.at_line(
            bus_line,
            "bus",
            format!(
                "{:.1} % worst-case load at {cycle_hz} Hz on {bitrate_bit_s} bit/s (above 80 %): \
                 lower agent.cycle_hz, set feedback = \"minimal\", split the bus, or set \
                 force = true",
                100.0 * load.fraction(cycle_hz, bitrate),
            ),
        ));
    }
    Ok(Bus {
        transport,
        bitrate_bit_s,
    })
}

/// The keys that only a simulated bus may set; the simulated arm's initial angles.
fn sim_only(
    src: &Source<'_>,
    a: &FileAgent,
    table: &Spanned<FileBus>,
    transport: &Transport,
    joint_count: usize,
) -> Result<Vec<f64>, KeyError> {
    let b = table.get_ref();
    if *transport != Transport::Sim {
        let on = |v: &Option<Spanned<bool>>| v.as_ref().filter(|v| *v.get_ref()).map(|v| v.span());
        for (set, key) in [
            (on(&a.lockstep), "agent.lockstep"),
            (on(&a.arm_on_start), "agent.arm_on_start"),
            (
                b.initial_q_rad.as_ref().map(|v| v.span()),
                "bus.initial_q_rad",
            ),
        ] {
            if let Some(span) = set {
                return Err(src.at_line(
                    src.line(span),
                    key,
                    "only with transport = \"sim\" (a real arm is armed by an operator, on the \
                     clock)",
                ));
            }
        }
    }
    let q_rad = or_default(b.initial_q_rad.as_ref(), vec![0.0; joint_count]);
    if q_rad.len() != joint_count || q_rad.iter().any(|q| !q.is_finite()) {
        return Err(src.at_line(
            src.line_or(b.initial_q_rad.as_ref(), src.line_of(table)),
            "bus.initial_q_rad",
            format!("{joint_count} finite angles, one per [[joint]]"),
        ));
    }
    Ok(q_rad)
}

/// `[experiments]`: the arm's name, and the moves between runs inside the joints' envelope.
fn experiments(
    src: &Source<'_>,
    table: &Spanned<FileExperiments>,
    envelope: &Envelope,
) -> Result<ExperimentArm, KeyError> {
    let table_line = src.line_of(table);
    let x = table.get_ref();
    let n = envelope.dof;
    let key = |k: &str| format!("experiments.{k}");
    crate::wire::arm_name::check_arm_name(x.arm.get_ref())
        .map_err(|r| src.at(&x.arm, key("arm"), r))?;
    let slowest_rad_s = envelope.velocity_limit_rad_s[..n]
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    let speed_limit_rad_s = or_default(x.speed_limit_rad_s.as_ref(), DEFAULT_SPEED_LIMIT_RAD_S);
    if !(speed_limit_rad_s.is_finite()
        && speed_limit_rad_s > 0.0
        && speed_limit_rad_s < slowest_rad_s)
    {
        return Err(src.at_line(
            src.line_or(x.speed_limit_rad_s.as_ref(), table_line),
            key("speed_limit_rad_s"),
            format!(
                "{speed_limit_rad_s} rad/s: must be > 0 and below every joint's \
                 velocity_limit_rad_s ({slowest_rad_s})"
            ),
        ));
    }
    let rest_q_rad = or_default(x.rest_q_rad.as_ref(), vec![0.0; n]);
    let inside = rest_q_rad.len() == n
        && rest_q_rad.iter().enumerate().all(|(j, q)| {
            let (lo, hi) = envelope.position_limits_rad[j];
            q.is_finite() && *q > lo && *q < hi
        });
    if !inside {
        return Err(src.at_line(
            src.line_or(x.rest_q_rad.as_ref(), table_line),
            key("rest_q_rad"),
            format!("{n} angles, each inside its joint's position_limits_rad"),
        ));
    }
    // NaN and ±∞ are outside every range.
    let settle_s = bounded(
        src,
        x.settle_s.as_ref(),
        DEFAULT_SETTLE_S,
        &SETTLE_S,
        table_line,
        &key("settle_s"),
        "the hold at the start pose and at rest, s",
    )?;
    let run_margin_s = bounded(
        src,
        x.run_margin_s.as_ref(),
        DEFAULT_RUN_MARGIN_S,
        &RUN_MARGIN_S,
        table_line,
        &key("run_margin_s"),
        "how far past its plan a run may go before it is aborted, s",
    )?;
    Ok(ExperimentArm {
        arm: x.arm.get_ref().clone(),
        speed_limit_rad_s,
        rest_q_rad,
        settle_s,
        run_margin_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example(name: &str) -> String {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("examples")
            .join(name);
        std::fs::read_to_string(p).unwrap()
    }

    #[test]
    fn the_example_configs_load() {
        let real = EdgeConfig::parse(&example("edge-epos4.toml"), "edge-epos4.toml").unwrap();
        assert_eq!(real.joints.len(), 4);
        assert_eq!(real.cycle_ms, 2);
        assert_eq!(
            real.transport,
            Transport::Socketcan {
                interface: "can0".into()
            }
        );
        let sim = EdgeConfig::parse(&example("edge-sim.toml"), "edge-sim.toml").unwrap();
        assert_eq!(sim.transport, Transport::Sim);
        assert_eq!(sim.setup.master_node, sim.agent_node);
        // A real arm takes remote experiments only when its config says so.
        assert_eq!(real.experiments, None);
        let x = sim.experiments.unwrap();
        assert_eq!((x.arm.as_str(), x.rest_q_rad.len()), ("sim-arm", 4));
    }

    #[test]
    fn the_session_start_defaults_to_from_state_and_is_checked() {
        let text = example("edge-sim.toml");
        let left_out = replace(&text, "start = \"from-state\"", "");
        assert_eq!(
            EdgeConfig::parse(&left_out, "e.toml").unwrap().start,
            Start::FromState
        );
        let given = replace(&text, "start = \"from-state\"", "start = \"as-given\"");
        assert_eq!(
            EdgeConfig::parse(&given, "e.toml").unwrap().start,
            Start::AsGiven
        );
        let bad = replace(&text, "start = \"from-state\"", "start = \"bumpy\"");
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(
            (e.key.as_str(), e.line),
            ("server.start", line_with(&bad, "start = \"bumpy\""))
        );
        assert!(e.reason.contains("from-state or as-given"), "{e}");
    }

    #[test]
    fn the_stream_is_framed_on_a_unix_url_by_default_and_checked() {
        let text = example("edge-sim.toml");
        let http = "url = \"http://127.0.0.1:50051\"";
        let unix = "url = \"unix:/run/torqued/torqued.sock\"";
        let parse = |t: &str| EdgeConfig::parse(t, "e.toml");
        assert_eq!(parse(&text).unwrap().server_stream, ServerStream::Grpc);
        let on_unix = replace(&text, http, unix);
        assert_eq!(parse(&on_unix).unwrap().server_stream, ServerStream::Framed);
        let grpc = replace(&text, http, &format!("{unix}\nstream = \"grpc\""));
        assert_eq!(parse(&grpc).unwrap().server_stream, ServerStream::Grpc);
        let framed = replace(&text, http, &format!("{unix}\nstream = \"framed\""));
        assert_eq!(parse(&framed).unwrap().server_stream, ServerStream::Framed);
        for (bad, says) in [
            (
                replace(&text, http, &format!("{http}\nstream = \"framed\"")),
                "only over the server's Unix socket",
            ),
            (
                replace(&text, http, &format!("{unix}\nstream = \"quic\"")),
                "'quic': framed (a unix: url's default) or grpc",
            ),
        ] {
            let e = parse(&bad).unwrap_err();
            assert_eq!(
                (e.key.as_str(), e.line),
                ("server.stream", line_with(&bad, "stream = "))
            );
            assert!(e.reason.contains(says), "{e}");
        }
    }

    #[test]
    fn the_experiments_section_is_checked() {
        let text = example("edge-sim.toml");
        let bad = |from: &str, to: &str| {
            EdgeConfig::parse(&replace(&text, from, to), "e.toml")
                .unwrap_err()
                .to_string()
        };
        assert!(bad("arm = \"sim-arm\"", "arm = \"sim\"")
            .contains("experiments.arm: \"sim\" is the simulated arm"));
        assert!(bad("speed_limit_rad_s = 0.5", "speed_limit_rad_s = 3.5")
            .contains("below every joint's velocity_limit_rad_s (3)"));
        assert!(bad(
            "rest_q_rad = [0.0, 0.0, 0.0, 0.0]",
            "rest_q_rad = [0.0, 0.0, 9.0, 0.0]"
        )
        .contains("experiments.rest_q_rad: 4 angles"));
    }

    fn replace(text: &str, from: &str, to: &str) -> String {
        assert!(text.contains(from), "{from}");
        text.replacen(from, to, 1)
    }

    #[test]
    fn errors_name_the_file_line_and_key() {
        let base = example("edge-epos4.toml");
        let line_with = |t: &str, s: &str| t.lines().position(|l| l.contains(s)).unwrap() + 1;
        let bad = replace(&base, "cycle_hz = 500", "cycle_hz = 300");
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(
            (e.key.as_str(), e.line),
            ("agent.cycle_hz", line_with(&bad, "cycle_hz = 300"))
        );
        let bad = replace(&base, "cycle_hz = 500", "cycle_hz = 1000");
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(e.key, "bus");
        assert!(e.reason.starts_with("135.5 %"), "{e}");
        let bad = replace(
            &base,
            "gearbox_efficiency = 0.75",
            "gearbox_efficiency = 1.5",
        );
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(e.key, "joint[0].gearbox_efficiency");
        assert!(e.to_string().starts_with("e.toml:"), "{e}");
        let bad = replace(&base, "node = 2", "node = 1");
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(e.key, "joint[1].node");
        assert!(e.reason.contains("already joint[0]"), "{e}");
        let bad = replace(
            &base,
            "position_limits_rad = [-2.0, 2.0]",
            "position_limits_rad = [2.0, -2.0]",
        );
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(e.key, "joint[0].position_limits_rad");
        let bad = replace(&base, "bitrate = 1000000", "bitrate = 1000001");
        assert_eq!(
            EdgeConfig::parse(&bad, "e.toml").unwrap_err().key,
            "bus.bitrate"
        );
        let bad = replace(&base, "gear_ratio = 51.0", "gear_ratoi = 51.0");
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(
            (e.key.as_str(), e.line),
            ("syntax", line_with(&bad, "gear_ratoi"))
        );
    }

    /// The 1-based line of the first line of `text` that contains `s`.
    fn line_with(text: &str, s: &str) -> usize {
        text.lines().position(|l| l.contains(s)).unwrap() + 1
    }

    #[test]
    fn an_invalid_arm_is_reported_at_its_line_not_at_arm_on_start() {
        // [agent]'s arm_on_start comes first and starts with "arm".
        let bad = replace(
            &example("edge-sim.toml"),
            "arm = \"sim-arm\"",
            "arm = \"sim\"",
        );
        assert!(line_with(&bad, "arm_on_start") < line_with(&bad, "arm = \"sim\""));
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(
            (e.key.as_str(), e.line),
            ("experiments.arm", line_with(&bad, "arm = \"sim\""))
        );
    }

    #[test]
    fn a_heartbeat_is_reported_at_its_own_line_not_at_the_other_heartbeat() {
        // heartbeat_timeout_ms comes first and shares "heartbeat" with heartbeat_period_ms.
        let bad = replace(
            &example("edge-epos4.toml"),
            "heartbeat_period_ms = 50",
            "heartbeat_period_ms = 0",
        );
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(
            (e.key.as_str(), e.line, e.reason.as_str()),
            (
                "agent.heartbeat_*_ms",
                line_with(&bad, "heartbeat_period_ms = 0"),
                "must be > 0"
            )
        );
    }

    #[test]
    fn every_timing_key_is_bounded_and_refused_at_its_line() {
        let real = example("edge-epos4.toml");
        let sim = example("edge-sim.toml");
        for (base, from, to, key) in [
            // max_misses + 1 wrapped: a stalled link kept its torque for ever.
            (
                &real,
                "max_misses = 5 ",
                "max_misses = 4294967295 ",
                "agent.max_misses",
            ),
            // 101 × 2 ms = 202 ms of ride-through.
            (
                &real,
                "max_misses = 5 ",
                "max_misses = 101 ",
                "agent.max_misses",
            ),
            // A dead agent's torque on the drives for a minute.
            (
                &real,
                "heartbeat_timeout_ms = 100",
                "heartbeat_timeout_ms = 65535",
                "agent.heartbeat_timeout_ms",
            ),
            (
                &real,
                "heartbeat_timeout_ms = 100",
                "heartbeat_timeout_ms = 5",
                "agent.heartbeat_timeout_ms",
            ),
            (
                &real,
                "heartbeat_period_ms = 50",
                "heartbeat_period_ms = 65535",
                "agent.heartbeat_period_ms",
            ),
            (
                &real,
                "heartbeat_period_ms = 50",
                "heartbeat_period_ms = 1",
                "agent.heartbeat_period_ms",
            ),
            (
                &real,
                "enable_timeout_ms = 1000",
                "enable_timeout_ms = 4294967295",
                "agent.enable_timeout_ms",
            ),
            (
                &real,
                "feedback_timeout_cycles = 3",
                "feedback_timeout_cycles = 0",
                "agent.feedback_timeout_cycles",
            ),
            (
                &real,
                "feedback_timeout_cycles = 3",
                "feedback_timeout_cycles = 11",
                "agent.feedback_timeout_cycles",
            ),
            (
                &sim,
                "settle_s = 0.5",
                "settle_s = 3600.0",
                "experiments.settle_s",
            ),
            (
                &sim,
                "settle_s = 0.5",
                "settle_s = nan",
                "experiments.settle_s",
            ),
            (
                &sim,
                "run_margin_s = 5.0",
                "run_margin_s = 0.0",
                "experiments.run_margin_s",
            ),
        ] {
            let bad = replace(base, from, to);
            let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
            assert_eq!((e.key.as_str(), e.line), (key, line_with(&bad, to)), "{e}");
            assert!(e.reason.contains(": must be in "), "{e}");
        }
    }

    #[test]
    fn the_cycle_rate_is_bounded_to_250_hz_to_1_khz() {
        // 1 kHz is above the bus-load limit with four drives: forced, to see the rate's rule.
        let base = replace(&example("edge-epos4.toml"), "force = false", "force = true");
        for hz in ["1000", "500", "250"] {
            let ok = replace(&base, "cycle_hz = 500", &format!("cycle_hz = {hz}"));
            EdgeConfig::parse(&ok, "e.toml").unwrap();
        }
        for hz in ["200", "100", "4"] {
            let bad = replace(&base, "cycle_hz = 500", &format!("cycle_hz = {hz}"));
            let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
            assert_eq!(e.key, "agent.cycle_hz", "{hz} Hz: {e}");
        }
    }

    #[test]
    fn the_ride_through_bound_follows_the_cycle_period() {
        // 200 ms: 50 misses at 250 Hz (what tests/canopen sets), 200 at 1 kHz.
        let base = replace(&example("edge-epos4.toml"), "force = false", "force = true");
        for (hz, most) in [("250", 50), ("1000", 200)] {
            let at = replace(&base, "cycle_hz = 500", &format!("cycle_hz = {hz}"));
            let ok = replace(&at, "max_misses = 5 ", &format!("max_misses = {most} "));
            assert_eq!(EdgeConfig::parse(&ok, "e.toml").unwrap().max_misses, most);
            let bad = replace(
                &at,
                "max_misses = 5 ",
                &format!("max_misses = {} ", most + 1),
            );
            let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
            assert_eq!(e.key, "agent.max_misses", "{e}");
            assert!(e.reason.contains("at most 200 ms"), "{e}");
        }
    }

    #[test]
    fn feedback_timeout_cycles_defaults_to_three_and_can_be_set() {
        let base = example("edge-epos4.toml");
        let left_out = replace(&base, "feedback_timeout_cycles = 3", "");
        let c = EdgeConfig::parse(&left_out, "e.toml").unwrap();
        assert_eq!(c.feedback_timeout_cycles, 3);
        let set = replace(
            &base,
            "feedback_timeout_cycles = 3",
            "feedback_timeout_cycles = 7",
        );
        let c = EdgeConfig::parse(&set, "e.toml").unwrap();
        assert_eq!(c.feedback_timeout_cycles, 7);
    }

    #[test]
    fn a_left_out_key_whose_default_does_not_fit_points_at_its_table() {
        // Rest at the default 0 rad, outside joint[0]'s [0.1, 2].
        let bad = replace(
            &example("edge-sim.toml"),
            "rest_q_rad = [0.0, 0.0, 0.0, 0.0]",
            "",
        )
        .replacen(
            "position_limits_rad = [-2.0, 2.0]",
            "position_limits_rad = [0.1, 2.0]",
            1,
        );
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(
            (e.key.as_str(), e.line),
            ("experiments.rest_q_rad", line_with(&bad, "[experiments]"))
        );
    }

    #[test]
    fn bus_errors_point_at_the_key_or_at_the_bus_table() {
        let base = example("edge-epos4.toml");
        let bad = replace(&base, "bitrate = 1000000", "bitrate = 1000001");
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(
            (e.key.as_str(), e.line),
            ("bus.bitrate", line_with(&bad, "bitrate = 1000001"))
        );
        let bad = replace(&base, "interface = \"can0\"", "");
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(
            (e.key.as_str(), e.line, e.reason.as_str()),
            (
                "bus.interface",
                line_with(&bad, "[bus]"),
                "required for transport = \"socketcan\""
            )
        );
    }

    #[test]
    fn an_envelope_error_points_at_its_joint() {
        let base = example("edge-epos4.toml");
        // joint[2]'s table: the third [[joint]] header.
        let header = base
            .lines()
            .enumerate()
            .filter(|(_, l)| *l == "[[joint]]")
            .nth(2)
            .unwrap()
            .0
            + 1;
        let bad = replace(
            &base,
            "torque_rate_nm_s = 1000.0",
            "torque_rate_nm_s = -1.0",
        );
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(
            e.to_string(),
            format!("e.toml:{header}: joint[2].torque_rate_nm_s: must be finite and > 0")
        );
    }

    /// The envelope against the drive: a torque limit beyond what the motor can deliver through
    /// gear and efficiency is refused at its joint's header (before, 30 N·m on a joint whose
    /// motor delivers 4.9 N·m rated was accepted and saturated silently by the drive).
    #[test]
    fn a_torque_limit_the_drive_cannot_deliver_is_refused_at_its_joint() {
        let base = example("edge-epos4.toml");
        let header = base
            .lines()
            .enumerate()
            .find(|(_, l)| *l == "[[joint]]")
            .unwrap()
            .0
            + 1;
        // The old example's motor: 0.128 N·m rated, 2 × peak × 51 × 0.75 = 9.79 N·m at most.
        let bad = replace(
            &base,
            "motor_rated_torque_nm = 0.4 ",
            "motor_rated_torque_nm = 0.128 ",
        );
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(e.key, "joint[0].torque_limit_nm");
        assert!(
            e.to_string().starts_with(&format!("e.toml:{header}: ")),
            "{e}"
        );
        assert!(e.reason.contains("9.79 N·m"), "{e}");
        // A datasheet peak torque that covers it is accepted.
        let ok = replace(
            &bad,
            "motor_rated_torque_nm = 0.128 ",
            "motor_peak_torque_nm = 0.8\nmotor_rated_torque_nm = 0.128 ",
        );
        let c = EdgeConfig::parse(&ok, "e.toml").unwrap();
        assert!((c.joints[0].deliverable_torque_nm() - 30.6).abs() < 1e-9);
        // A peak below the rated torque is not a motor.
        let bad = replace(
            &base,
            "torque_limit_nm = 10.0",
            "torque_limit_nm = 10.0\nmotor_peak_torque_nm = 0.01",
        );
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(e.key, "joint[2].motor_peak_torque_nm");
    }

    #[test]
    fn the_stop_policy_is_checked_and_defaults_to_disable() {
        let base = example("edge-epos4.toml");
        let c = EdgeConfig::parse(&base, "e.toml").unwrap();
        assert!(c.joints.iter().all(|j| j.stop == StopPolicy::Disable));
        // 3 rad/s at 10 rad/s² plus the margin.
        assert!((c.joints[0].powered_stop_s() - 0.8).abs() < 1e-12);
        // 10 rad/s² × 51 at the motor: 4870 rpm/s.
        assert_eq!(c.joints[0].quick_stop_deceleration_rpm_s(), 4870);
        // joint[0]'s `stop = "disable"` line, replaced.
        let with = |keys: &str| replace(&base, "stop = \"disable\"", keys);
        let c = EdgeConfig::parse(&with("stop = \"hold\"\nstop_hold_s = 2.5"), "e.toml").unwrap();
        assert_eq!(c.joints[0].stop, StopPolicy::Hold { hold_s: 2.5 });
        assert_eq!(
            c.joints[0].drive_setup(&c.setup).quick_stop_option.code(),
            6
        );
        assert_eq!(
            c.joints[1].drive_setup(&c.setup).quick_stop_option.code(),
            2
        );
        let decel_zero = replace(
            &base,
            "stop_deceleration_rad_s2 = 10.0",
            "stop_deceleration_rad_s2 = 0.0",
        );
        for (text, key, reason) in [
            (with("stop = \"brake\""), "joint[0].stop", "expected"),
            (
                with("stop = \"hold\"\nstop_hold_s = 61.0"),
                "joint[0].stop_hold_s",
                "0..=60",
            ),
            (
                with("stop = \"disable\"\nstop_hold_s = 1.0"),
                "joint[0].stop_hold_s",
                "only with",
            ),
            (decel_zero, "joint[0].stop_deceleration_rad_s2", "> 0"),
        ] {
            let e = EdgeConfig::parse(&text, "e.toml").unwrap_err();
            assert_eq!(e.key, key, "{e}");
            assert!(e.reason.contains(reason), "{e}");
        }
    }

    /// Before, a non-loopback endpoint only logged a warning, and anybody who reached it armed.
    #[test]
    fn the_operator_endpoint_stays_on_loopback_and_its_token_file_is_private() {
        let base = example("edge-sim.toml");
        let bad = replace(
            &base,
            "control_listen = \"127.0.0.1:9310\"",
            "control_listen = \"0.0.0.0:9310\"",
        );
        let e = EdgeConfig::parse(&bad, "e.toml").unwrap_err();
        assert_eq!(e.key, "agent.control_listen");
        assert!(e.reason.contains("not a loopback address"), "{e}");
        let dir = std::env::temp_dir().join(format!("torqued-cfg-token-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("op.token");
        std::fs::write(&file, "secret\n").unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let with = replace(
                &base,
                "control_listen = \"127.0.0.1:9310\"",
                &format!(
                    "control_listen = \"127.0.0.1:9310\"\noperator_token_file = \"{}\"",
                    file.display()
                ),
            );
            std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o644)).unwrap();
            let e = EdgeConfig::parse(&with, "e.toml").unwrap_err();
            assert_eq!(e.key, "agent.operator_token_file");
            assert!(e.reason.contains("chmod 600"), "{e}");
            std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600)).unwrap();
            let c = EdgeConfig::parse(&with, "e.toml").unwrap();
            assert_eq!(c.operator_token_file.as_deref(), Some(file.as_path()));
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Before, the agent sent its bearer token in clear to any http:// server.
    #[test]
    fn a_token_is_never_sent_over_plain_http_beyond_this_host() {
        let base = example("edge-sim.toml");
        let with = |url: &str| {
            replace(
                &base,
                "url = \"http://127.0.0.1:50051\"",
                &format!("url = \"{url}\"\ntoken = \"t0ken\""),
            )
        };
        for ok in [
            "http://127.0.0.1:50051",
            "http://localhost:1",
            "http://[::1]:5",
        ] {
            let c = EdgeConfig::parse(&with(ok), "e.toml").unwrap();
            assert_eq!(c.token.as_deref(), Some("t0ken"), "{ok}");
        }
        let e = EdgeConfig::parse(&with("http://controller.lab:50051"), "e.toml").unwrap_err();
        assert_eq!(e.key, "server.token");
        assert!(e.reason.contains("plain http"), "{e}");
        assert!(!crate::client::is_loopback_url(
            "http://127.0.0.1.evil.example:1"
        ));
        assert!(crate::client::is_loopback_url("http://127.0.0.2:80"));
    }
}
