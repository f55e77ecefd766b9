//! A controller session without its transport: what `torqued serve` (issue 4) runs for each
//! client, and what its tests can drive directly. Pure and deterministic: the session's clock is
//! the state samples' `t_s`, never a wall clock, so the same samples in give bit-identical
//! torques out.
//!
//! Per state sample: validate (nothing changes when a sample is rejected), sample the reference at
//! `t_s`, estimate q̇ if the sample carries none and the session asked for that, step the
//! controller, and return one [`Command`].
//!
//! **Missed samples.** The fractional operators assume one sample per control period h. A sample
//! whose time is k periods after the previous one (k = round(Δt / h), so jitter below h/2 is
//! absorbed) first holds the controller's memory over the k − 1 missed periods
//! ([`Controller::hold`]: the last fractional input and the last integral increment are
//! repeated), then steps. `Command::missed_periods` reports k − 1. A gap of more than
//! [`SessionConfig::max_gap_periods`] is refused: such a session should be closed and a new one
//! opened, or the sample sent as a restart. Holding over costs one memory step per missed
//! period, all within the one sample's call (on a server, a tokio worker): the bound is also the
//! worst-case cost of a sample, [`DEFAULT_MAX_GAP_PERIODS`] steps.
//!
//! **Start: from the state, or as given** ([`Start`]). A session starts at its first sample and
//! restarts at a sample marked [`StateSample::restart`] (the edge agent marks the first sample
//! after each arm). A start always begins with empty controller memory: the fractional
//! operators' history and the super-twisting integral begin at that sample
//! ([`Controller::reset`] on a restart), so nothing wound up before it — a disarmed arm moved
//! by hand while the session kept stepping — reaches the torque. `FromState` also starts the
//! reference at the measured state: q_d = q, q̇_d = q̇ (q̈_d = 0), then a C² quintic blend into the
//! reference over [`SessionConfig::start_blend_s`] ([`StartBlend`]); a hold is placed again
//! where the arm is. The first torque is then what holds the measured state,
//! C(q, q̇)q̇ + G(q), with no kick from e(0) ≠ 0 (D^λ of sig(e)^α jumps to ≈ 500·sig(e0)^0.8 at
//! h = 1 ms) or ė(0) ≠ 0 (ρ1|s|^½). `AsGiven` keeps the reference as given, which is the
//! paper's setting and what `torqued reproduce` runs. Without a choice, a session with an
//! initial trajectory starts as given (its author put the trajectory where the arm must be)
//! and one without starts from the state. A restart sample holds nothing over a gap (the
//! memory is new) and may come after any gap.
//!
//! **Trajectory updates.** `Replace` takes effect for the next sample. `Splice { at_s, blend_s }`
//! keeps the current reference until `at_s`, then blends into the new trajectory keeping the
//! reference C² ([`crate::trajectory::reference`] holds the blend). With no trajectory, the
//! reference is the first sample's q held at rest (placed again by each from-state restart); after
//! a trajectory ends it holds its last point.
//!
//! ```
//! use torqued_core::control::{ControllerConfig, ControllerGains, ControllerKind};
//! use torqued_core::model::ArmModel;
//! use torqued_core::session::{Command, Session, SessionConfig, StateSample, VelocitySource};
//! let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
//! let cfg = SessionConfig::new(ArmModel::paper_arm(), ControllerConfig::new(gains, 1e-3), VelocitySource::Client);
//! let (mut session, _warnings) = Session::new(cfg).unwrap();
//! let mut cmd = Command::default();
//! let sample = StateSample { seq: 1, t_s: 0.0, q_rad: &[0.0; 4], qd_rad_s: &[0.0; 4], restart: false };
//! session.step(&sample, &mut cmd).unwrap();
//! assert_eq!(cmd.seq, 1);
//! assert!((cmd.deadline_s - 1e-3).abs() < 1e-15);
//! // Time must move forward: this sample is refused and changes nothing.
//! let err = session.step(&StateSample { seq: 2, t_s: 0.0, ..sample }, &mut cmd).unwrap_err();
//! assert_eq!(err.field, "state.t_s");
//! ```

use thiserror::Error;

use crate::control::{ControlOutput, Controller, ControllerConfig, ControllerError};
use crate::differentiator::LevantDifferentiator;
use crate::linalg::JointArray;
use crate::model::{ArmModel, MAX_JOINTS};
use crate::trajectory::reference::{Reference, StartBlend, MAX_PENDING_SPLICES};
use crate::trajectory::{RefSample, Trajectory};

/// Where a session's joint velocities come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VelocitySource {
    /// Every sample must carry q̇.
    Client,
    /// Samples may leave q̇ out; the server estimates it from q with a second-order Levant
    /// differentiator (L = [`SessionConfig::estimator_lipschitz_rad_s3`]). A sample that carries
    /// q̇ is used as it is.
    Estimate,
}

/// How a session's start (its first sample, and each restart) meets the reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// The reference begins at the measured state (q_d = q, q̇_d = q̇, q̈_d = 0) and blends, C²,
    /// into the trajectory over [`SessionConfig::start_blend_s`]; a hold is placed again where
    /// the arm is at each restart. No kick at the start.
    FromState,
    /// The reference as given, from its first sample: the paper's setting (e(0) and ė(0) are
    /// whatever the trajectory and the arm make them).
    AsGiven,
}

