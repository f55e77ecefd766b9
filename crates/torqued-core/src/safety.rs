//! The edge agent's safety envelope, as a pure per-cycle function: what torque may reach the
//! drives this cycle, and when the arm must stop. No I/O, no allocation, deterministic.
//!
//! Rules (issue 5):
//! - A torque command is applied only before its deadline. A cycle without a fresh command is a
//!   *miss*: for up to `max_misses` consecutive misses the last applied torque is held, ramped
//!   linearly towards zero; one more and the arm stops. The count saturates, and `max_misses`
//!   must be below `u32::MAX`, so the stop is always reachable.
//! - Every applied torque is clamped to the joint's limit and rate-limited; a non-finite command
//!   stops the arm (it is never clamped into something that looks valid), and so does, with
//!   [`Supervisor::stop_beyond`], a command too far beyond the limit.
//! - A joint beyond its position or velocity limit, a drive fault, a lost heartbeat, a drive
//!   leaving Operation enabled, bus-off, or the server stream lost: stop.
//! - A stop is a coordinated quick stop of every joint, with zero torque. The supervisor never
//!   re-arms by itself: only [`Supervisor::arm`], an explicit operator action, does.
//!
//! ```
//! use torqued_core::safety::{Envelope, Input, Supervisor, TorqueSetpoint, SupervisorState};
//! let env = Envelope::uniform(4, 30.0, 3000.0, (-3.0, 3.0), 5.0);
//! let mut s = Supervisor::new(env, 5, 0.002).unwrap();
//! assert_eq!(s.state(), SupervisorState::Disarmed);
//! s.arm();
//! let cmd = TorqueSetpoint { deadline_s: 0.004, tau_nm: [1.0; 7] };
//! let out = s.step(&Input { now_s: 0.002, q_rad: [0.0; 7], qd_rad_s: [0.0; 7], command: Some(cmd), fault: None });
//! assert_eq!(out.tau_nm[0], 1.0);
//! ```

use crate::model::MAX_JOINTS;

/// The limits the agent's config sets and no client can change.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope {
    pub dof: usize,
    pub torque_limit_nm: [f64; MAX_JOINTS],
    /// Largest change of applied torque per second, N·m/s.
    pub torque_rate_limit_nm_s: [f64; MAX_JOINTS],
    pub position_limits_rad: [(f64, f64); MAX_JOINTS],
    pub velocity_limit_rad_s: [f64; MAX_JOINTS],
}

impl Envelope {
    /// The same limits on every joint.
    pub fn uniform(
        dof: usize,
        torque_nm: f64,
        rate_nm_s: f64,
        position_rad: (f64, f64),
        velocity_rad_s: f64,
    ) -> Self {
        Self {
            dof,
            torque_limit_nm: [torque_nm; MAX_JOINTS],
            torque_rate_limit_nm_s: [rate_nm_s; MAX_JOINTS],
            position_limits_rad: [position_rad; MAX_JOINTS],
            velocity_limit_rad_s: [velocity_rad_s; MAX_JOINTS],
        }
    }

    /// Checks every limit; the error names the joint and the limit.
    pub fn validate(&self) -> Result<(), EnvelopeError> {
        if !(1..=MAX_JOINTS).contains(&self.dof) {
            return Err(EnvelopeError {
                joint: None,
                key: "dof",
                reason: format!("must be in 1..={MAX_JOINTS}, got {}", self.dof),
            });
        }
        for j in 0..self.dof {
            let bad = |key: &'static str, reason: String| EnvelopeError {
                joint: Some(j),
                key,
                reason,
            };
            let pos = |v: f64| v.is_finite() && v > 0.0;
            if !pos(self.torque_limit_nm[j]) {
                return Err(bad("torque_limit_nm", "must be finite and > 0".into()));
            }
            if !pos(self.torque_rate_limit_nm_s[j]) {
                return Err(bad("torque_rate_nm_s", "must be finite and > 0".into()));
            }
            if !pos(self.velocity_limit_rad_s[j]) {
                return Err(bad("velocity_limit_rad_s", "must be finite and > 0".into()));
            }
            let (lo, hi) = self.position_limits_rad[j];
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(bad(
                    "position_limits_rad",
                    format!("need finite min < max, got ({lo}, {hi})"),
                ));
            }
        }
        Ok(())
    }
}

