//! The edge agent's config file (`edge.toml`): the agent's node, the cycle, the server, the bus,
//! and per joint its drive's node, units and safety envelope. Parsed and checked as a whole
//! before anything touches a bus; errors name the file, the line and the key.
//!
//! `torqued edge run`, `check` and `bus-load --config` read it. Every key is commented in
//! `examples/edge-epos4.toml` and `examples/edge-sim.toml`, and tabulated in `docs/edge.md`.

use std::path::Path;

use serde::Deserialize;
use toml::Spanned;

use crate::canopen::busload::{CycleLoad, Verdict};
use crate::canopen::NodeId;
use crate::epos4::cst::{self, Feedback};
use crate::epos4::{DriveSetup, JointUnits};
use crate::model::MAX_JOINTS;
use crate::model_file::line_of;
use crate::safety::Envelope;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileAgent {
    node_id: u8,
    cycle_hz: f64,
    #[serde(default = "default_misses")]
    max_misses: u32,
    #[serde(default = "default_hb_timeout")]
    heartbeat_timeout_ms: u16,
    #[serde(default = "default_hb_period")]
    heartbeat_period_ms: u16,
    #[serde(default = "default_enable_timeout")]
    enable_timeout_ms: u32,
    #[serde(default = "default_control_listen")]
    control_listen: String,
    #[serde(default)]
    rt_priority: u8,
    cpu_core: Option<usize>,
    #[serde(default)]
    lock_memory: bool,
    #[serde(default)]
    lockstep: bool,
    #[serde(default)]
    arm_on_start: bool,
}

fn default_enable_timeout() -> u32 {
    1000
}
fn default_control_listen() -> String {
    "127.0.0.1:9310".into()
}