impl Start {
    /// The names in config files and on the command line.
    pub const NAMES: [&'static str; 2] = ["from-state", "as-given"];

    pub fn name(self) -> &'static str {
        match self {
            Start::FromState => "from-state",
            Start::AsGiven => "as-given",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "from-state" => Some(Start::FromState),
            "as-given" => Some(Start::AsGiven),
            _ => None,
        }
    }
}

/// The default blend from the measured state into the reference, s: long enough that taking
/// up a start offset of a whole trajectory speed (1.26 rad/s for `paper-benchmark`'s joint 4)
/// asks for accelerations of a few rad/s², short next to a trajectory's period.
pub const DEFAULT_START_BLEND_S: f64 = 0.5;

/// The default bound on a gap held over, control periods: 0.1 s at 1 kHz. Each missed period
/// is one step of the fractional memory inside the sample's call (~0.26 µs a period: a
/// 1000-period gap measured ~260 µs on a tokio worker, issue 15), so 100 bounds a sample's
/// extra cost to about a tenth of that; a longer outage stops an edge agent's arm anyway, and
/// its re-arm is a restart, which holds nothing over.
pub const DEFAULT_MAX_GAP_PERIODS: u32 = 100;

/// Everything a session is created with.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionConfig {
    pub model: ArmModel,
    pub controller: ControllerConfig,
    pub velocity: VelocitySource,
    /// `deadline = t_s + deadline_offset_s`; the control period when `None`.
    pub deadline_offset_s: Option<f64>,
    /// The longest gap, in control periods, that is held over (default
    /// [`DEFAULT_MAX_GAP_PERIODS`]).
    pub max_gap_periods: u32,
    /// The differentiator's bound on |q'''| when velocities are estimated (default 10).
    pub estimator_lipschitz_rad_s3: f64,
    pub trajectory: Option<Trajectory>,
    /// `None`: [`Start::AsGiven`] with an initial trajectory, [`Start::FromState`] without.
    pub start: Option<Start>,
    /// The blend from the measured state into the reference of a `FromState` start (default
    /// [`DEFAULT_START_BLEND_S`]).
    pub start_blend_s: f64,
}

impl SessionConfig {
    pub fn new(model: ArmModel, controller: ControllerConfig, velocity: VelocitySource) -> Self {
        Self {
            model,
            controller,
            velocity,
            deadline_offset_s: None,
            max_gap_periods: DEFAULT_MAX_GAP_PERIODS,
            estimator_lipschitz_rad_s3: 10.0,
            trajectory: None,
            start: None,
            start_blend_s: DEFAULT_START_BLEND_S,
        }
    }

    /// The start the session uses: the one given, else the documented default.
    pub fn start(&self) -> Start {
        self.start.unwrap_or(if self.trajectory.is_some() {
            Start::AsGiven
        } else {
            Start::FromState
        })
    }
}

/// How a trajectory update takes effect.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UpdateMode {
    /// From the next sample on.
    Replace,
    /// At `at_s`, blending position, velocity and acceleration over `blend_s` seconds.
    Splice { at_s: f64, blend_s: f64 },
}

/// One state sample from the client. `qd_rad_s` is empty when the sample carries no velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateSample<'a> {
    pub seq: u64,
    pub t_s: f64,
    pub q_rad: &'a [f64],
    pub qd_rad_s: &'a [f64],
    /// This sample starts the session afresh (see [`Start`]): the controller's memory is
    /// emptied and, with [`Start::FromState`], the reference starts from this sample's state.
    pub restart: bool,
}

/// The answer to one state sample.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Command {
    /// The sample's seq, echoed.
    pub seq: u64,
    pub t_s: f64,
    /// The torque must not be applied after this time (client clock).
    pub deadline_s: f64,
    pub control: ControlOutput,
    /// Control periods held over before this sample (0 when none was missed).
    pub missed_periods: u32,
    /// The reference used, q_d.
    pub reference_q_rad: JointArray,
    /// True for the first sample at or after the trajectory's end.
    pub trajectory_ended: bool,
}

/// Why a sample or an update was refused. Nothing in the session changed.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field}: {reason}")]
pub struct Rejection {
    pub kind: RejectionKind,
    /// A path into the request, such as `state.q_rad[2]`.
    pub field: String,
    pub reason: String,
}

/// The class of a rejection (maps onto gRPC status codes at the transport).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RejectionKind {
    /// Malformed: wrong counts, non-finite numbers (INVALID_ARGUMENT).
    Invalid,
    /// Well formed but not acceptable now: time not advancing, a gap too long
    /// (FAILED_PRECONDITION / OUT_OF_RANGE).
    OutOfOrder,
    /// The controller produced a non-finite torque, so the session stopped: this sample and
    /// every later one are refused (the one rejection that changes the session). Close it.
    Faulted,
}

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Rejection {
    Rejection {
        kind: RejectionKind::Invalid,
        field: field.into(),
        reason: reason.into(),
    }
}

/// Why a session could not be created.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SessionError {
    #[error("controller: {0}")]
    Controller(#[from] ControllerError),
    #[error("{0}")]
    Rejected(Rejection),
}

/// A live controller session.
#[derive(Debug, Clone)]
pub struct Session {
    n: usize,
    period_s: f64,
    deadline_offset_s: f64,
    max_gap_periods: u32,
    velocity: VelocitySource,
    controller: Controller,
    estimators: [LevantDifferentiator; MAX_JOINTS],
    estimator_lipschitz: f64,
    reference: Reference,
    start: Start,
    start_blend_s: f64,
    /// The correction of the last from-state start, while it fades (kept after: it adds nothing).
    start_blend: Option<StartBlend>,
    last_t_s: Option<f64>,
    samples: u64,
    ended_reported: bool,
    /// The seq of the sample whose torque came out non-finite; the session refuses all after it.
    faulted_at: Option<u64>,
}