/// A limit of an [`Envelope`] that cannot be used. Structured so that a config loader can point
/// at the joint's table without reading the message back.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: {reason}", self.field())]
pub struct EnvelopeError {
    /// The joint whose limit it is; `None` for the joint count (`dof`).
    pub joint: Option<usize>,
    /// The limit as the edge config spells it (`torque_rate_nm_s` is
    /// [`Envelope::torque_rate_limit_nm_s`]).
    pub key: &'static str,
    pub reason: String,
}

impl EnvelopeError {
    /// `joint[j].key`, or `key` for the joint count.
    pub fn field(&self) -> String {
        match self.joint {
            Some(j) => format!("joint[{j}].{}", self.key),
            None => self.key.to_string(),
        }
    }
}

/// Why the arm stopped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StopReason {
    /// No fresh torque for more than the allowed number of cycles.
    MissedDeadlines(u32),
    BadTorque {
        joint: usize,
    },
    /// A command beyond the joint's torque limit by more than the supervisor's tolerance
    /// ([`Supervisor::stop_beyond`]): the server is not honouring the envelope.
    TorqueBeyondEnvelope {
        joint: usize,
        tau_nm: f64,
    },
    PositionLimit {
        joint: usize,
        q_rad: f64,
    },
    VelocityLimit {
        joint: usize,
        qd_rad_s: f64,
    },
    /// Reported by the drive layer or the transport.
    Fault(Fault),
    /// An operator asked.
    Operator,
}

/// Failures detected outside the supervisor (drive layer, transport, gRPC side).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    ServerLost,
    DriveFault {
        joint: usize,
        emcy_code: u16,
    },
    HeartbeatLost {
        joint: usize,
    },
    LeftOperationEnabled {
        joint: usize,
    },
    /// The drive's NMT state is no longer operational (a reboot, or its error behaviour).
    LeftOperational {
        joint: usize,
    },
    /// A feedback TPDO of the drive (TPDO1, or TPDO2 with full feedback) missing for more
    /// than the configured number of cycles: its position or velocity is stale.
    FeedbackLost {
        joint: usize,
    },
    /// The drive did not reach Operation enabled in time after an arm.
    EnableTimeout {
        joint: usize,
    },
    BusOff,
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StopReason::MissedDeadlines(k) => {
                write!(f, "{k} consecutive cycles without a fresh torque")
            }
            StopReason::BadTorque { joint } => {
                write!(f, "joint {joint}: non-finite torque command")
            }
            StopReason::TorqueBeyondEnvelope { joint, tau_nm } => write!(
                f,
                "joint {joint}: torque command {tau_nm} N·m beyond the envelope's limit"
            ),
            StopReason::PositionLimit { joint, q_rad } => {
                write!(f, "joint {joint}: position {q_rad} rad beyond its limit")
            }
            StopReason::VelocityLimit { joint, qd_rad_s } => write!(
                f,
                "joint {joint}: velocity {qd_rad_s} rad/s beyond its limit"
            ),
            StopReason::Fault(Fault::ServerLost) => write!(f, "the server stream was lost"),
            StopReason::Fault(Fault::DriveFault { joint, emcy_code }) => {
                write!(f, "joint {joint}: drive fault (EMCY {emcy_code:#06x})")
            }
            StopReason::Fault(Fault::HeartbeatLost { joint }) => {
                write!(f, "joint {joint}: drive heartbeat lost")
            }
            StopReason::Fault(Fault::LeftOperationEnabled { joint }) => {
                write!(f, "joint {joint}: drive left Operation enabled")
            }
            StopReason::Fault(Fault::LeftOperational { joint }) => {
                write!(f, "joint {joint}: drive left NMT operational (rebooted?)")
            }
            StopReason::Fault(Fault::FeedbackLost { joint }) => {
                write!(f, "joint {joint}: no feedback PDO from the drive")
            }
            StopReason::Fault(Fault::EnableTimeout { joint }) => {
                write!(
                    f,
                    "joint {joint}: drive did not reach Operation enabled in time"
                )
            }
            StopReason::Fault(Fault::BusOff) => write!(f, "CAN bus off or transport lost"),
            StopReason::Operator => write!(f, "stopped by the operator"),
        }
    }
}

