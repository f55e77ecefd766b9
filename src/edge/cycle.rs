//! The agent's cycle thread: bring-up, then one cycle per period.
//!
//! One cycle k (at t_k = k · period, absolute-time sleeps):
//! 1. take every frame that arrived (late TPDOs, heartbeats, EMCY) and the operator's requests;
//! 2. the watchdogs: drive heartbeats, feedback PDOs, EMCY, NMT and CiA 402 states, the link;
//! 3. the newest torque command, if it is new; the supervisor decides what to apply;
//! 4. RPDO1 to every drive (controlword + target torque), then SYNC, then (when due) the
//!    agent's heartbeat;
//! 5. the TPDOs that answer this SYNC, waited for until half the period has gone;
//! 6. publish the state sample (seq k, t_k) for the link and the report for the operator.
//!
//! The torque computed from sample k is applied at cycle k + 1: every command carries the
//! deadline t_k + 1.5 periods, so it counts at cycle k + 1 and never later. Nothing here
//! allocates after the bring-up, locks, or waits for the network.
//!
//! With `lockstep` (sim only), step 6 is followed by a wait for the command answering sample
//! k instead of the clock: the run is deterministic, whatever the machine's load.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::{Phase, Refusal, Report, Shared, StateSample, TorqueCommand};
use crate::canopen::{heartbeat_frame, sync_frame, CanFrame, Message, NmtState, NodeId};
use crate::cia402::{DeviceCommand, PowerState, Statusword};
use crate::drive::{BringUp, BringUpError, BringUpPhase, DriveConfig};
use crate::edge::bus::{BusError, CanBus};
use crate::edge::config::{EdgeConfig, JointConfig};
use crate::epos4::cst::Feedback;
use crate::epos4::{cst, DriveSetup};
use crate::model::MAX_JOINTS;
use crate::safety::{Envelope, Fault, Input, StopReason, Supervisor, TorqueSetpoint};

/// What the cycle needs from the config.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleConfig {
    pub period: Duration,
    pub agent_node: NodeId,
    pub joints: Vec<JointConfig>,
    pub envelope: Envelope,
    pub max_misses: u32,
    pub feedback: Feedback,
    pub setup: DriveSetup,
    /// A drive whose heartbeat is older than this has failed.
    pub drive_heartbeat_timeout: Duration,
    /// The agent's own heartbeat period (a fraction of the drives' consumer timeout).
    pub own_heartbeat_period: Duration,
    pub enable_timeout: Duration,
    pub lockstep: bool,
    pub arm_on_start: bool,
}

impl CycleConfig {
    pub fn from_edge(c: &EdgeConfig) -> Self {
        let period = Duration::from_millis(u64::from(c.cycle_ms));
        Self {
            period,
            agent_node: c.agent_node,
            joints: c.joints.clone(),
            envelope: c.envelope,
            max_misses: c.max_misses,
            feedback: c.feedback,
            setup: c.setup,
            drive_heartbeat_timeout: Duration::from_millis(
                3 * u64::from(c.setup.heartbeat_period_ms),
            )
            .max(3 * period),
            own_heartbeat_period: Duration::from_millis(
                (u64::from(c.setup.heartbeat_timeout_ms) / 4).max(1),
            )
            .max(period),
            enable_timeout: Duration::from_millis(u64::from(c.enable_timeout_ms)),
            lockstep: c.lockstep,
            arm_on_start: c.arm_on_start,
        }
    }
}