/// The largest |q| a sample may carry, rad (about 160 turns).
pub const SAMPLE_MAX_RAD: f64 = 1e3;
/// The largest |q̇| a sample may carry, rad/s.
pub const SAMPLE_MAX_RAD_S: f64 = 1e3;

/// `n` finite values within ±`max`.
fn check_values(field: &str, v: &[f64], n: usize, max: f64) -> Result<(), Rejection> {
    if v.len() != n {
        return Err(invalid(
            field,
            format!("expected {n} values (one per joint), got {}", v.len()),
        ));
    }
    if let Some(j) = v.iter().position(|x| !x.is_finite()) {
        return Err(invalid(
            format!("{field}[{j}]"),
            format!("must be finite, got {}", v[j]),
        ));
    }
    if let Some(j) = v.iter().position(|x| x.abs() > max) {
        return Err(invalid(
            format!("{field}[{j}]"),
            format!("must be within ±{max:e}, got {:e}", v[j]),
        ));
    }
    Ok(())
}

impl Session {
    /// Builds a session; returns the controller's stability warnings.
    pub fn new(cfg: SessionConfig) -> Result<(Self, Vec<String>), SessionError> {
        let n = cfg.model.dof();
        let period_s = cfg.controller.period_s;
        let deadline_offset_s = cfg.deadline_offset_s.unwrap_or(period_s);
        if !(deadline_offset_s.is_finite() && deadline_offset_s > 0.0) {
            return Err(SessionError::Rejected(invalid(
                "deadline_offset_s",
                format!("must be > 0, got {deadline_offset_s}"),
            )));
        }
        if !(cfg.estimator_lipschitz_rad_s3.is_finite() && cfg.estimator_lipschitz_rad_s3 > 0.0) {
            return Err(SessionError::Rejected(invalid(
                "estimator_lipschitz_rad_s3",
                format!("must be > 0, got {}", cfg.estimator_lipschitz_rad_s3),
            )));
        }
        if !(cfg.start_blend_s.is_finite() && cfg.start_blend_s > 0.0) {
            return Err(SessionError::Rejected(invalid(
                "start_blend_s",
                format!("must be > 0, got {}", cfg.start_blend_s),
            )));
        }
        let start = cfg.start();
        if let Some(t) = &cfg.trajectory {
            t.check_limits(&cfg.model).map_err(|e| {
                SessionError::Rejected(invalid(format!("trajectory.{}", e.field), e.reason))
            })?;
        }
        let (controller, warnings) = Controller::new(&cfg.model, cfg.controller)?;
        let lipschitz = cfg.estimator_lipschitz_rad_s3;
        Ok((
            Self {
                n,
                period_s,
                deadline_offset_s,
                max_gap_periods: cfg.max_gap_periods,
                velocity: cfg.velocity,
                controller,
                estimators: [LevantDifferentiator::new(lipschitz, period_s, 10, 0.0); MAX_JOINTS],
                estimator_lipschitz: lipschitz,
                reference: match cfg.trajectory {
                    Some(t) => Reference::Follow(t),
                    None => Reference::Hold(None),
                },
                start,
                start_blend_s: cfg.start_blend_s,
                start_blend: None,
                last_t_s: None,
                samples: 0,
                ended_reported: false,
                faulted_at: None,
            },
            warnings.iter().map(ToString::to_string).collect(),
        ))
    }

    pub fn dof(&self) -> usize {
        self.n
    }
    pub fn period_s(&self) -> f64 {
        self.period_s
    }
    /// Samples accepted so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }
    /// Time of the last accepted sample.
    pub fn last_t_s(&self) -> Option<f64> {
        self.last_t_s
    }
    pub fn controller(&self) -> &Controller {
        &self.controller
    }
    pub fn start(&self) -> Start {
        self.start
    }

    /// Replaces or splices the reference. The trajectory must have the session's joint count.
    pub fn update_trajectory(
        &mut self,
        trajectory: Trajectory,
        mode: UpdateMode,
    ) -> Result<(), Rejection> {
        if trajectory.dof() != self.n {
            return Err(invalid(
                "trajectory",
                format!("has {} joints, the session {}", trajectory.dof(), self.n),
            ));
        }
        trajectory
            .check_limits(self.controller.model())
            .map_err(|e| invalid(format!("trajectory.{}", e.field), e.reason))?;
        match mode {
            UpdateMode::Replace => {
                self.reference = Reference::Follow(trajectory);
            }
            UpdateMode::Splice { at_s, blend_s } => {
                if !at_s.is_finite() {
                    return Err(invalid(
                        "trajectory.splice_at_s",
                        format!("must be finite, got {at_s}"),
                    ));
                }
                if !(blend_s.is_finite() && blend_s > 0.0) {
                    return Err(invalid(
                        "trajectory.blend_s",
                        format!("must be > 0, got {blend_s}"),
                    ));
                }
                if let Some(last) = self.last_t_s {
                    if at_s <= last {
                        return Err(Rejection {
                            kind: RejectionKind::OutOfOrder,
                            field: "trajectory.splice_at_s".into(),
                            reason: format!("{at_s} is not after the last sample's time {last}"),
                        });
                    }
                }
                self.reference
                    .splice(trajectory, at_s, blend_s)
                    .map_err(|_| Rejection {
                        kind: RejectionKind::OutOfOrder,
                        field: "trajectory.splice_at_s".into(),
                        reason: format!(
                            "{MAX_PENDING_SPLICES} splices are already waiting for their time; \
                             send this one once the next has taken effect"
                        ),
                    })?;
            }
        }
        self.ended_reported = false;
        Ok(())
    }