/// Where the supervisor is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SupervisorState {
    /// No torque; waiting for an explicit arm.
    Disarmed,
    /// Torque commands are applied.
    Running,
    /// Stopped for this reason: quick stop, zero torque, until re-armed.
    Stopped(StopReason),
}

/// The newest torque command the gRPC side has handed over.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorqueSetpoint {
    /// On the session's clock, like `now_s`.
    pub deadline_s: f64,
    pub tau_nm: [f64; MAX_JOINTS],
}

/// One cycle's inputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Input {
    pub now_s: f64,
    pub q_rad: [f64; MAX_JOINTS],
    pub qd_rad_s: [f64; MAX_JOINTS],
    /// A command received since the last cycle (`None`: nothing new).
    pub command: Option<TorqueSetpoint>,
    pub fault: Option<Fault>,
}

/// One cycle's outputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Output {
    /// What to write to the drives (joint side, before unit conversion).
    pub tau_nm: [f64; MAX_JOINTS],
    /// Quick-stop every drive (and keep them so) when true.
    pub quick_stop: bool,
    /// Consecutive misses so far (0 when this cycle's command was fresh).
    pub misses: u32,
    /// Set on the cycle that stopped the arm.
    pub stopped: Option<StopReason>,
    /// True where the command was clamped or rate-limited.
    pub limited: [bool; MAX_JOINTS],
}

/// The per-arm supervisor.
#[derive(Debug, Clone)]
pub struct Supervisor {
    env: Envelope,
    max_misses: u32,
    period_s: f64,
    state: SupervisorState,
    misses: u32,
    /// The torque applied last cycle.
    last: [f64; MAX_JOINTS],
    /// The last fresh torque, ramped down from during misses.
    held: [f64; MAX_JOINTS],
    /// Commands beyond limit × this stop the arm; below it they are clamped.
    stop_ratio: f64,
}

impl Supervisor {
    pub fn new(env: Envelope, max_misses: u32, period_s: f64) -> Result<Self, String> {
        env.validate().map_err(|e| e.to_string())?;
        if !(period_s.is_finite() && period_s > 0.0) {
            return Err(format!("period_s: must be > 0, got {period_s}"));
        }
        // The miss count saturates at u32::MAX: with max_misses there too it could never exceed
        // it, and a stalled link would keep its torque for ever.
        if max_misses == u32::MAX {
            return Err(format!(
                "max_misses: must be below {}, got {max_misses}",
                u32::MAX
            ));
        }
        Ok(Self {
            env,
            max_misses,
            period_s,
            state: SupervisorState::Disarmed,
            misses: 0,
            last: [0.0; MAX_JOINTS],
            held: [0.0; MAX_JOINTS],
            stop_ratio: f64::INFINITY,
        })
    }

    /// Stops the arm on a command beyond `ratio` × the joint's torque limit (≥ 1) instead of
    /// clamping it. By default every finite command is clamped; the edge agent, which gives its
    /// server session the same limits, stops beyond 1 % over them.
    pub fn stop_beyond(mut self, ratio: f64) -> Self {
        self.stop_ratio = ratio.max(1.0);
        self
    }

    pub fn state(&self) -> SupervisorState {
        self.state
    }

    /// The explicit operator action that allows torque again (from Disarmed or Stopped).
    pub fn arm(&mut self) {
        self.state = SupervisorState::Running;
        self.misses = 0;
        self.last = [0.0; MAX_JOINTS];
        self.held = [0.0; MAX_JOINTS];
    }

    /// An operator's stop.
    pub fn stop(&mut self) {
        self.state = SupervisorState::Stopped(StopReason::Operator);
    }

    fn halt(&mut self, why: StopReason) -> Output {
        self.state = SupervisorState::Stopped(why);
        self.last = [0.0; MAX_JOINTS];
        Output {
            tau_nm: [0.0; MAX_JOINTS],
            quick_stop: true,
            misses: self.misses,
            stopped: Some(why),
            limited: [false; MAX_JOINTS],
        }
    }