/// Why the agent could not start cycling.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CycleError {
    #[error("bring-up: {0}")]
    BringUp(#[from] BringUpError),
    #[error("bus: {0}")]
    Bus(#[from] BusError),
}

/// Brings every drive up (reset → boot-up → checks → setup and mapping, read back → start),
/// all at once on the one bus. `progress` hears each drive that is ready.
pub fn bring_up(
    bus: &mut dyn CanBus,
    cfg: &CycleConfig,
    progress: &mut dyn FnMut(NodeId, &BringUpPhase),
) -> Result<(), CycleError> {
    let started = Instant::now();
    let mut machines = Vec::with_capacity(cfg.joints.len());
    let mut resets = Vec::with_capacity(cfg.joints.len());
    for j in &cfg.joints {
        let (m, reset) = BringUp::start(
            DriveConfig {
                node: j.node,
                setup: cfg.setup,
                feedback: cfg.feedback,
                motor_rated_torque_nm: j.units.motor_rated_torque_nm,
                boot_timeout: Duration::from_secs(5),
                sdo_timeout: Duration::from_millis(200),
            },
            started.elapsed(),
        );
        machines.push(m);
        resets.push(reset);
    }
    // Every machine listens before the first reset goes out, so no boot-up is missed.
    for r in &resets {
        bus.send(r)?;
    }
    let mut out = Vec::new();
    let mut announced = vec![false; machines.len()];
    loop {
        let frame = bus.recv(Duration::from_millis(1))?;
        let now = started.elapsed();
        for m in &mut machines {
            if let Some(f) = &frame {
                m.on_frame(f, now, &mut out);
            }
            m.poll(now, &mut out);
        }
        for f in out.drain(..) {
            bus.send(&f)?;
        }
        for (k, m) in machines.iter().enumerate() {
            match m.phase() {
                BringUpPhase::Failed(e) => return Err(CycleError::BringUp(e.clone())),
                BringUpPhase::Ready if !announced[k] => {
                    announced[k] = true;
                    progress(m.node(), m.phase());
                }
                _ => {}
            }
        }
        if announced.iter().all(|a| *a) {
            return Ok(());
        }
    }
}

/// What the agent knows of one drive.
#[derive(Debug, Clone, Copy, Default)]
struct Drive {
    statusword: u16,
    position_inc: i32,
    velocity_rpm: i32,
    torque_per_mille: i16,
    /// TPDOs of the current SYNC received.
    got_tpdo1: bool,
    got_tpdo2: bool,
    /// A TPDO1 arrived since the last liveness check (late ones count: the drive is alive).
    heard: bool,
    /// Consecutive cycles without any TPDO1.
    silent_cycles: u32,
    last_heartbeat_s: f64,
    nmt: Option<NmtState>,
    /// An EMCY with a non-zero code since the last arm.
    emcy: Option<u16>,
    /// The last controlword sent (for the fault-reset edge).
    controlword: u16,
}

/// The cycle's state; [`Cycle::step`] is one cycle.
pub struct Cycle<B: CanBus> {
    bus: B,
    cfg: CycleConfig,
    shared: Arc<Shared>,
    sup: Supervisor,
    drives: [Drive; MAX_JOINTS],
    n: usize,
    phase: Phase,
    enabling_since_s: f64,
    refusal: Option<Refusal>,
    q_rad: [f64; MAX_JOINTS],
    qd_rad_s: [f64; MAX_JOINTS],
    prev_q_rad: Option<[f64; MAX_JOINTS]>,
    arm_seen: u64,
    stop_seen: u64,
    command_seen: u64,
    commanded: [f64; MAX_JOINTS],
    misses: u32,
    next_heartbeat_s: f64,
    bus_fault: bool,
    auto_armed: bool,
    k: u64,
    period_s: f64,
}

impl<B: CanBus> Cycle<B> {
    /// After [`bring_up`]: every drive operational, configured, power stage off.
    pub fn new(bus: B, cfg: CycleConfig, shared: Arc<Shared>) -> Result<Self, String> {
        let period_s = cfg.period.as_secs_f64();
        // The session gets the same torque limits: a command well beyond them is a server that
        // does not honour the envelope, not rounding.
        let sup = Supervisor::new(cfg.envelope, cfg.max_misses, period_s)?.stop_beyond(1.01);
        let n = cfg.joints.len();
        let mut drives = [Drive::default(); MAX_JOINTS];
        for d in &mut drives[..n] {
            d.nmt = Some(NmtState::Operational);
        }
        shared.report.publish(
            &Report {
                phase: Phase::Disarmed,
                refusal: None,
                cycle: 0,
                misses: 0,
                dof: n,
                applied_nm: [0.0; MAX_JOINTS],
                commanded_nm: [0.0; MAX_JOINTS],
            }
            .words(),
        );
        Ok(Self {
            bus,
            n,
            sup,
            drives,
            phase: Phase::Disarmed,
            enabling_since_s: 0.0,
            refusal: None,
            q_rad: [0.0; MAX_JOINTS],
            qd_rad_s: [0.0; MAX_JOINTS],
            prev_q_rad: None,
            arm_seen: shared.arm_requests.load(Ordering::Acquire),
            stop_seen: shared.stop_requests.load(Ordering::Acquire),
            command_seen: shared.command.version(),
            commanded: [0.0; MAX_JOINTS],
            misses: 0,
            next_heartbeat_s: 0.0,
            bus_fault: false,
            auto_armed: false,
            k: 0,
            period_s,
            shared,
            cfg,
        })
    }

    /// The bus (for tests that inject faults on the sim).
    pub fn bus_mut(&mut self) -> &mut B {
        &mut self.bus
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    fn joint_of(&self, node: NodeId) -> Option<usize> {
        self.cfg.joints.iter().position(|j| j.node == node)
    }

    fn on_frame(&mut self, f: &CanFrame, now_s: f64) {
        match Message::parse(f) {
            Message::Tpdo { node, n, frame } => {
                let Some(j) = self.joint_of(node) else { return };
                let d = &mut self.drives[j];
                match n {
                    1 => {
                        if let Some((sw, pos)) = cst::decode_tpdo1(&frame) {
                            (d.statusword, d.position_inc) = (sw, pos);
                            (d.got_tpdo1, d.heard) = (true, true);
                        }
                    }
                    2 => {
                        if let Some((v, t)) = cst::decode_tpdo2(&frame) {
                            (d.velocity_rpm, d.torque_per_mille, d.got_tpdo2) = (v, t, true);
                        }
                    }
                    _ => {}
                }
            }
            Message::Heartbeat { node, state } => {
                if let Some(j) = self.joint_of(node) {
                    self.drives[j].last_heartbeat_s = now_s;
                    self.drives[j].nmt = Some(state);
                }
            }
            Message::Emcy { node, emcy } if emcy.code != 0 => {
                if let Some(j) = self.joint_of(node) {
                    self.drives[j].emcy.get_or_insert(emcy.code);
                    tracing::warn!(
                        joint = j,
                        %node,
                        code = format_args!("{:#06x}", emcy.code),
                        name = crate::epos4::emcy_name(emcy.code),
                        "EMCY"
                    );
                }
            }
            _ => {}
        }
    }

    /// The first fault there is, in a fixed order (so a report names the root cause first).
    fn fault(&self, now_s: f64) -> Option<Fault> {
        if self.bus_fault {
            return Some(Fault::BusOff);
        }
        for j in 0..self.n {
            let d = &self.drives[j];
            if let Some(code) = d.emcy {
                return Some(if code == crate::epos4::emcy::CAN_BUS_OFF {
                    Fault::BusOff
                } else {
                    Fault::DriveFault {
                        joint: j,
                        emcy_code: code,
                    }
                });
            }
            if d.nmt != Some(NmtState::Operational) {
                return Some(Fault::LeftOperational { joint: j });
            }
            if now_s - d.last_heartbeat_s > self.cfg.drive_heartbeat_timeout.as_secs_f64() {
                return Some(Fault::HeartbeatLost { joint: j });
            }
            if d.silent_cycles > 3 {
                return Some(Fault::FeedbackLost { joint: j });
            }
        }
        if !self.shared.link_up.load(Ordering::Acquire) {
            return Some(Fault::ServerLost);
        }
        if self.phase == Phase::Running {
            for j in 0..self.n {
                let sw = Statusword(self.drives[j].statusword);
                if sw.state() != PowerState::OperationEnabled || !sw.follows_command() {
                    return Some(Fault::LeftOperationEnabled { joint: j });
                }
            }
        }
        None
    }

    fn stop(&mut self, why: StopReason) {
        if !matches!(self.phase, Phase::Stopped(_)) {
            self.shared.stats.stops.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(reason = %why, "quick stop");
        }
        self.sup.stop();
        self.phase = Phase::Stopped(why);
    }

    fn on_requests(&mut self, now_s: f64) {
        let stops = self.shared.stop_requests.load(Ordering::Acquire);
        if stops != self.stop_seen {
            self.stop_seen = stops;
            self.stop(StopReason::Operator);
        }
        let arms = self.shared.arm_requests.load(Ordering::Acquire);
        if arms == self.arm_seen {
            return;
        }
        self.arm_seen = arms;
        if matches!(self.phase, Phase::Running | Phase::Enabling) {
            return;
        }
        let silent_s = self.cfg.drive_heartbeat_timeout.as_secs_f64();
        if let Some(j) = (0..self.n).find(|&j| self.drives[j].nmt != Some(NmtState::Operational)) {
            self.refusal = Some(Refusal::DriveNotOperational { joint: j });
        } else if let Some(j) =
            (0..self.n).find(|&j| now_s - self.drives[j].last_heartbeat_s > silent_s)
        {
            // Enabling would stop at once for the same reason: say so instead.
            self.refusal = Some(Refusal::DriveSilent { joint: j });
        } else if !self.shared.link_up.load(Ordering::Acquire) {
            self.refusal = Some(Refusal::NoServer);
        } else {
            self.refusal = None;
            // The arm is the operator's acknowledgement of what stopped the arm.
            for d in &mut self.drives[..self.n] {
                d.emcy = None;
                d.silent_cycles = 0;
            }
            self.bus_fault = false;
            self.phase = Phase::Enabling;
            self.enabling_since_s = now_s;
            tracing::info!("arming: enabling every drive");
        }
    }

    /// The controlword that walks a drive towards Operation enabled (a fault reset on a rising
    /// edge of bit 7 when the drive is in Fault: the arm asked for it).
    fn enabling_controlword(d: &Drive) -> u16 {
        match Statusword(d.statusword).state() {
            PowerState::Fault if d.controlword == DeviceCommand::FaultReset.controlword() => {
                DeviceCommand::DisableVoltage.controlword()
            }
            PowerState::Fault => DeviceCommand::FaultReset.controlword(),
            s => s
                .next_towards_enabled()
                .unwrap_or(DeviceCommand::SwitchOnAndEnable)
                .controlword(),
        }
    }

    /// One cycle at `now_s` (the cycle's nominal time, k · period).
    pub fn step(&mut self, now_s: f64) {
        // 1. What arrived since the last cycle.
        loop {
            match self.bus.recv(Duration::ZERO) {
                Ok(Some(f)) => self.on_frame(&f, now_s),
                Ok(None) => break,
                Err(e) => {
                    self.on_bus_error(&e);
                    break;
                }
            }
        }
        if self.k == 0 {
            for d in &mut self.drives[..self.n] {
                d.last_heartbeat_s = now_s;
            }
        }
        if self.cfg.arm_on_start && !self.auto_armed && self.shared.link_up.load(Ordering::Acquire)
        {
            self.auto_armed = true;
            self.shared.request_arm();
        }
        self.on_requests(now_s);

        // 2. Watchdogs.
        let fault = self.fault(now_s);

        // 3. The newest command, if new.
        let command = match self.shared.latest_command() {
            Some((v, c)) if v != self.command_seen => {
                self.command_seen = v;
                self.commanded = c.tau_nm;
                Some(TorqueSetpoint {
                    deadline_s: c.deadline_s,
                    tau_nm: c.tau_nm,
                })
            }
            _ => None,
        };
        let mut tau = [0.0; MAX_JOINTS];
        let mut controlword = [DeviceCommand::DisableVoltage.controlword(); MAX_JOINTS];
        match self.phase {
            Phase::Disarmed => {}
            Phase::Enabling => {
                if let Some(f) = fault.filter(|f| !matches!(f, Fault::LeftOperationEnabled { .. }))
                {
                    self.stop(StopReason::Fault(f));
                } else if (0..self.n).all(|j| {
                    let sw = Statusword(self.drives[j].statusword);
                    sw.state() == PowerState::OperationEnabled && sw.follows_command()
                }) {
                    self.sup.arm();
                    self.phase = Phase::Running;
                    self.misses = 0;
                    tracing::info!("armed: every drive in Operation enabled, torque on");
                } else if now_s - self.enabling_since_s > self.cfg.enable_timeout.as_secs_f64() {
                    let joint = (0..self.n)
                        .find(|&j| {
                            Statusword(self.drives[j].statusword).state()
                                != PowerState::OperationEnabled
                        })
                        .unwrap_or(0);
                    self.stop(StopReason::Fault(Fault::EnableTimeout { joint }));
                }
                match self.phase {
                    Phase::Enabling => {
                        for j in 0..self.n {
                            controlword[j] = Self::enabling_controlword(&self.drives[j]);
                        }
                    }
                    // Armed this cycle: hold Operation enabled; torque from the next command.
                    Phase::Running => {
                        controlword = [DeviceCommand::SwitchOnAndEnable.controlword(); MAX_JOINTS]
                    }
                    _ => {}
                }
            }
            Phase::Running => {
                let out = self.sup.step(&Input {
                    now_s,
                    q_rad: self.q_rad,
                    qd_rad_s: self.qd_rad_s,
                    command,
                    fault,
                });
                self.misses = out.misses;
                if out.misses > 0 {
                    self.shared.stats.misses.fetch_add(1, Ordering::Relaxed);
                }
                match out.stopped {
                    Some(why) => self.stop(why),
                    None => {
                        tau = out.tau_nm;
                        controlword = [DeviceCommand::SwitchOnAndEnable.controlword(); MAX_JOINTS];
                    }
                }
            }
            Phase::Stopped(_) => {}
        }
        if matches!(self.phase, Phase::Stopped(_)) {
            tau = [0.0; MAX_JOINTS];
            controlword = [DeviceCommand::QuickStop.controlword(); MAX_JOINTS];
        }

        // 4. RPDOs, SYNC, heartbeat.
        let mut applied = [0.0; MAX_JOINTS];
        for j in 0..self.n {
            let units = &self.cfg.joints[j].units;
            let pm = units.torque_to_per_mille(tau[j]).value;
            // What the drive will actually produce, for the report.
            applied[j] = units.per_mille_to_torque_nm(pm);
            self.drives[j].controlword = controlword[j];
            let f = cst::rpdo1(self.cfg.joints[j].node, controlword[j], pm);
            self.send(&f);
        }
        for d in &mut self.drives[..self.n] {
            d.got_tpdo1 = false;
            d.got_tpdo2 = false;
        }
        self.send(&sync_frame());
        if now_s >= self.next_heartbeat_s {
            self.send(&heartbeat_frame(self.cfg.agent_node, NmtState::Operational));
            self.next_heartbeat_s = now_s + self.cfg.own_heartbeat_period.as_secs_f64();
        }

        // 5. This SYNC's TPDOs.
        let want_tpdo2 = self.cfg.feedback == Feedback::Full;
        let window = if self.cfg.lockstep {
            Duration::from_millis(100)
        } else {
            self.cfg.period / 2
        };
        let until = Instant::now() + window;
        while !self.drives[..self.n]
            .iter()
            .all(|d| d.got_tpdo1 && (d.got_tpdo2 || !want_tpdo2))
        {
            let left = until.saturating_duration_since(Instant::now());
            match self.bus.recv(left) {
                Ok(Some(f)) => self.on_frame(&f, now_s),
                Ok(None) => break,
                Err(e) => {
                    self.on_bus_error(&e);
                    break;
                }
            }
        }
        for j in 0..self.n {
            let d = &mut self.drives[j];
            d.silent_cycles = if d.heard { 0 } else { d.silent_cycles + 1 };
            d.heard = false;
            let u = &self.cfg.joints[j].units;
            self.q_rad[j] = u.increments_to_rad(d.position_inc);
            self.qd_rad_s[j] = match (want_tpdo2, self.prev_q_rad) {
                (true, _) => u.rpm_to_rad_s(d.velocity_rpm),
                (false, Some(prev)) => (self.q_rad[j] - prev[j]) / self.period_s,
                (false, None) => 0.0,
            };
        }
        self.prev_q_rad = Some(self.q_rad);

        // 6. Publish.
        self.shared.publish_state(&StateSample {
            seq: self.k,
            t_s: now_s,
            q_rad: self.q_rad,
            qd_rad_s: self.qd_rad_s,
        });
        self.shared.report.publish(
            &Report {
                phase: self.phase,
                refusal: self.refusal,
                cycle: self.k,
                misses: self.misses,
                dof: self.n,
                applied_nm: applied,
                commanded_nm: self.commanded,
            }
            .words(),
        );
        self.shared.stats.cycles.fetch_add(1, Ordering::Relaxed);
        self.k += 1;
    }

    fn send(&mut self, f: &CanFrame) {
        if let Err(e) = self.bus.send(f) {
            self.on_bus_error(&e);
        }
    }

    fn on_bus_error(&mut self, e: &BusError) {
        self.shared.stats.bus_errors.fetch_add(1, Ordering::Relaxed);
        if !self.bus_fault {
            tracing::error!(error = %e, "CAN transport failed");
        }
        self.bus_fault = true;
    }

    /// Waits (lockstep) for the command answering the last published sample, up to `limit`.
    fn wait_for_answer(&self, limit: Duration) {
        if !self.shared.link_up.load(Ordering::Acquire) {
            std::thread::sleep(self.cfg.period);
            return;
        }
        let want = self.k - 1;
        let until = Instant::now() + limit;
        while Instant::now() < until && !self.shared.shutdown.load(Ordering::Acquire) {
            if self
                .shared
                .latest_command()
                .is_some_and(|(_, c)| c.seq >= want)
            {
                return;
            }
            if !self.shared.link_up.load(Ordering::Acquire) {
                return;
            }
            std::thread::sleep(Duration::from_micros(20));
        }
    }

    /// Runs cycles until the shared shutdown flag; then quick-stops every drive and sends a
    /// last SYNC so the stop is applied.
    pub fn run(mut self) {
        let period = self.cfg.period;
        let mut clock = AbsoluteClock::start();
        loop {
            if self.shared.shutdown.load(Ordering::Acquire) {
                break;
            }
            if !self.cfg.lockstep {
                let offset = (period.as_nanos() as u64).saturating_mul(self.k);
                let late = clock.sleep_until(Duration::from_nanos(offset));
                self.shared.stats.jitter.observe(late);
                if late > period / 2 {
                    self.shared.stats.overruns.fetch_add(1, Ordering::Relaxed);
                }
                // Woke a whole period or more late: skip the cycles that are gone rather than
                // run them back to back (their commands could never be fresh).
                let behind = (late.as_nanos() / period.as_nanos().max(1)) as u64;
                if behind > 0 {
                    self.k += behind;
                }
            }
            let now_s = self.k as f64 * self.period_s;
            self.step(now_s);
            if self.cfg.lockstep {
                self.wait_for_answer(Duration::from_secs(10));
            }
        }
        self.stop(StopReason::Operator);
        for j in 0..self.n {
            let f = cst::rpdo1(
                self.cfg.joints[j].node,
                DeviceCommand::QuickStop.controlword(),
                0,
            );
            self.send(&f);
        }
        self.send(&sync_frame());
        tracing::info!(
            cycles = self.k,
            "cycle thread stopped; drives quick-stopped"
        );
    }
}

/// Sleeps to absolute times on CLOCK_MONOTONIC (`clock_nanosleep` with `TIMER_ABSTIME`), so
/// late wake-ups do not accumulate into drift.
struct AbsoluteClock {
    start: libc::timespec,
}

fn now_monotonic() -> libc::timespec {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts
}

fn ts_ns(ts: &libc::timespec) -> i128 {
    i128::from(ts.tv_sec) * 1_000_000_000 + i128::from(ts.tv_nsec)
}

impl AbsoluteClock {
    fn start() -> Self {
        Self {
            start: now_monotonic(),
        }
    }

    /// Sleeps until `start + offset`; returns how late it woke (zero if the time had passed
    /// and it did not sleep, then the lateness is how far past it is).
    fn sleep_until(&mut self, offset: Duration) -> Duration {
        let target_ns = ts_ns(&self.start) + offset.as_nanos() as i128;
        let target = libc::timespec {
            tv_sec: (target_ns / 1_000_000_000) as libc::time_t,
            tv_nsec: (target_ns % 1_000_000_000) as libc::c_long,
        };
        loop {
            // SAFETY: valid pointers; a null remainder is allowed with TIMER_ABSTIME.
            let r = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &target,
                    std::ptr::null_mut(),
                )
            };
            if r != libc::EINTR {
                break;
            }
        }
        let late = ts_ns(&now_monotonic()) - target_ns;
        Duration::from_nanos(late.max(0) as u64)
    }
}