    /// Validates a sample and, if it is acceptable, steps the controller. On `Err` nothing in the
    /// session has changed, except for [`RejectionKind::Faulted`]: a torque that came out
    /// non-finite stops the session for good (sending NaN to a drive is never right, and the
    /// controller's memory is then spoilt).
    pub fn step(&mut self, s: &StateSample, out: &mut Command) -> Result<(), Rejection> {
        let n = self.n;
        if let Some(seq) = self.faulted_at {
            return Err(Rejection {
                kind: RejectionKind::Faulted,
                field: "state".into(),
                reason: format!(
                    "the session faulted at sample seq {seq} (non-finite torque); close it and \
                     open a new one"
                ),
            });
        }
        if !s.t_s.is_finite() {
            return Err(invalid(
                "state.t_s",
                format!("must be finite, got {}", s.t_s),
            ));
        }
        check_values("state.q_rad", s.q_rad, n, SAMPLE_MAX_RAD)?;
        let has_qd = !s.qd_rad_s.is_empty();
        if has_qd {
            check_values("state.qd_rad_s", s.qd_rad_s, n, SAMPLE_MAX_RAD_S)?;
        } else if self.velocity == VelocitySource::Client {
            return Err(invalid(
                "state.qd_rad_s",
                "this session takes velocities from the client: every sample must carry one per joint",
            ));
        }
        let mut missed = 0u32;
        // The first sample starts the session; a restart sample starts it again.
        let starting = s.restart || self.last_t_s.is_none();
        if let Some(last) = self.last_t_s {
            let periods = ((s.t_s - last) / self.period_s).round();
            // Both times are finite, so `periods` is a number.
            if periods < 1.0 {
                return Err(Rejection {
                    kind: RejectionKind::OutOfOrder,
                    field: "state.t_s".into(),
                    reason: format!(
                        "{} is not at least half a control period ({} s) after the last sample's {}",
                        s.t_s, self.period_s, last
                    ),
                });
            }
            // A restart holds nothing over (its memory is new), so any gap is fine.
            if !starting && periods - 1.0 > f64::from(self.max_gap_periods) {
                return Err(Rejection {
                    kind: RejectionKind::OutOfOrder,
                    field: "state.t_s".into(),
                    reason: format!(
                        "a gap of {periods} control periods exceeds the {} this session holds over; \
                         close it and open a new one",
                        self.max_gap_periods
                    ),
                });
            }
            if !starting {
                missed = (periods - 1.0) as u32;
            }
        }
        // Accepted: from here on the session changes.
        self.reference.hold_if_unset(s.q_rad);
        if self.last_t_s.is_none() {
            for (d, q) in self.estimators.iter_mut().zip(s.q_rad) {
                *d = LevantDifferentiator::new(self.estimator_lipschitz, self.period_s, 10, *q);
            }
        }
        if starting {
            // t0 of the fractional operators and of the integral is this sample. The velocity
            // estimators keep running: they are warm, and nothing in them winds up.
            self.controller.reset();
            if self.start == Start::FromState {
                self.reference.hold_again(s.q_rad);
            }
        } else {
            self.controller.hold(missed);
        }
        let mut qd = [0.0; MAX_JOINTS];
        if self.velocity == VelocitySource::Client {
            // Every sample carries q̇ (checked above): the estimator is never needed, and it
            // would cost as much as the controller (ten cube roots per joint).
            qd[..n].copy_from_slice(s.qd_rad_s);
        } else {
            for j in 0..n {
                // The estimator runs on every sample so it is warm when a sample lacks q̇; over
                // a gap it sees the new q as if one period had passed (its error then settles).
                let estimate = self.estimators[j].update(s.q_rad[j]);
                qd[j] = if has_qd { s.qd_rad_s[j] } else { estimate };
            }
        }
        let mut r = RefSample::default();
        self.reference.sample(s.t_s, n, &mut r);
        if starting && self.start == Start::FromState {
            self.start_blend = StartBlend::new(s.t_s, self.start_blend_s, s.q_rad, &qd[..n], &r);
        }
        if let Some(b) = &self.start_blend {
            b.add(s.t_s, n, &mut r);
        }
        self.controller
            .step(&r, s.q_rad, &qd[..n], &mut out.control);
        if let Some(j) = out.control.tau_nm[..n].iter().position(|t| !t.is_finite()) {
            self.faulted_at = Some(s.seq);
            return Err(Rejection {
                kind: RejectionKind::Faulted,
                field: "state".into(),
                reason: format!(
                    "the controller produced a non-finite torque for joint {j}; the session is \
                     faulted: close it and open a new one"
                ),
            });
        }
        out.seq = s.seq;
        out.t_s = s.t_s;
        out.deadline_s = s.t_s + self.deadline_offset_s;
        out.missed_periods = missed;
        out.reference_q_rad = r.q;
        out.trajectory_ended = false;
        let blend_end_s = self.start_blend.as_ref().map(StartBlend::end_s);
        if let Some(end) = self
            .reference
            .end_s()
            .map(|e| blend_end_s.map_or(e, |b| e.max(b)))
        {
            if s.t_s >= end && !self.ended_reported {
                out.trajectory_ended = true;
                self.ended_reported = true;
            }
        }
        self.last_t_s = Some(s.t_s);
        self.samples += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{ControllerGains, ControllerKind};
    use crate::trajectory::Case;

    fn session(velocity: VelocitySource, trajectory: Option<Trajectory>) -> Session {
        let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
        let mut cfg = SessionConfig::new(
            ArmModel::paper_arm(),
            ControllerConfig::new(gains, 1e-3),
            velocity,
        );
        cfg.trajectory = trajectory;
        Session::new(cfg).unwrap().0
    }

    fn sample(seq: u64, t_s: f64, q: &[f64]) -> StateSample<'_> {
        StateSample {
            seq,
            t_s,
            q_rad: q,
            qd_rad_s: &[0.0; 4],
            restart: false,
        }
    }

