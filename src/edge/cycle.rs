//! The agent's cycle thread: one cycle per period on drives that [`crate::edge::bring_up`]
//! made operational, as read → update → write (the shape of ros2_control):
//!
//! ```text
//! read     the frames that arrived since the last cycle (late TPDOs, heartbeats, EMCY), the
//!          operator's requests and the link's newest torque command → plain-value `Inputs`
//! update   `CycleLogic::update(now_s, &inputs) -> Outputs`: enabling, watchdogs, the safety
//!          supervisor, controlwords and per-mille torques, the report (pure: no bus, no clock)
//! write    RPDO1 to every drive (controlword + target torque), SYNC, the agent's heartbeat
//! ```
//!
//! The drives answer the SYNC within the same cycle, so after the write the cycle collects
//! those TPDOs (waiting until half the period has gone) and publishes them as the state sample
//! (seq k, t_k) for the link; they are also what the next cycle's read hands to `update`.
//!
//! The torque computed from sample k is applied at cycle k + 1: every command carries the
//! deadline t_k + 1.5 periods, so it counts at cycle k + 1 and never later. Nothing here
//! allocates after the bring-up, locks, or waits for the network.
//!
//! With `lockstep` (sim only), the publication is followed by a wait for the command answering
//! sample k instead of the clock: the run is deterministic, whatever the machine's load.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::{JointState, Phase, Report, Shared, TorqueCommand};
use crate::canopen::{heartbeat_frame, sync_frame, CanFrame, Message, NmtState, NodeId};
use crate::cia402::DeviceCommand;
use crate::edge::bring_up::Operational;
use crate::edge::bus::{BusError, CanBus};
use crate::edge::cycle_config::CycleConfig;
use crate::edge::cycle_logic::{CycleLogic, DriveInputs, Events, Inputs, Outputs};
use crate::edge::realtime::AbsoluteClock;
use crate::epos4::cst;
use crate::epos4::cst::Feedback;
use crate::model::MAX_JOINTS;
use crate::safety::{StopReason, TorqueSetpoint};

/// How long a lockstep cycle waits for this SYNC's TPDOs: the simulated drives answer at once,
/// but the machine may be loaded; the clock does not matter in lockstep.
const LOCKSTEP_FEEDBACK_WINDOW: Duration = Duration::from_millis(100);
/// How long a lockstep cycle waits for the server's answer before it cycles on: a stuck server
/// must not stall the agent for ever (the supervisor counts the misses).
const LOCKSTEP_ANSWER_LIMIT: Duration = Duration::from_secs(10);

/// What the frames said of one drive, between cycles.
#[derive(Debug, Clone, Copy, Default)]
struct DriveImage {
    statusword: u16,
    position_inc: i32,
    velocity_rpm: i32,
    torque_per_mille: i16,
    /// TPDOs of the current SYNC received.
    got_tpdo1: bool,
    got_tpdo2: bool,
    /// A TPDO1 arrived in this cycle so far (late ones count: the drive is alive).
    heard: bool,
    /// `heard`, as of the end of the last cycle (what the next update is told).
    answered: bool,
    /// Likewise for TPDO2, watched on its own: without it q̇ is stale.
    heard_tpdo2: bool,
    answered_tpdo2: bool,
    last_heartbeat_s: f64,
    nmt: Option<NmtState>,
    /// The first EMCY with a non-zero code since the last read.
    emcy: Option<u16>,
}

/// The cycle's state; [`Cycle::step`] is one cycle.
pub struct Cycle<B: CanBus> {
    bus: B,
    cfg: CycleConfig,
    shared: Arc<Shared>,
    logic: CycleLogic,
    drives: [DriveImage; MAX_JOINTS],
    n: usize,
    /// The joints' state from the TPDOs that answered the last SYNC.
    q_rad: [f64; MAX_JOINTS],
    qd_rad_s: [f64; MAX_JOINTS],
    prev_q_rad: Option<[f64; MAX_JOINTS]>,
    arm_seen: u64,
    /// Arms the logic accepted, published with every state sample: the link restarts the
    /// session at the first sample after an arm (the arm is bumpless).
    arms: u64,
    stop_seen: u64,
    command_seen: u64,
    next_heartbeat_s: f64,
    /// The transport failed since the last read (the logic latches it until an arm).
    bus_error: bool,
    /// A transport failure was logged since the last arm: once, so a dead bus does not flood
    /// the log.
    bus_error_logged: bool,
    k: u64,
    period_s: f64,
}