/// Applies the real-time settings to the calling thread; returns a warning per setting the
/// host refused (the agent runs on, and says so).
pub fn apply_realtime(rt: &crate::edge::config::Realtime) -> Vec<String> {
    let mut warnings = Vec::new();
    let errno = || std::io::Error::last_os_error().to_string();
    if rt.lock_memory {
        // SAFETY: plain syscall with flags.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
            warnings.push(format!(
                "mlockall refused ({}): page faults may delay cycles; give the agent \
                 CAP_IPC_LOCK or a memlock ulimit",
                errno()
            ));
        }
    }
    if let Some(cpu) = rt.cpu_core {
        // SAFETY: a zeroed cpu_set_t is empty; CPU_SET stays inside it for cpu < CPU_SETSIZE.
        let r = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            if cpu < libc::CPU_SETSIZE as usize {
                libc::CPU_SET(cpu, &mut set);
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
            } else {
                -1
            }
        };
        if r != 0 {
            warnings.push(format!(
                "pinning the cycle to core {cpu} refused ({})",
                errno()
            ));
        }
    }
    if rt.priority > 0 {
        let param = libc::sched_param {
            sched_priority: i32::from(rt.priority),
        };
        // SAFETY: a valid sched_param for the calling thread (pid 0).
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
            warnings.push(format!(
                "SCHED_FIFO priority {} refused ({}): the cycle runs under the normal \
                 scheduler; give the agent CAP_SYS_NICE or an rtprio ulimit",
                rt.priority,
                errno()
            ));
        }
    }
    warnings
}