    #[test]
    fn a_non_finite_torque_faults_the_session_for_good() {
        use crate::trajectory::{Waypoint, Waypoints};
        // Waypoints 1e-300 s apart: finite inputs whose quintic overflows.
        let wp = |t: f64, q: f64| Waypoint {
            t_s: t,
            q_rad: vec![q; 4],
            qd_rad_s: None,
            qdd_rad_s2: None,
        };
        let steep = Waypoints::new(&[wp(0.0, 0.0), wp(1e-300, 0.5)]).unwrap();
        let mut s = session(VelocitySource::Client, Some(Trajectory::Waypoints(steep)));
        let mut cmd = Command::default();
        let r = s.step(&sample(7, 5e-301, &[0.0; 4]), &mut cmd);
        let e = r.map(|()| cmd.control.tau_nm).unwrap_err();
        assert_eq!(e.kind, RejectionKind::Faulted, "{e}");
        // Every later sample is refused, naming the one that faulted.
        let e = s.step(&sample(8, 0.001, &[0.0; 4]), &mut cmd).unwrap_err();
        assert_eq!(e.kind, RejectionKind::Faulted);
        assert!(e.reason.contains("seq 7"), "{e}");
    }

    #[test]
    fn absurd_but_finite_samples_and_references_are_refused() {
        let mut s = session(VelocitySource::Client, None);
        let mut cmd = Command::default();
        let e = s
            .step(
                &StateSample {
                    seq: 0,
                    t_s: 0.0,
                    q_rad: &[0.0; 4],
                    qd_rad_s: &[0.0, 1e300, 0.0, 0.0],
                    restart: false,
                },
                &mut cmd,
            )
            .unwrap_err();
        assert_eq!(e.field, "state.qd_rad_s[1]");
        let fast = Trajectory::Sinusoid(
            crate::trajectory::Sinusoid::new(vec![
                crate::trajectory::SineJoint {
                    amplitude_rad: 0.1,
                    frequency_hz: 1e6,
                    phase_rad: 0.0,
                    offset_rad: 0.0,
                };
                4
            ])
            .unwrap(),
        );
        let e = s.update_trajectory(fast, UpdateMode::Replace).unwrap_err();
        assert_eq!(e.field, "trajectory.sinusoid.joint[0]", "{e}");
        s.step(&sample(1, 0.0, &[0.0; 4]), &mut cmd).unwrap();
    }

    #[test]
    fn rejected_samples_change_nothing() {
        let mut a = session(
            VelocitySource::Client,
            Case::preset("paper-benchmark").map(|c| c.trajectory),
        );
        let mut cmd = Command::default();
        let q = [0.01, 0.0, 0.0, 0.0];
        a.step(&sample(1, 0.0, &q), &mut cmd).unwrap();
        let before = format!("{:?}", a);
        let bad: [(StateSample, &str); 6] = [
            (sample(2, 0.0, &q), "state.t_s"),
            (sample(2, f64::NAN, &q), "state.t_s"),
            (sample(2, 0.001, &[0.0; 3]), "state.q_rad"),
            (
                sample(2, 0.001, &[0.0, f64::INFINITY, 0.0, 0.0]),
                "state.q_rad[1]",
            ),
            (
                StateSample {
                    qd_rad_s: &[],
                    ..sample(2, 0.001, &q)
                },
                "state.qd_rad_s",
            ),
            (sample(2, 5.0, &q), "state.t_s"),
        ];
        for (s, field) in bad {
            let e = a.step(&s, &mut cmd).unwrap_err();
            assert_eq!(e.field, field, "{e}");
            assert_eq!(
                format!("{:?}", a),
                before,
                "a rejected sample changed the session"
            );
        }
        a.step(&sample(2, 0.001, &q), &mut cmd).unwrap();
        assert_eq!(a.samples(), 2);
    }

    #[test]
    fn a_gap_beyond_the_bound_is_refused_so_no_sample_costs_more_than_it() {
        // Before, the default held 1000 periods over in one call (~260 µs on a server worker).
        let traj = Case::preset("paper-benchmark").map(|c| c.trajectory);
        let mut s = session(VelocitySource::Client, traj);
        let mut cmd = Command::default();
        let q = [0.01, 0.0, 0.0, 0.0];
        s.step(&sample(0, 0.0, &q), &mut cmd).unwrap();
        let bound = u64::from(DEFAULT_MAX_GAP_PERIODS);
        // One period more than the bound missed: refused, and nothing changed.
        let t = (bound + 2) as f64 * 1e-3;
        let e = s.step(&sample(1, t, &q), &mut cmd).unwrap_err();
        assert!(e.reason.contains("exceeds"), "{e:?}");
        assert_eq!(s.samples(), 1);
        // Exactly the bound: held over.
        let t = (bound + 1) as f64 * 1e-3;
        s.step(&sample(1, t, &q), &mut cmd).unwrap();
        assert_eq!(u64::from(cmd.missed_periods), bound);
    }