    /// One cycle.
    pub fn step(&mut self, input: &Input) -> Output {
        let n = self.env.dof;
        if self.state != SupervisorState::Running {
            return Output {
                tau_nm: [0.0; MAX_JOINTS],
                quick_stop: matches!(self.state, SupervisorState::Stopped(_)),
                misses: self.misses,
                stopped: None,
                limited: [false; MAX_JOINTS],
            };
        }
        if let Some(f) = input.fault {
            return self.halt(StopReason::Fault(f));
        }
        for j in 0..n {
            let (lo, hi) = self.env.position_limits_rad[j];
            let q = input.q_rad[j];
            if q.is_nan() || q < lo || q > hi {
                return self.halt(StopReason::PositionLimit { joint: j, q_rad: q });
            }
            let qd = input.qd_rad_s[j];
            if qd.is_nan() || qd.abs() > self.env.velocity_limit_rad_s[j] {
                return self.halt(StopReason::VelocityLimit {
                    joint: j,
                    qd_rad_s: qd,
                });
            }
        }
        let fresh = input.command.filter(|c| input.now_s <= c.deadline_s);
        let mut target = [0.0; MAX_JOINTS];
        match fresh {
            Some(c) => {
                if let Some(j) = (0..n).find(|&j| !c.tau_nm[j].is_finite()) {
                    return self.halt(StopReason::BadTorque { joint: j });
                }
                if let Some(j) = (0..n)
                    .find(|&j| c.tau_nm[j].abs() > self.env.torque_limit_nm[j] * self.stop_ratio)
                {
                    return self.halt(StopReason::TorqueBeyondEnvelope {
                        joint: j,
                        tau_nm: c.tau_nm[j],
                    });
                }
                self.misses = 0;
                target[..n].copy_from_slice(&c.tau_nm[..n]);
                self.held = target;
            }
            None => {
                // Saturating: a count that wrapped to 0 would ride through again from the top.
                self.misses = self.misses.saturating_add(1);
                if self.misses > self.max_misses {
                    return self.halt(StopReason::MissedDeadlines(self.misses));
                }
                // Linear ramp: after k misses of K, (K + 1 − k)/(K + 1) of the held torque. In
                // f64, where K + 1 cannot wrap (here k ≤ K).
                let ride_through = f64::from(self.max_misses) + 1.0;
                let keep = (ride_through - f64::from(self.misses)) / ride_through;
                for j in 0..n {
                    target[j] = self.held[j] * keep;
                }
            }
        }
        let mut out = Output {
            tau_nm: [0.0; MAX_JOINTS],
            quick_stop: false,
            misses: self.misses,
            stopped: None,
            limited: [false; MAX_JOINTS],
        };
        for j in 0..n {
            let limit = self.env.torque_limit_nm[j];
            let step = self.env.torque_rate_limit_nm_s[j] * self.period_s;
            let clamped = target[j].clamp(-limit, limit);
            let applied = clamped.clamp(self.last[j] - step, self.last[j] + step);
            out.limited[j] = applied != target[j];
            out.tau_nm[j] = applied;
        }
        self.last = out.tau_nm;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sup() -> Supervisor {
        let mut s = Supervisor::new(
            Envelope::uniform(4, 30.0, 10_000.0, (-3.0, 3.0), 5.0),
            5,
            0.002,
        )
        .unwrap();
        s.arm();
        s
    }

    fn input(now_s: f64, command: Option<TorqueSetpoint>) -> Input {
        Input {
            now_s,
            q_rad: [0.0; MAX_JOINTS],
            qd_rad_s: [0.0; MAX_JOINTS],
            command,
            fault: None,
        }
    }

    fn cmd(deadline_s: f64, tau: f64) -> TorqueSetpoint {
        TorqueSetpoint {
            deadline_s,
            tau_nm: [tau; MAX_JOINTS],
        }
    }

    #[test]
    fn nothing_is_applied_until_armed_and_a_stop_holds_until_rearmed() {
        let mut s =
            Supervisor::new(Envelope::uniform(4, 30.0, 1e4, (-3.0, 3.0), 5.0), 5, 0.002).unwrap();
        let out = s.step(&input(0.0, Some(cmd(1.0, 5.0))));
        assert_eq!((out.tau_nm[0], out.quick_stop), (0.0, false));
        s.arm();
        assert_eq!(s.step(&input(0.0, Some(cmd(1.0, 5.0)))).tau_nm[0], 5.0);
        let mut i = input(0.002, Some(cmd(1.0, 5.0)));
        i.fault = Some(Fault::ServerLost);
        let out = s.step(&i);
        assert_eq!(out.stopped, Some(StopReason::Fault(Fault::ServerLost)));
        assert!(out.quick_stop && out.tau_nm[..4] == [0.0; 4]);
        // Fresh commands do not re-arm it.
        for k in 0..100 {
            let out = s.step(&input(0.004 + k as f64 * 0.002, Some(cmd(10.0, 5.0))));
            assert!(out.quick_stop && out.tau_nm[0] == 0.0);
        }
        s.arm();
        assert_eq!(s.step(&input(0.5, Some(cmd(1.0, 5.0)))).tau_nm[0], 5.0);
    }

    #[test]
    fn an_expired_command_is_a_miss_and_misses_ramp_down_then_stop() {
        let mut s = sup();
        assert_eq!(s.step(&input(0.000, Some(cmd(0.002, 6.0)))).tau_nm[0], 6.0);
        // Late: its deadline has passed.
        let out = s.step(&input(0.004, Some(cmd(0.003, 9.0))));
        assert_eq!(out.misses, 1);
        assert!(
            (out.tau_nm[0] - 5.0).abs() < 1e-12,
            "5/6 of 6 N·m: {}",
            out.tau_nm[0]
        );
        let mut last = out.tau_nm[0];
        for k in 2..=5 {
            let out = s.step(&input(0.002 * k as f64 + 0.002, None));
            assert_eq!(out.misses, k);
            assert!(out.tau_nm[0] < last, "ramping down");
            assert!((out.tau_nm[0] - 6.0 * (6 - k) as f64 / 6.0).abs() < 1e-12);
            last = out.tau_nm[0];
        }
        let out = s.step(&input(0.020, None));
        assert_eq!(out.stopped, Some(StopReason::MissedDeadlines(6)));
        assert!(out.quick_stop);
        // A fresh command within the ride-through resets the count.
        let mut s = sup();
        s.step(&input(0.0, Some(cmd(0.002, 6.0))));
        s.step(&input(0.004, None));
        let out = s.step(&input(0.006, Some(cmd(0.008, 6.0))));
        assert_eq!((out.misses, out.tau_nm[0]), (0, 6.0));
    }

    #[test]
    fn a_miss_count_that_could_never_exceed_max_misses_is_refused() {
        let env = Envelope::uniform(4, 30.0, 1e4, (-3.0, 3.0), 5.0);
        let e = Supervisor::new(env, u32::MAX, 0.002).unwrap_err();
        assert!(e.starts_with("max_misses: must be below"), "{e}");
        // The largest accepted value ramps without wrapping: after one miss, K/(K + 1) held.
        let mut s = Supervisor::new(env, u32::MAX - 1, 0.002).unwrap();
        s.arm();
        s.step(&input(0.0, Some(cmd(0.002, 6.0))));
        let out = s.step(&input(0.004, None));
        assert_eq!((out.misses, out.stopped), (1, None));
        assert!(
            out.tau_nm[0] > 5.999 && out.tau_nm[0] < 6.0,
            "{}",
            out.tau_nm[0]
        );
    }

    #[test]
    fn torque_is_clamped_and_rate_limited_and_nan_stops() {
        let mut s = Supervisor::new(
            Envelope::uniform(4, 30.0, 1000.0, (-3.0, 3.0), 5.0),
            5,
            0.002,
        )
        .unwrap();
        s.arm();
        // 1000 N·m/s × 2 ms = 2 N·m per cycle.
        let out = s.step(&input(0.0, Some(cmd(1.0, 100.0))));
        assert_eq!(out.tau_nm[0], 2.0);
        assert!(out.limited[0]);
        let mut tau = 2.0;
        for k in 1..40 {
            tau = s
                .step(&input(0.002 * k as f64, Some(cmd(1.0, 100.0))))
                .tau_nm[0];
        }
        assert_eq!(tau, 30.0, "clamped to the limit");
        let mut c = cmd(1.0, 1.0);
        c.tau_nm[2] = f64::NAN;
        let out = s.step(&input(0.1, Some(c)));
        assert_eq!(out.stopped, Some(StopReason::BadTorque { joint: 2 }));
    }

    #[test]
    fn with_stop_beyond_a_command_over_the_limit_stops_instead_of_clamping() {
        let env = Envelope::uniform(4, 30.0, 1e6, (-3.0, 3.0), 5.0);
        let mut s = Supervisor::new(env, 5, 0.002).unwrap().stop_beyond(1.01);
        s.arm();
        let out = s.step(&input(0.0, Some(cmd(1.0, 30.2))));
        assert_eq!(out.stopped, None, "within 1 %: clamped");
        assert_eq!(out.tau_nm[0], 30.0);
        let out = s.step(&input(0.002, Some(cmd(1.0, -30.4))));
        assert_eq!(
            out.stopped,
            Some(StopReason::TorqueBeyondEnvelope {
                joint: 0,
                tau_nm: -30.4
            })
        );
        assert!(out.quick_stop);
    }

    #[test]
    fn limits_of_position_and_velocity_stop_the_arm() {
        let mut s = sup();
        let mut i = input(0.0, Some(cmd(1.0, 1.0)));
        i.q_rad[1] = 3.01;
        assert_eq!(
            s.step(&i).stopped,
            Some(StopReason::PositionLimit {
                joint: 1,
                q_rad: 3.01
            })
        );
        let mut s = sup();
        let mut i = input(0.0, Some(cmd(1.0, 1.0)));
        i.qd_rad_s[3] = -5.5;
        assert_eq!(
            s.step(&i).stopped,
            Some(StopReason::VelocityLimit {
                joint: 3,
                qd_rad_s: -5.5
            })
        );
        let mut s = sup();
        let mut i = input(0.0, Some(cmd(1.0, 1.0)));
        i.q_rad[0] = f64::NAN;
        assert!(
            matches!(
                s.step(&i).stopped,
                Some(StopReason::PositionLimit { joint: 0, .. })
            ),
            "NaN position"
        );
    }

    #[test]
    fn every_fault_stops_the_arm_with_its_reason() {
        for f in [
            Fault::ServerLost,
            Fault::DriveFault {
                joint: 2,
                emcy_code: 0x8611,
            },
            Fault::HeartbeatLost { joint: 1 },
            Fault::LeftOperationEnabled { joint: 0 },
            Fault::BusOff,
        ] {
            let mut s = sup();
            let mut i = input(0.0, Some(cmd(1.0, 1.0)));
            i.fault = Some(f);
            let out = s.step(&i);
            assert_eq!(out.stopped, Some(StopReason::Fault(f)));
            assert_eq!(s.state(), SupervisorState::Stopped(StopReason::Fault(f)));
            assert!(!StopReason::Fault(f).to_string().is_empty());
        }
    }

    #[test]
    fn envelopes_are_validated_by_field() {
        let mut e = Envelope::uniform(4, 30.0, 1e3, (-3.0, 3.0), 5.0);
        e.position_limits_rad[2] = (1.0, -1.0);
        let err = e.validate().unwrap_err();
        assert!(err.to_string().starts_with("joint[2].position_limits_rad"));
        assert_eq!((err.joint, err.key), (Some(2), "position_limits_rad"));
        assert_eq!(
            err.to_string(),
            "joint[2].position_limits_rad: need finite min < max, got (1, -1)"
        );
        let e = Envelope::uniform(4, -1.0, 1e3, (-3.0, 3.0), 5.0);
        assert!(e
            .validate()
            .unwrap_err()
            .to_string()
            .starts_with("joint[0].torque_limit_nm"));
        let err = Envelope::uniform(0, 1.0, 1.0, (-1.0, 1.0), 1.0)
            .validate()
            .unwrap_err();
        assert_eq!(err.joint, None);
        assert_eq!(
            err.to_string(),
            format!("dof: must be in 1..={MAX_JOINTS}, got 0")
        );
    }
}