fn default_misses() -> u32 {
    5
}
fn default_hb_timeout() -> u16 {
    100
}
fn default_hb_period() -> u16 {
    50
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileServer {
    url: String,
    token: Option<String>,
    #[serde(default = "default_gains")]
    gains: String,
    #[serde(default = "default_trajectory")]
    trajectory: String,
    ca_file: Option<String>,
    domain: Option<String>,
}

fn default_trajectory() -> String {
    "hold".into()
}

fn default_gains() -> String {
    "paper-experiment".into()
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
    transport: String,
    interface: Option<String>,
    address: Option<String>,
    device: Option<String>,
    #[serde(default = "default_bitrate")]
    bitrate: u32,
    #[serde(default = "default_feedback")]
    feedback: Feedback,
    /// Run above 80 % bus load anyway.
    #[serde(default)]
    force: bool,
    /// sim only: where the simulated arm starts, rad (default all 0).
    initial_q_rad: Option<Vec<f64>>,
}

fn default_bitrate() -> u32 {
    1_000_000
}
fn default_feedback() -> Feedback {
    Feedback::Full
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
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileExperiments {
    arm: String,
    #[serde(default = "default_speed_limit")]
    speed_limit_rad_s: f64,
    rest_q_rad: Option<Vec<f64>>,
    #[serde(default = "default_settle")]
    settle_s: f64,
}

fn default_speed_limit() -> f64 {
    0.5
}
fn default_settle() -> f64 {
    0.5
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
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileEdge {
    agent: FileAgent,
    server: FileServer,
    experiments: Option<FileExperiments>,
    bus: Spanned<FileBus>,
    joint: Vec<Spanned<FileJoint>>,
}

/// One joint: its drive and its units.
#[derive(Debug, Clone, PartialEq)]
pub struct JointConfig {
    pub node: NodeId,
    pub units: JointUnits,
}

/// Real-time settings of the cycle thread; each degrades to a logged warning when the host
/// does not permit it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Realtime {
    /// SCHED_FIFO priority 1..=99; 0 leaves the thread under the normal scheduler.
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
    /// How long an arm may take to bring every drive to Operation enabled.
    pub enable_timeout_ms: u32,
    /// The agent's control endpoint (status, arm, stop, metrics): loopback unless you mean it.
    pub control_listen: String,
    pub realtime: Realtime,
    /// sim only: each cycle waits for the server's torque instead of the clock (deterministic).
    pub lockstep: bool,
    /// sim only: arm as soon as the drives and the session are ready.
    pub arm_on_start: bool,
    pub server_url: String,
    /// TLS: the CA that signed the server's certificate, and the name to check.
    pub ca_file: Option<String>,
    pub domain: Option<String>,
    /// The session's initial reference: `hold` (stay where the arm is) or a benchmark case.
    pub trajectory: String,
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
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{path}:{line}: {key}: {reason}")]
pub struct EdgeConfigError {
    pub path: String,
    pub line: usize,
    pub key: String,
    pub reason: String,
}

impl EdgeConfig {
    pub fn load(path: &Path) -> Result<Self, EdgeConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| EdgeConfigError {
            path: path.display().to_string(),
            line: 1,
            key: "file".into(),
            reason: format!("cannot read: {e}"),
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    pub fn parse(text: &str, path: &str) -> Result<Self, EdgeConfigError> {
        let err = |line: usize, key: &str, reason: String| EdgeConfigError {
            path: path.to_string(),
            line,
            key: key.to_string(),
            reason,
        };
        let line_of_key = |key: &str| {
            text.lines()
                .position(|l| l.trim_start().starts_with(key))
                .map_or(1, |i| i + 1)
        };
        let f: FileEdge = toml::from_str(text).map_err(|e| {
            err(
                e.span().map_or(1, |s| line_of(text, s.start)),
                "syntax",
                e.message().to_string(),
            )
        })?;
        let agent_node = NodeId::new(f.agent.node_id)
            .map_err(|e| err(line_of_key("node_id"), "agent.node_id", e.to_string()))?;
        let period_ms = 1000.0 / f.agent.cycle_hz;
        if !(f.agent.cycle_hz.is_finite()
            && (period_ms - period_ms.round()).abs() < 1e-9
            && (1.0..=255.0).contains(&period_ms.round()))
        {
            return Err(err(
                line_of_key("cycle_hz"),
                "agent.cycle_hz",
                format!(
                    "{} Hz: the period must be a whole number of ms in 1..=255 (the EPOS4's \
                     interpolation period 0x60C2 counts ms): 1000, 500, 250, 200, 100 …",
                    f.agent.cycle_hz
                ),
            ));
        }
        if f.agent.heartbeat_timeout_ms == 0 || f.agent.heartbeat_period_ms == 0 {
            return Err(err(
                line_of_key("heartbeat"),
                "agent.heartbeat_*_ms",
                "must be > 0".into(),
            ));
        }
        if !f.server.url.starts_with("http://") && !f.server.url.starts_with("https://") {
            return Err(err(
                line_of_key("url"),
                "server.url",
                format!(
                    "'{}' is not http://HOST:PORT or https://HOST:PORT",
                    f.server.url
                ),
            ));
        }
        let n = f.joint.len();
        if !(1..=MAX_JOINTS).contains(&n) {
            return Err(err(
                1,
                "joint",
                format!("{n} [[joint]] tables; between 1 and {MAX_JOINTS} are supported"),
            ));
        }
        let mut envelope = Envelope::uniform(n, 1.0, 1.0, (-1.0, 1.0), 1.0);
        let mut joints = Vec::with_capacity(n);
        for (j, spanned) in f.joint.iter().enumerate() {
            let line = line_of(text, spanned.span().start);
            let fj = spanned.get_ref();
            let key = |k: &str| format!("joint[{j}].{k}");
            let node = NodeId::new(fj.node).map_err(|e| err(line, &key("node"), e.to_string()))?;
            if node == agent_node {
                return Err(err(
                    line,
                    &key("node"),
                    format!("{node} is the agent's own node id"),
                ));
            }
            if let Some(other) = joints.iter().position(|o: &JointConfig| o.node == node) {
                return Err(err(
                    line,
                    &key("node"),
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
                .map_err(|e| err(line, &e.field, e.reason))?;
            envelope.torque_limit_nm[j] = fj.torque_limit_nm;
            envelope.torque_rate_limit_nm_s[j] = fj.torque_rate_nm_s;
            envelope.position_limits_rad[j] =
                (fj.position_limits_rad[0], fj.position_limits_rad[1]);
            envelope.velocity_limit_rad_s[j] = fj.velocity_limit_rad_s;
            joints.push(JointConfig { node, units });
        }
        if let Err(reason) = envelope.validate() {
            let j = reason
                .strip_prefix("joint[")
                .and_then(|r| r.split(']').next())
                .and_then(|d| d.parse::<usize>().ok())
                .unwrap_or(0);
            let line = f.joint.get(j).map_or(1, |s| line_of(text, s.span().start));
            let (key, why) = reason.split_once(": ").unwrap_or(("joint", &reason));
            return Err(err(line, key, why.to_string()));
        }
        let bus_line = line_of(text, f.bus.span().start);
        let bus = f.bus.into_inner();
        let need = |v: Option<String>, k: &str| {
            v.ok_or_else(|| {
                err(
                    bus_line,
                    &format!("bus.{k}"),
                    format!("required for transport = \"{}\"", bus.transport),
                )
            })
        };
        let transport = match bus.transport.as_str() {
            "sim" => Transport::Sim,
            "socketcan" => Transport::Socketcan {
                interface: need(bus.interface.clone(), "interface")?,
            },
            "slcan-tcp" => Transport::SlcanTcp {
                address: need(bus.address.clone(), "address")?,
            },
            "slcan-serial" => Transport::SlcanSerial {
                device: need(bus.device.clone(), "device")?,
            },
            other => {
                return Err(err(
                    bus_line,
                    "bus.transport",
                    format!("'{other}': one of sim, socketcan, slcan-tcp, slcan-serial"),
                ))
            }
        };
        if crate::canopen::slcan::bitrate_command(bus.bitrate).is_none() {
            return Err(err(
                bus_line,
                "bus.bitrate",
                format!("{} bit/s is not a CAN bit rate (10k … 1M)", bus.bitrate),
            ));
        }
        let load = cst::cycle_load(n, bus.feedback);
        if load.verdict(f.agent.cycle_hz, f64::from(bus.bitrate)) == Verdict::Refuse && !bus.force {
            return Err(err(
                bus_line,
                "bus",
                format!(
                    "{:.1} % worst-case load at {} Hz on {} bit/s (above 80 %): lower \
                     agent.cycle_hz, set feedback = \"minimal\", split the bus, or set force = true",
                    100.0 * load.fraction(f.agent.cycle_hz, f64::from(bus.bitrate)),
                    f.agent.cycle_hz,
                    bus.bitrate
                ),
            ));
        }
        let sim = transport == Transport::Sim;
        for (set, key) in [
            (f.agent.lockstep, "agent.lockstep"),
            (f.agent.arm_on_start, "agent.arm_on_start"),
            (bus.initial_q_rad.is_some(), "bus.initial_q_rad"),
        ] {
            if set && !sim {
                let k = key.rsplit('.').next().unwrap_or(key);
                return Err(err(
                    line_of_key(k),
                    key,
                    "only with transport = \"sim\" (a real arm is armed by an operator, \
                     on the clock)"
                        .into(),
                ));
            }
        }
        let sim_initial_q_rad = bus.initial_q_rad.clone().unwrap_or_else(|| vec![0.0; n]);
        if sim_initial_q_rad.len() != n || sim_initial_q_rad.iter().any(|q| !q.is_finite()) {
            return Err(err(
                line_of_key("initial_q_rad"),
                "bus.initial_q_rad",
                format!("{n} finite angles, one per [[joint]]"),
            ));
        }
        if f.agent.rt_priority > 99 {
            return Err(err(
                line_of_key("rt_priority"),
                "agent.rt_priority",
                format!(
                    "{}: SCHED_FIFO priorities are 1..=99 (0 = off)",
                    f.agent.rt_priority
                ),
            ));
        }
        if f.agent.enable_timeout_ms == 0 {
            return Err(err(
                line_of_key("enable_timeout_ms"),
                "agent.enable_timeout_ms",
                "must be > 0".into(),
            ));
        }
        if f.agent
            .control_listen
            .parse::<std::net::SocketAddr>()
            .is_err()
        {
            return Err(err(
                line_of_key("control_listen"),
                "agent.control_listen",
                format!("'{}' is not HOST:PORT", f.agent.control_listen),
            ));
        }
        let traj = f.server.trajectory.as_str();
        if traj != "hold" && !crate::trajectory::Case::PRESETS.contains(&traj) {
            return Err(err(
                line_of_key("trajectory"),
                "server.trajectory",
                format!(
                    "'{traj}': hold, or one of {}",
                    crate::trajectory::Case::PRESETS.join(", ")
                ),
            ));
        }
        let experiments = match &f.experiments {
            None => None,
            Some(x) => {
                let key = |k: &str| format!("experiments.{k}");
                crate::wire::arm_name::check_arm_name(&x.arm)
                    .map_err(|r| err(line_of_key("arm"), &key("arm"), r))?;
                let slowest = envelope.velocity_limit_rad_s[..n]
                    .iter()
                    .copied()
                    .fold(f64::INFINITY, f64::min);
                if !(x.speed_limit_rad_s.is_finite()
                    && x.speed_limit_rad_s > 0.0
                    && x.speed_limit_rad_s < slowest)
                {
                    return Err(err(
                        line_of_key("speed_limit_rad_s"),
                        &key("speed_limit_rad_s"),
                        format!(
                            "{} rad/s: must be > 0 and below every joint's velocity_limit_rad_s ({slowest})",
                            x.speed_limit_rad_s
                        ),
                    ));
                }
                let rest = x.rest_q_rad.clone().unwrap_or_else(|| vec![0.0; n]);
                let inside = rest.len() == n
                    && rest.iter().enumerate().all(|(j, q)| {
                        let (lo, hi) = envelope.position_limits_rad[j];
                        q.is_finite() && *q > lo && *q < hi
                    });
                if !inside {
                    return Err(err(
                        line_of_key("rest_q_rad"),
                        &key("rest_q_rad"),
                        format!("{n} angles, each inside its joint's position_limits_rad"),
                    ));
                }
                if !(x.settle_s.is_finite() && (0.0..=60.0).contains(&x.settle_s)) {
                    return Err(err(
                        line_of_key("settle_s"),
                        &key("settle_s"),
                        format!("{} s: must be in [0, 60]", x.settle_s),
                    ));
                }
                Some(ExperimentArm {
                    arm: x.arm.clone(),
                    speed_limit_rad_s: x.speed_limit_rad_s,
                    rest_q_rad: rest,
                    settle_s: x.settle_s,
                })
            }
        };
        let cycle_ms = period_ms.round() as u8;
        Ok(Self {
            experiments,
            enable_timeout_ms: f.agent.enable_timeout_ms,
            control_listen: f.agent.control_listen,
            realtime: Realtime {
                priority: f.agent.rt_priority,
                cpu_core: f.agent.cpu_core,
                lock_memory: f.agent.lock_memory,
            },
            lockstep: f.agent.lockstep,
            arm_on_start: f.agent.arm_on_start,
            ca_file: f.server.ca_file,
            domain: f.server.domain,
            trajectory: f.server.trajectory,
            sim_initial_q_rad,
            agent_node,
            cycle_hz: f.agent.cycle_hz,
            cycle_ms,
            max_misses: f.agent.max_misses,
            server_url: f.server.url,
            token: f.server.token,
            gains: f.server.gains,
            transport,
            bitrate: bus.bitrate,
            feedback: bus.feedback,
            force: bus.force,
            joints,
            envelope,
            setup: DriveSetup {
                master_node: agent_node,
                heartbeat_timeout_ms: f.agent.heartbeat_timeout_ms,
                heartbeat_period_ms: f.agent.heartbeat_period_ms,
                cycle_ms,
            },
        })
    }

    /// The bus load of this config's cyclic exchange.
    pub fn bus_load(&self) -> CycleLoad {
        cst::cycle_load(self.joints.len(), self.feedback)
    }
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
}