    #[test]
    fn a_gap_is_held_over_and_reported() {
        let traj = Case::preset("paper-benchmark").map(|c| c.trajectory);
        let (mut a, mut b) = (
            session(VelocitySource::Client, traj.clone()),
            session(VelocitySource::Client, traj),
        );
        let mut cmd = Command::default();
        let q = [0.01, 0.0, 0.0, 0.0];
        for k in 0..10 {
            a.step(&sample(k, k as f64 * 1e-3, &q), &mut cmd).unwrap();
            b.step(&sample(k, k as f64 * 1e-3, &q), &mut cmd).unwrap();
        }
        // a misses samples 10..13; 0.4 ms of jitter is absorbed.
        a.step(&sample(14, 0.0144, &q), &mut cmd).unwrap();
        assert_eq!(cmd.missed_periods, 4);
        let mut hold = b.controller.clone();
        hold.hold(4);
        let mut r = RefSample::default();
        b.reference.sample(0.0144, b.n, &mut r);
        let mut direct = ControlOutput::default();
        hold.step(&r, &q, &[0.0; 4], &mut direct);
        assert_eq!(cmd.control, direct);
    }

    #[test]
    fn estimated_velocities_when_samples_carry_none() {
        let mut s = session(VelocitySource::Estimate, None);
        let mut cmd = Command::default();
        for k in 0..3000 {
            let t = k as f64 * 1e-3;
            let q = [0.3 * t.sin(), 0.0, 0.0, 0.0];
            s.step(
                &StateSample {
                    seq: k,
                    t_s: t,
                    q_rad: &q,
                    qd_rad_s: &[],
                    restart: false,
                },
                &mut cmd,
            )
            .unwrap();
        }
        // Holding the first q (all zeros) at rest: e = −q, and the estimate feeds ė.
        let (_, v, _) = s.estimators[0].state();
        assert!((v - 0.3 * 2.999f64.cos()).abs() < 0.01, "{v}");
    }

    #[test]
    fn splice_keeps_position_and_velocity_continuous() {
        let traj = Case::preset("paper-benchmark").unwrap().trajectory;
        let mut s = session(VelocitySource::Client, Some(traj));
        let mut cmd = Command::default();
        let mut trace = Vec::new();
        let new = Trajectory::min_jerk(&[0.2; 4], &[-0.2; 4], 0.0, 3.0).unwrap();
        for k in 0..1500 {
            let t = k as f64 * 1e-3;
            if k == 100 {
                s.update_trajectory(
                    new.clone(),
                    UpdateMode::Splice {
                        at_s: 0.5,
                        blend_s: 0.3,
                    },
                )
                .unwrap();
            }
            s.step(&sample(k, t, &[0.0; 4]), &mut cmd).unwrap();
            trace.push(cmd.reference_q_rad);
        }
        // No jumps anywhere: consecutive reference samples differ by at most max|q̇_d|·h.
        for w in trace.windows(2) {
            for j in 0..4 {
                assert!((w[1][j] - w[0][j]).abs() < 5e-3, "jump at a splice");
            }
        }
        // After the blend the new trajectory is followed exactly.
        let mut r = RefSample::default();
        new.sample(1.2, &mut r);
        assert!((trace[1200][0] - r.q[0]).abs() < 1e-12);
        // A splice in the past is refused.
        let e = s
            .update_trajectory(
                new,
                UpdateMode::Splice {
                    at_s: 0.1,
                    blend_s: 0.3,
                },
            )
            .unwrap_err();
        assert_eq!(e.kind, RejectionKind::OutOfOrder);
    }

    #[test]
    fn splice_from_a_hold_starts_at_the_held_point() {
        let mut s = session(VelocitySource::Client, None);
        let mut cmd = Command::default();
        let q0 = [0.1, -0.2, 0.3, 0.0];
        s.step(&sample(0, 0.0, &q0), &mut cmd).unwrap();
        let to = Trajectory::min_jerk(&[0.5; 4], &[0.5; 4], 0.0, 1.0).unwrap();
        let blend_s = 0.5;
        s.update_trajectory(
            to,
            UpdateMode::Splice {
                at_s: 0.01,
                blend_s,
            },
        )
        .unwrap();
        // A quintic blend over T moving Δ peaks at 1.875·Δ/T: per 1 ms step, for the largest
        // offset here (0.7 rad), 2.6e-3 rad. A jump would be the whole offset.
        let max_step = 1.875 * 0.7 / blend_s * 1e-3 * 1.01;
        let mut prev = cmd.reference_q_rad;
        for k in 1..700 {
            s.step(&sample(k, k as f64 * 1e-3, &q0), &mut cmd).unwrap();
            for j in 0..4 {
                // Continuous from the held q0 to the new target: no step anywhere.
                assert!(
                    (cmd.reference_q_rad[j] - prev[j]).abs() <= max_step,
                    "jump at sample {k}"
                );
            }
            prev = cmd.reference_q_rad;
        }
        assert!(
            (prev[0] - 0.5).abs() < 1e-12,
            "after the blend the new trajectory is followed"
        );
    }