impl<B: CanBus> Cycle<B> {
    /// Every drive operational, configured, power stage off: disarmed until an arm.
    pub fn new(up: Operational<B>, shared: Arc<Shared>) -> Result<Self, String> {
        let (bus, cfg) = up.into_parts();
        let logic = CycleLogic::new(&cfg)?;
        let n = cfg.joints.len();
        let mut drives = [DriveImage::default(); MAX_JOINTS];
        for d in &mut drives[..n] {
            d.nmt = Some(NmtState::Operational);
            // No cycle has ended yet: nothing to hold against a drive in the first one.
            (d.answered, d.answered_tpdo2) = (true, true);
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
                statusword: [0; MAX_JOINTS],
                heard: [false; MAX_JOINTS],
            }
            .words(),
        );
        Ok(Self {
            bus,
            n,
            logic,
            drives,
            q_rad: [0.0; MAX_JOINTS],
            qd_rad_s: [0.0; MAX_JOINTS],
            prev_q_rad: None,
            arm_seen: shared.arm_requests.load(Ordering::Acquire),
            arms: 0,
            stop_seen: shared.stop_requests.load(Ordering::Acquire),
            command_seen: shared.command.version(),
            next_heartbeat_s: 0.0,
            bus_error: false,
            bus_error_logged: false,
            k: 0,
            period_s: cfg.period.as_secs_f64(),
            shared,
            cfg,
        })
    }

    /// The bus (for tests that inject faults on the sim).
    pub fn bus_mut(&mut self) -> &mut B {
        &mut self.bus
    }

    pub fn phase(&self) -> Phase {
        self.logic.phase()
    }

    /// One cycle at `now_s` (the cycle's nominal time, k · period).
    pub fn step(&mut self, now_s: f64) {
        let inputs = self.read(now_s);
        let outputs = self.logic.update(now_s, &inputs);
        self.log_and_count(&outputs.events);
        self.write(now_s, &outputs);
        self.collect_feedback(now_s);
        self.publish(now_s, &outputs.report);
    }

    /// Read: what arrived since the last cycle, and the operator's and the link's news.
    fn read(&mut self, now_s: f64) -> Inputs {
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
            // Heartbeat ages count on the cycle's clock, which starts now (the bring-up has just
            // heard every drive say operational).
            for d in &mut self.drives[..self.n] {
                d.last_heartbeat_s = now_s;
            }
        }
        let stops = self.shared.stop_requests.load(Ordering::Acquire);
        let stop_requested = stops != self.stop_seen;
        self.stop_seen = stops;
        let arms = self.shared.arm_requests.load(Ordering::Acquire);
        let arm_requested = arms != self.arm_seen;
        self.arm_seen = arms;
        let command = match self.shared.latest_command() {
            Some((v, c)) if v != self.command_seen => {
                self.command_seen = v;
                Some(TorqueSetpoint {
                    deadline_s: c.deadline_s,
                    tau_nm: c.tau_nm,
                })
            }
            _ => None,
        };
        let mut inputs = Inputs {
            cycle: self.k,
            drives: [DriveInputs::default(); MAX_JOINTS],
            command,
            link_up: self.shared.link_up.load(Ordering::Acquire),
            arm_requested,
            stop_requested,
            bus_error: std::mem::take(&mut self.bus_error),
        };
        for j in 0..self.n {
            let d = &mut self.drives[j];
            inputs.drives[j] = DriveInputs {
                statusword: d.statusword,
                q_rad: self.q_rad[j],
                qd_rad_s: self.qd_rad_s[j],
                tau_actual_nm: self.cfg.joints[j]
                    .units
                    .per_mille_to_torque_nm(d.torque_per_mille),
                nmt: d.nmt,
                heartbeat_age_s: now_s - d.last_heartbeat_s,
                emcy_code: d.emcy.take(),
                answered: d.answered,
                answered_tpdo2: d.answered_tpdo2,
            };
        }
        inputs
    }

    /// What the update decided that the log and the counters must hear, in its order.
    fn log_and_count(&mut self, events: &Events) {
        if events.stopped_on_request {
            self.count_stop(StopReason::Operator);
        }
        if events.arming {
            // The sample this cycle publishes is the first of the arm: the session restarts
            // there, before any torque of it is applied (enabling applies none).
            self.arms = self.arms.wrapping_add(1);
            // The arm acknowledged any transport failure: a new one is news again.
            self.bus_error_logged = false;
            tracing::info!("arming: enabling every drive");
        }
        if events.armed {
            tracing::info!("armed: every drive in Operation enabled, torque on");
        }
        if events.missed {
            self.shared.stats.misses.fetch_add(1, Ordering::Relaxed);
        }
        if let Some(why) = events.stopped {
            self.count_stop(why);
        }
    }

    fn count_stop(&self, why: StopReason) {
        self.shared.stats.stops.fetch_add(1, Ordering::Relaxed);
        tracing::warn!(reason = %why, "quick stop");
    }

    /// Write: RPDOs, SYNC, and (when due) the agent's heartbeat.
    fn write(&mut self, now_s: f64, outputs: &Outputs) {
        for j in 0..self.n {
            let f = cst::rpdo1(
                self.cfg.joints[j].node,
                outputs.controlword[j],
                outputs.torque_per_mille[j],
            );
            self.send(&f);
        }
        self.send(&sync_frame());
        if now_s >= self.next_heartbeat_s {
            self.send(&heartbeat_frame(self.cfg.agent_node, NmtState::Operational));
            self.next_heartbeat_s = now_s + self.cfg.own_heartbeat_period.as_secs_f64();
        }
    }

    /// The TPDOs that answer this cycle's SYNC, waited for until half the period has gone;
    /// then the joints' state they give.
    fn collect_feedback(&mut self, now_s: f64) {
        // Only what arrives after the SYNC answers it.
        for d in &mut self.drives[..self.n] {
            d.got_tpdo1 = false;
            d.got_tpdo2 = false;
        }
        let want_tpdo2 = self.cfg.feedback == Feedback::Full;
        let window = if self.cfg.lockstep {
            LOCKSTEP_FEEDBACK_WINDOW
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
            (d.answered, d.answered_tpdo2) = (d.heard, d.heard_tpdo2);
            (d.heard, d.heard_tpdo2) = (false, false);
            let u = &self.cfg.joints[j].units;
            self.q_rad[j] = u.increments_to_rad(d.position_inc);
            self.qd_rad_s[j] = match (want_tpdo2, self.prev_q_rad) {
                (true, _) => u.rpm_to_rad_s(d.velocity_rpm),
                (false, Some(prev)) => (self.q_rad[j] - prev[j]) / self.period_s,
                (false, None) => 0.0,
            };
        }
        self.prev_q_rad = Some(self.q_rad);
    }

    /// The state sample for the link and the report for the operator; the cycle is done.
    fn publish(&mut self, now_s: f64, report: &Report) {
        self.shared.publish_state(&JointState {
            seq: self.k,
            t_s: now_s,
            q_rad: self.q_rad,
            qd_rad_s: self.qd_rad_s,
            arms: self.arms,
        });
        self.shared.report.publish(&report.words());
        self.shared.stats.cycles.fetch_add(1, Ordering::Relaxed);
        self.shared
            .stats
            .longest_miss_streak
            .fetch_max(u64::from(report.misses), Ordering::Relaxed);
        self.shared.beat();
        self.k = self.k.saturating_add(1);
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
                            (d.velocity_rpm, d.torque_per_mille) = (v, t);
                            (d.got_tpdo2, d.heard_tpdo2) = (true, true);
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

    fn send(&mut self, f: &CanFrame) {
        if let Err(e) = self.bus.send(f) {
            self.on_bus_error(&e);
        }
    }

    fn on_bus_error(&mut self, e: &BusError) {
        self.shared.stats.bus_errors.fetch_add(1, Ordering::Relaxed);
        if !self.bus_error_logged {
            tracing::error!(error = %e, "CAN transport failed");
        }
        self.bus_error_logged = true;
        self.bus_error = true;
    }

    /// Waits (lockstep) for the command answering the last published sample, up to `limit`.
    fn wait_for_answer(&self, limit: Duration) {
        if !self.shared.link_up.load(Ordering::Acquire) {
            std::thread::sleep(self.cfg.period);
            return;
        }
        let want = self.k.saturating_sub(1);
        let until = Instant::now() + limit;
        while Instant::now() < until && !self.shared.shutdown.load(Ordering::Acquire) {
            // Waiting for the server is not a stall: the watchdog must hear the thread.
            self.shared.beat();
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
                    self.k = self.k.saturating_add(behind);
                }
            }
            let now_s = self.k as f64 * self.period_s;
            let began = Instant::now();
            self.step(now_s);
            self.shared.stats.work.observe(began.elapsed());
            if self.cfg.lockstep {
                self.wait_for_answer(LOCKSTEP_ANSWER_LIMIT);
            }
        }
        if self.logic.stop(StopReason::Operator) {
            self.count_stop(StopReason::Operator);
        }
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
    use crate::cia402::PowerState;
    use crate::edge::bring_up::bring_up;
    use crate::edge::bus::sim::{SimBus, SimClock};
    use crate::edge::config::EdgeConfig;
    use crate::edge::Refusal;
    use crate::safety::Fault;

    fn config() -> CycleConfig {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/edge-sim.toml");
        let c = EdgeConfig::load(std::path::Path::new(path)).unwrap();
        CycleConfig::from_edge(&c)
    }

    /// A cycle on simulated drives, brought up, with the link "up" (the test plays the server).
    fn cycle_with(cfg: CycleConfig) -> (Cycle<SimBus>, Arc<Shared>) {
        let bus = SimBus::for_joints(
            crate::model::ArmModel::paper_arm(),
            &cfg.joints,
            &[0.0; 4],
            cfg.period,
            SimClock::Virtual,
        )
        .unwrap();
        let mut ready = vec![];
        let up = bring_up(bus, cfg, &mut |n, _| ready.push(n)).unwrap();
        assert_eq!(ready.len(), 4);
        let shared = Shared::new();
        shared.link_up.store(true, Ordering::Release);
        (Cycle::new(up, shared.clone()).unwrap(), shared)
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
        armed_with(config())
    }

    fn armed_with(cfg: CycleConfig) -> (Cycle<SimBus>, Arc<Shared>) {
        let (mut c, shared) = cycle_with(cfg);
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

    /// No drive applies the server's torque any more (a stop ramp may still brake).
    fn all_quick_stopped(c: &mut Cycle<SimBus>) -> bool {
        (0..4).all(|j| c.bus_mut().drive_mut(j).unwrap().state() != PowerState::OperationEnabled)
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

    fn states(c: &mut Cycle<SimBus>) -> Vec<PowerState> {
        (0..4)
            .map(|j| c.bus_mut().drive_mut(j).unwrap().state())
            .collect()
    }

    /// The stop on the EPOS4's defaults: whatever 0x605A the drive had, the agent wrote its
    /// policy's code and drives every drive to Switch on disabled in the end (before, the agent
    /// sent the quick stop for ever and a drive with the default 0x605A = 6 stayed powered).
    #[test]
    fn a_stop_ends_with_every_drive_switched_off_with_either_policy() {
        use crate::edge::config::StopPolicy;
        // `disable` (the example's): the drive ramps and switches off by itself (0x605A = 2).
        let (mut c, shared) = armed();
        for j in 0..4 {
            let d = c.bus_mut().drive_mut(j).unwrap();
            assert_eq!(d.quick_stop_option().code(), 2, "written at bring-up");
        }
        run(&mut c, &shared, 20, Some([1.0; MAX_JOINTS]));
        shared.request_stop();
        let bound_s = c
            .cfg
            .joints
            .iter()
            .map(|j| j.powered_stop_s())
            .fold(0.0, f64::max);
        let bound = (bound_s / c.period_s).ceil() as u64 + 2;
        run(&mut c, &shared, bound, None);
        assert_eq!(states(&mut c), vec![PowerState::SwitchOnDisabled; 4]);
        let r = shared.report().unwrap();
        assert!((0..4).all(|j| r.drive_state(j) == PowerState::SwitchOnDisabled));

        // `hold`: powered in Quick stop active for `hold_s`, then Disable voltage from the agent.
        let mut cfg = config();
        for j in &mut cfg.joints {
            j.stop = StopPolicy::Hold { hold_s: 0.2 };
        }
        let (mut c, shared) = armed_with(cfg);
        for j in 0..4 {
            let d = c.bus_mut().drive_mut(j).unwrap();
            assert_eq!(d.quick_stop_option().code(), 6, "written at bring-up");
        }
        shared.request_stop();
        run(&mut c, &shared, 50, None); // 0.1 s
        assert_eq!(
            states(&mut c),
            vec![PowerState::QuickStopActive; 4],
            "held, powered"
        );
        run(&mut c, &shared, 52, None); // past 0.2 s
        assert_eq!(states(&mut c), vec![PowerState::SwitchOnDisabled; 4]);
        // A re-arm walks the legal way (Switch on disabled → Ready → Enabled).
        shared.request_arm();
        run(&mut c, &shared, 10, Some([0.0; MAX_JOINTS]));
        assert_eq!(c.phase(), Phase::Running);
    }

    /// A re-arm while a drive still holds in Quick stop active goes through Switch on disabled
    /// (transition 12), legal for every option code, not straight to Operation enabled.
    #[test]
    fn a_re_arm_from_quick_stop_active_goes_through_switch_on_disabled() {
        use crate::edge::config::StopPolicy;
        let mut cfg = config();
        for j in &mut cfg.joints {
            j.stop = StopPolicy::Hold { hold_s: 10.0 };
        }
        let (mut c, shared) = armed_with(cfg);
        shared.request_stop();
        run(&mut c, &shared, 5, None);
        assert_eq!(states(&mut c), vec![PowerState::QuickStopActive; 4]);
        shared.request_arm();
        run(&mut c, &shared, 1, Some([0.0; MAX_JOINTS]));
        assert_eq!(states(&mut c), vec![PowerState::SwitchOnDisabled; 4]);
        run(&mut c, &shared, 10, Some([0.0; MAX_JOINTS]));
        assert_eq!(c.phase(), Phase::Running);
    }

    #[test]
    fn k_missed_commands_ride_through_then_stop() {
        let (mut c, shared) = armed();
        run(&mut c, &shared, 5, Some([1.0; MAX_JOINTS]));
        let k = c.cfg.max_misses as u64;
        run(&mut c, &shared, k, None);
        assert_eq!(c.phase(), Phase::Running, "{k} misses are ridden through");
        assert_eq!(shared.stats.longest_miss_streak.load(Ordering::Relaxed), k);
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
        let mut cfg = config();
        // Short, so the unpowered arm has no time to fall beyond its limits meanwhile.
        cfg.enable_timeout = Duration::from_millis(40);
        let (mut c, shared) = armed_with(cfg);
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
    fn a_drive_whose_tpdo2_is_lost_stops_the_arm_for_lost_feedback() {
        let (mut c, shared) = armed();
        assert_eq!(c.cfg.feedback, Feedback::Full);
        // Its TPDO1 (statusword, position) still comes; its velocity would be stale.
        c.bus_mut().drive_mut(2).unwrap().mute_tpdo(2, true);
        let limit = u64::from(c.cfg.feedback_timeout_cycles) + 2;
        let mut cycles = 0;
        while c.phase() == Phase::Running && cycles < 10 * limit {
            run(&mut c, &shared, 1, Some([0.0; MAX_JOINTS]));
            cycles += 1;
        }
        assert_eq!(
            stopped_for(&c),
            StopReason::Fault(Fault::FeedbackLost { joint: 2 })
        );
        assert!(cycles <= limit, "{cycles} cycles > {limit}");
        run(&mut c, &shared, 2, None);
        assert!(all_quick_stopped(&mut c));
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