/// The command a link publishes for sample `seq` (for tests that play the server).
pub fn answer(shared: &Shared, seq: u64, deadline_s: f64, tau_nm: [f64; MAX_JOINTS]) {
    shared.publish_command(&TorqueCommand {
        seq,
        deadline_s,
        tau_nm,
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::edge::bus::sim::{SimBus, SimClock};
    use crate::edge::config::EdgeConfig;

    fn config() -> CycleConfig {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/edge-sim.toml");
        let c = EdgeConfig::load(std::path::Path::new(path)).unwrap();
        CycleConfig::from_edge(&c)
    }

    /// A cycle on simulated drives, brought up, with the link "up" (the test plays the server).
    fn cycle() -> (Cycle<SimBus>, Arc<Shared>) {
        let cfg = config();
        let mut bus = SimBus::for_joints(
            crate::model::ArmModel::paper_arm(),
            &cfg.joints,
            &[0.0; 4],
            cfg.period,
            SimClock::Virtual,
        )
        .unwrap();
        let mut ready = vec![];
        bring_up(&mut bus, &cfg, &mut |n, _| ready.push(n)).unwrap();
        assert_eq!(ready.len(), 4);
        let shared = Shared::new();
        shared.link_up.store(true, Ordering::Release);
        (Cycle::new(bus, cfg, shared.clone()).unwrap(), shared)
    }

    /// Runs `cycles` cycles; before each, answers the last sample with `tau` (if given).
    fn run(c: &mut Cycle<SimBus>, shared: &Shared, cycles: u64, tau: Option<[f64; MAX_JOINTS]>) {
        for _ in 0..cycles {
            if let (Some(tau), Some(s)) = (tau, shared.latest_state()) {
                answer(shared, s.seq, s.t_s + 1.5 * c.period_s, tau);
            }
            let now = c.k as f64 * c.period_s;
            c.step(now);
        }
    }

    fn armed() -> (Cycle<SimBus>, Arc<Shared>) {
        let (mut c, shared) = cycle();
        run(&mut c, &shared, 3, None);
        assert_eq!(c.phase(), Phase::Disarmed, "never armed by itself");
        shared.request_arm();
        run(&mut c, &shared, 10, Some([0.0; MAX_JOINTS]));
        assert_eq!(c.phase(), Phase::Running);
        (c, shared)
    }

    fn demand(c: &mut Cycle<SimBus>, j: usize) -> i16 {
        c.bus_mut().drive_mut(j).unwrap().torque_demand_per_mille()
    }

    #[test]
    fn torques_reach_the_drives_in_their_units_and_signs() {
        let (mut c, shared) = armed();
        let tau = [2.0, 1.0, -0.5, 0.25, 0.0, 0.0, 0.0];
        run(&mut c, &shared, 1, Some(tau));
        // Rate limits ramp the first cycles; after a few the command is applied as is.
        run(&mut c, &shared, 5, Some(tau));
        for j in 0..4 {
            let u = c.cfg.joints[j].units;
            assert_eq!(
                demand(&mut c, j),
                u.torque_to_per_mille(tau[j]).value,
                "joint {j}"
            );
        }
        // Joint 1 turns the other way: a positive joint torque is a negative motor torque.
        assert!(demand(&mut c, 1) < 0 && demand(&mut c, 0) > 0);
        let r = shared.report().unwrap();
        assert_eq!(r.commanded_nm[..4], tau[..4]);
        assert!((r.applied_nm[0] - 2.0).abs() < 0.01, "{:?}", r.applied_nm);
    }

    fn stopped_for(c: &Cycle<SimBus>) -> StopReason {
        match c.phase() {
            Phase::Stopped(why) => why,
            p => panic!("not stopped: {p:?}"),
        }
    }

    fn all_quick_stopped(c: &mut Cycle<SimBus>) -> bool {
        (0..4).all(|j| {
            let d = c.bus_mut().drive_mut(j).unwrap();
            d.torque_demand_per_mille() == 0 && d.state() != PowerState::OperationEnabled
        })
    }

    #[test]
    fn a_lost_server_stops_every_drive_and_nothing_re_enables_until_an_arm() {
        let (mut c, shared) = armed();
        run(&mut c, &shared, 5, Some([1.0; MAX_JOINTS]));
        shared.link_up.store(false, Ordering::Release);
        run(&mut c, &shared, 1, None);
        assert_eq!(stopped_for(&c), StopReason::Fault(Fault::ServerLost));
        run(&mut c, &shared, 2, None);
        assert!(all_quick_stopped(&mut c));
        // The server comes back and answers: still stopped.
        shared.link_up.store(true, Ordering::Release);
        run(&mut c, &shared, 50, Some([1.0; MAX_JOINTS]));
        assert!(matches!(c.phase(), Phase::Stopped(_)));
        assert!(all_quick_stopped(&mut c));
        shared.request_arm();
        run(&mut c, &shared, 10, Some([1.0; MAX_JOINTS]));
        assert_eq!(c.phase(), Phase::Running);
    }

    #[test]
    fn k_missed_commands_ride_through_then_stop() {
        let (mut c, shared) = armed();
        run(&mut c, &shared, 5, Some([1.0; MAX_JOINTS]));
        let k = c.cfg.max_misses as u64;
        run(&mut c, &shared, k, None);
        assert_eq!(c.phase(), Phase::Running, "{k} misses are ridden through");
        run(&mut c, &shared, 1, None);
        assert_eq!(stopped_for(&c), StopReason::MissedDeadlines(k as u32 + 1));
    }

    #[test]
    fn a_stale_command_is_never_applied_as_fresh() {
        let (mut c, shared) = armed();
        run(&mut c, &shared, 3, Some([0.0; MAX_JOINTS]));
        // A command for an old sample, whose deadline has passed.
        let s = shared.latest_state().unwrap();
        answer(
            &shared,
            s.seq - 2,
            s.t_s - 0.5 * c.period_s,
            [5.0; MAX_JOINTS],
        );
        run(&mut c, &shared, 1, None);
        assert_eq!(demand(&mut c, 0), 0);
        assert_eq!(shared.report().unwrap().misses, 1);
    }

    #[test]
    fn a_drive_fault_stops_the_arm_and_an_arm_needs_the_cause_gone() {
        let (mut c, shared) = armed();
        // Short, so the unpowered arm has no time to fall beyond its limits meanwhile.
        c.cfg.enable_timeout = Duration::from_millis(40);
        c.bus_mut().inject_fault(2, 0x8611);
        run(&mut c, &shared, 1, Some([0.0; MAX_JOINTS]));
        assert_eq!(
            stopped_for(&c),
            StopReason::Fault(Fault::DriveFault {
                joint: 2,
                emcy_code: 0x8611
            })
        );
        // The fault is still present: the arm's fault reset cannot clear it; enabling times out.
        shared.request_arm();
        let timeout_cycles = (c.cfg.enable_timeout.as_secs_f64() / c.period_s) as u64 + 5;
        run(&mut c, &shared, timeout_cycles, Some([0.0; MAX_JOINTS]));
        assert_eq!(
            stopped_for(&c),
            StopReason::Fault(Fault::EnableTimeout { joint: 2 })
        );
        c.bus_mut().drive_mut(2).unwrap().clear_fault();
        shared.request_arm();
        run(&mut c, &shared, 10, Some([0.0; MAX_JOINTS]));
        assert_eq!(c.phase(), Phase::Running);
    }

    #[test]
    fn a_silent_drive_heartbeat_stops_the_arm_within_its_timeout() {
        let (mut c, shared) = armed();
        c.bus_mut().drive_mut(3).unwrap().mute_heartbeat(true);
        let limit = (c.cfg.drive_heartbeat_timeout.as_secs_f64() / c.period_s) as u64 + 2;
        let mut cycles = 0;
        while c.phase() == Phase::Running && cycles < 2 * limit {
            run(&mut c, &shared, 1, Some([0.0; MAX_JOINTS]));
            cycles += 1;
        }
        assert_eq!(
            stopped_for(&c),
            StopReason::Fault(Fault::HeartbeatLost { joint: 3 })
        );
        assert!(cycles <= limit, "{cycles} cycles > {limit}");
        // Still silent: the arm is refused, and says why.
        shared.request_arm();
        run(&mut c, &shared, 2, Some([0.0; MAX_JOINTS]));
        assert_eq!(
            shared.report().unwrap().refusal,
            Some(Refusal::DriveSilent { joint: 3 })
        );
        assert!(matches!(c.phase(), Phase::Stopped(_)));
        c.bus_mut().drive_mut(3).unwrap().mute_heartbeat(false);
        run(&mut c, &shared, 60, Some([0.0; MAX_JOINTS]));
        shared.request_arm();
        run(&mut c, &shared, 10, Some([0.0; MAX_JOINTS]));
        assert_eq!(c.phase(), Phase::Running);
    }

    #[test]
    fn a_rebooted_drive_stops_the_arm_and_refuses_an_arm() {
        let (mut c, shared) = armed();
        let node = c.cfg.joints[1].node;
        let reset = crate::canopen::Nmt::ResetNode.frame(Some(node));
        c.bus_mut().send(&reset).unwrap();
        run(&mut c, &shared, 2, Some([0.0; MAX_JOINTS]));
        assert_eq!(
            stopped_for(&c),
            StopReason::Fault(Fault::LeftOperational { joint: 1 })
        );
        shared.request_arm();
        run(&mut c, &shared, 5, Some([0.0; MAX_JOINTS]));
        assert!(matches!(c.phase(), Phase::Stopped(_)));
        assert_eq!(
            shared.report().unwrap().refusal,
            Some(Refusal::DriveNotOperational { joint: 1 })
        );
    }

    #[test]
    fn a_joint_beyond_its_limit_stops_the_arm() {
        let (mut c, shared) = armed();
        // Push joint 3 (light, 10 N·m) at full torque until it leaves its ±2.5 rad.
        let mut cycles = 0;
        while c.phase() == Phase::Running && cycles < 5000 {
            run(
                &mut c,
                &shared,
                1,
                Some([0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0]),
            );
            cycles += 1;
        }
        match stopped_for(&c) {
            StopReason::PositionLimit { joint: 3, .. }
            | StopReason::VelocityLimit { joint: 3, .. } => {}
            other => panic!("{other:?}"),
        }
        assert!(all_quick_stopped(&mut c));
    }

    #[test]
    fn a_torque_beyond_the_envelope_stops_the_arm() {
        let (mut c, shared) = armed();
        run(
            &mut c,
            &shared,
            3,
            Some([29.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
        );
        assert_eq!(c.phase(), Phase::Running, "within the limit");
        run(
            &mut c,
            &shared,
            2,
            Some([45.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
        );
        assert_eq!(
            stopped_for(&c),
            StopReason::TorqueBeyondEnvelope {
                joint: 0,
                tau_nm: 45.0
            }
        );
    }

    #[test]
    fn an_operator_stop_is_immediate() {
        let (mut c, shared) = armed();
        shared.request_stop();
        run(&mut c, &shared, 1, Some([1.0; MAX_JOINTS]));
        assert_eq!(stopped_for(&c), StopReason::Operator);
        assert_eq!(demand(&mut c, 0), 0);
    }
}