    /// FNV-1a over the torques' bits: a fingerprint of a whole run.
    fn fingerprint(taus: &[[u64; 4]]) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for word in taus.iter().flatten() {
            for byte in word.to_le_bytes() {
                h = (h ^ u64::from(byte)).wrapping_mul(0x0000_0100_0000_01b3);
            }
        }
        h
    }

    /// A run through everything a session does to a sample: a trajectory followed from a first
    /// sample with e ≠ 0 and ė ≠ 0 (or, without one, a hold placed by a first sample at rest),
    /// a gap held over, a splice; its torques' fingerprint.
    fn golden_run(mut s: Session, velocity: VelocitySource) -> u64 {
        let mut cmd = Command::default();
        let mut taus = Vec::new();
        let splice = Trajectory::min_jerk(&[0.1; 4], &[-0.2; 4], 1.0, 1.5).unwrap();
        for k in 0..2000u64 {
            if (700..703).contains(&k) {
                continue; // three samples missed
            }
            let t = k as f64 * 1e-3;
            if k == 1000 {
                s.update_trajectory(
                    splice.clone(),
                    UpdateMode::Splice {
                        at_s: 1.2,
                        blend_s: 0.3,
                    },
                )
                .unwrap();
            }
            let q = [
                -0.087 + 0.3 * t.sin(),
                -0.05 * t,
                0.02 * (3.0 * t).cos(),
                0.1 * (2.0 * t).sin(),
            ];
            let qd = [
                0.3 * t.cos(),
                -0.05,
                -0.06 * (3.0 * t).sin(),
                0.2 * (2.0 * t).cos(),
            ];
            let qd: &[f64] = match velocity {
                VelocitySource::Client => &qd,
                VelocitySource::Estimate => &[],
            };
            s.step(
                &StateSample {
                    seq: k,
                    t_s: t,
                    q_rad: &q,
                    qd_rad_s: qd,
                    restart: false,
                },
                &mut cmd,
            )
            .unwrap();
            taus.push(
                cmd.control.tau_nm[..4]
                    .try_into()
                    .map(|t: [f64; 4]| t.map(f64::to_bits))
                    .unwrap(),
            );
        }
        fingerprint(&taus)
    }

    /// The fingerprints of [`golden_run`] as the code before `Start` existed gave them (commit
    /// 2b74ea4, where every session started as given).
    const GOLDEN_FOLLOW: u64 = 0xcd3b_71aa_ef11_85c7;
    const GOLDEN_HOLD: u64 = 0xded0_f111_8c5a_82eb;

    fn with_start(
        velocity: VelocitySource,
        trajectory: Option<Trajectory>,
        start: Option<Start>,
    ) -> Session {
        let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
        let mut cfg = SessionConfig::new(
            ArmModel::paper_arm(),
            ControllerConfig::new(gains, 1e-3),
            velocity,
        );
        cfg.trajectory = trajectory;
        cfg.start = start;
        Session::new(cfg).unwrap().0
    }

    #[test]
    fn as_given_keeps_the_torques_of_before_bit_for_bit() {
        let traj = || Case::preset("paper-benchmark").map(|c| c.trajectory);
        let (client, estimate) = (VelocitySource::Client, VelocitySource::Estimate);
        // Explicitly, and by default when the session has an initial trajectory.
        for start in [Some(Start::AsGiven), None] {
            let s = with_start(client, traj(), start);
            assert_eq!(s.start(), Start::AsGiven);
            assert_eq!(golden_run(s, client), GOLDEN_FOLLOW, "{start:?}");
        }
        // A hold placed by a first sample at rest: as given, and from the state (the default
        // without a trajectory), which then has nothing to blend.
        for start in [Some(Start::AsGiven), None] {
            let s = with_start(estimate, None, start);
            assert_eq!(golden_run(s, estimate), GOLDEN_HOLD, "{start:?}");
        }
    }

    /// The torque that holds state (q, q̇) at zero acceleration: C(q, q̇)q̇ + G(q).
    fn holding_torque(q: &[f64], qd: &[f64]) -> [f64; 4] {
        let arm = ArmModel::paper_arm();
        let mut ws = crate::dynamics::Workspace::new(&arm);
        let mut nle = [0.0; 4];
        crate::dynamics::nonlinear_effects(&arm, &mut ws, q, qd, &mut nle);
        nle
    }

    #[test]
    fn a_from_state_start_holds_the_measured_state_and_blends_into_the_trajectory() {
        // offset-start's pose (−5°), moving, against paper-benchmark, whose q_d(0) = 0 and
        // q̇_d(0) = 2π·0.25·A: e(0) ≠ 0 and ė(0) ≠ 0 on every joint.
        let traj = Case::preset("paper-benchmark").unwrap().trajectory;
        let q0 = [-0.087; 4];
        let qd0 = [0.3, -0.2, 0.1, 0.4];
        let first = |start| {
            let mut s = with_start(VelocitySource::Client, Some(traj.clone()), Some(start));
            let mut cmd = Command::default();
            let sample = StateSample {
                qd_rad_s: &qd0,
                ..sample(0, 0.0, &q0)
            };
            s.step(&sample, &mut cmd).unwrap();
            (s, cmd)
        };
        let hold = holding_torque(&q0, &qd0);
        let (mut s, cmd) = first(Start::FromState);
        for j in 0..4 {
            // Up to rounding: q_d = q_d,given + (q − q_d,given) is q within an ulp or so.
            assert!(
                (cmd.control.tau_nm[j] - hold[j]).abs() < 1e-6,
                "joint {j}: first torque {} N·m, holding the state takes {} N·m",
                cmd.control.tau_nm[j],
                hold[j]
            );
            assert!(cmd.control.e_rad[j].abs() < 1e-15 && cmd.control.s[j].abs() < 1e-9);
        }
        // As given, the same first sample kicks (what every session did before).
        let (_, kicked) = first(Start::AsGiven);
        let kick = (0..4)
            .map(|j| (kicked.control.tau_nm[j] - hold[j]).abs())
            .fold(0.0, f64::max);
        assert!(
            kick > 50.0,
            "as given: {kick} N·m beyond the holding torque"
        );

        // The reference starts at the state and is the trajectory once the blend is over; in
        // between its steps follow its own velocity (no jump in q_d), starting at q̇(0).
        let h = 1e-3;
        let mut trace = vec![cmd.reference_q_rad];
        let mut cmd = Command::default();
        for k in 1..800u64 {
            s.step(&sample(k, k as f64 * h, &q0), &mut cmd).unwrap();
            trace.push(cmd.reference_q_rad);
        }
        for j in 0..4 {
            assert!((trace[0][j] - q0[j]).abs() < 1e-15);
            let v0 = (trace[1][j] - trace[0][j]) / h;
            assert!((v0 - qd0[j]).abs() < 0.02, "joint {j}: q̇_d(0) ≈ {v0}");
        }
        let mut r = RefSample::default();
        for (k, q_d) in trace.iter().enumerate().skip(500) {
            traj.sample(k as f64 * h, &mut r);
            assert!(
                (q_d[0] - r.q[0]).abs() < 1e-12,
                "after the blend: the trajectory"
            );
        }
        for w in trace.windows(3) {
            for j in 0..4 {
                // Second differences bounded by max|q̈_d|·h²: no kink anywhere.
                let dd = w[2][j] - 2.0 * w[1][j] + w[0][j];
                assert!(dd.abs() < 20.0 * h * h, "a kink in q_d[{j}]: {dd}");
            }
        }
    }

    #[test]
    fn a_restart_empties_the_memory_and_holds_where_the_arm_is_now() {
        // Held at 0, the arm moved 0.1 rad by hand and kept there for 30 s while the session
        // kept stepping: the fractional memory and the integral wind up.
        for start in [Start::FromState, Start::AsGiven] {
            let mut s = with_start(VelocitySource::Client, None, Some(start));
            let mut cmd = Command::default();
            s.step(&sample(0, 0.0, &[0.0; 4]), &mut cmd).unwrap();
            let moved = [0.0, 0.1, 0.0, 0.0];
            for k in 1..30_000u64 {
                s.step(&sample(k, k as f64 * 1e-3, &moved), &mut cmd)
                    .unwrap();
            }
            let wound_up = cmd.control.tau_nm[1];
            let restart = StateSample {
                restart: true,
                // After a gap longer than any held over: a restart holds nothing over.
                ..sample(40_000, 45.0, &moved)
            };
            s.step(&restart, &mut cmd).unwrap();
            assert_eq!(cmd.missed_periods, 0);
            assert_eq!(
                s.controller().steps(),
                1,
                "{start:?}: the memory starts again"
            );
            match start {
                Start::FromState => {
                    // The new pose is held: the torque is what holds it against gravity.
                    let g = holding_torque(&moved, &[0.0; 4]);
                    for j in 0..4 {
                        assert!((cmd.control.tau_nm[j] - g[j]).abs() < 1e-9, "joint {j}");
                    }
                    assert_eq!(cmd.reference_q_rad[1], 0.1);
                    assert!(
                        (wound_up - g[1]).abs() > 100.0,
                        "it had wound up: {wound_up}"
                    );
                }
                Start::AsGiven => {
                    // The old pose is still sought, by a controller as new as a fresh one.
                    let mut fresh = with_start(VelocitySource::Client, None, Some(start));
                    let mut first = Command::default();
                    fresh.step(&sample(0, 0.0, &[0.0; 4]), &mut first).unwrap();
                    fresh.step(&sample(1, 0.001, &moved), &mut first).unwrap();
                    let mut direct =
                        Controller::new(&ArmModel::paper_arm(), s.controller().config().clone())
                            .unwrap()
                            .0;
                    let mut out = ControlOutput::default();
                    direct.step(&RefSample::default(), &moved, &[0.0; 4], &mut out);
                    assert_eq!(cmd.control, out);
                    assert_eq!(cmd.reference_q_rad[1], 0.0);
                }
            }
        }
    }

    #[test]
    fn a_start_blend_must_be_positive() {
        let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
        let mut cfg = SessionConfig::new(
            ArmModel::paper_arm(),
            ControllerConfig::new(gains, 1e-3),
            VelocitySource::Client,
        );
        cfg.start_blend_s = 0.0;
        match Session::new(cfg) {
            Err(SessionError::Rejected(r)) => assert_eq!(r.field, "start_blend_s"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn the_same_samples_give_bit_identical_torques() {
        let run = || {
            let mut s = session(
                VelocitySource::Estimate,
                Case::preset("paper-benchmark").map(|c| c.trajectory),
            );
            let mut cmd = Command::default();
            let mut taus = Vec::new();
            for k in 0..500 {
                let t = k as f64 * 1e-3;
                let q = [0.1 * t, -0.05 * t, 0.0, 0.02];
                s.step(
                    &StateSample {
                        seq: k,
                        t_s: t,
                        q_rad: &q,
                        qd_rad_s: &[],
                        restart: false,
                    },
                    &mut cmd,
                )
                .unwrap();
                taus.push(cmd.control.tau_nm.map(f64::to_bits));
            }
            taus
        };
        assert_eq!(run(), run());
    }
}
