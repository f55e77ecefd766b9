//! Reference trajectories: q_d, q̇_d, q̈_d at any time t.
//!
//! Three kinds: per-joint [`Sinusoid`]s, timed [`Waypoints`] joined by quintic polynomials (C²
//! through every waypoint), and a minimum-jerk move ([`Trajectory::min_jerk`]). Before its first
//! point a trajectory holds its first point; after its end it holds the last point at rest.
//! Constructors validate, so a `Trajectory` that exists is well formed; [`Trajectory::check_limits`]
//! checks it against a model's joint limits. Sampling never allocates.
//!
//! ```
//! use torqued_core::trajectory::{Case, RefSample};
//! let case = Case::preset("paper-benchmark").unwrap();
//! let mut r = RefSample::default();
//! case.trajectory.sample(1.0, &mut r);
//! assert!((r.q[0] - 0.5).abs() < 1e-12); // 0.5·sin(2π·0.25·1)
//! ```

pub mod reference;

use std::f64::consts::TAU;

use thiserror::Error;

use crate::linalg::JointArray;
use crate::model::{ArmModel, MAX_JOINTS};

/// One reference sample.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RefSample {
    pub q: JointArray,
    pub qd: JointArray,
    pub qdd: JointArray,
}

/// A trajectory was refused. `field` is a path such as `waypoint[3].q_rad[1]`.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field}: {reason}")]
pub struct TrajectoryError {
    pub field: String,
    pub reason: String,
}

/// The largest |q_d| any reference may reach, rad (about 160 turns).
pub const REFERENCE_MAX_RAD: f64 = 1e3;
/// The largest peak |q̇_d| of a sinusoid, rad/s.
pub const REFERENCE_MAX_RAD_S: f64 = 1e4;
/// The largest peak |q̈_d| of a sinusoid, rad/s².
pub const REFERENCE_MAX_RAD_S2: f64 = 1e6;

fn err(field: impl Into<String>, reason: impl Into<String>) -> TrajectoryError {
    TrajectoryError {
        field: field.into(),
        reason: reason.into(),
    }
}

fn finite(field: impl Fn() -> String, v: f64) -> Result<(), TrajectoryError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(err(field(), format!("must be finite, got {v}")))
    }
}

fn check_dof(field: &str, n: usize) -> Result<(), TrajectoryError> {
    if n == 0 || n > MAX_JOINTS {
        return Err(err(field, format!("1 to {MAX_JOINTS} joints, got {n}")));
    }
    Ok(())
}

/// q(t) = offset + amplitude·sin(2π·frequency·t + phase) for one joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SineJoint {
    pub amplitude_rad: f64,
    pub frequency_hz: f64,
    pub phase_rad: f64,
    pub offset_rad: f64,
}

/// Per-joint sinusoids; never ends.
#[derive(Debug, Clone, PartialEq)]
pub struct Sinusoid {
    joints: Vec<SineJoint>,
}

/// A timed waypoint. Missing velocities and accelerations are filled in (see [`Waypoints`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Waypoint {
    pub t_s: f64,
    pub q_rad: Vec<f64>,
    pub qd_rad_s: Option<Vec<f64>>,
    pub qdd_rad_s2: Option<Vec<f64>>,
}

/// Quintic coefficients of one joint over one segment: q(τ) = Σ c_k τ^k, τ = t − t_start.
pub(crate) type Quintic = [f64; 6];

/// Waypoints joined by quintics that match position, velocity and acceleration at both ends, so
/// the path is C² through every waypoint.
///
/// Where a waypoint gives no velocity, an interior one gets the mean of the two neighbouring
/// secant slopes, or 0 where they differ in sign (no overshoot at a turning point); the first and
/// last get 0. A missing acceleration is 0.
#[derive(Debug, Clone, PartialEq)]
pub struct Waypoints {
    n: usize,
    times_s: Vec<f64>,
    /// `segments[k][j]`: joint j between waypoints k and k+1.
    segments: Vec<[Quintic; MAX_JOINTS]>,
    /// Positions at the waypoints (for limit checks and holding).
    points: Vec<JointArray>,
}

/// A reference trajectory.
#[derive(Debug, Clone, PartialEq)]
pub enum Trajectory {
    Sinusoid(Sinusoid),
    Waypoints(Waypoints),
}

/// The quintic over [0, t] from (p0, v0, a0) to (p1, v1, a1).
pub(crate) fn quintic(t: f64, p0: f64, v0: f64, a0: f64, p1: f64, v1: f64, a1: f64) -> Quintic {
    let (t2, t3) = (t * t, t * t * t);
    let dp = p1 - p0;
    [
        p0,
        v0,
        a0 / 2.0,
        (20.0 * dp - (8.0 * v1 + 12.0 * v0) * t - (3.0 * a0 - a1) * t2) / (2.0 * t3),
        (-30.0 * dp + (14.0 * v1 + 16.0 * v0) * t + (3.0 * a0 - 2.0 * a1) * t2) / (2.0 * t3 * t),
        (12.0 * dp - 6.0 * (v1 + v0) * t - (a0 - a1) * t2) / (2.0 * t3 * t2),
    ]
}

/// (q, q̇, q̈) of a quintic at τ.
pub(crate) fn eval_quintic(c: &Quintic, tau: f64) -> (f64, f64, f64) {
    let q = c[0] + tau * (c[1] + tau * (c[2] + tau * (c[3] + tau * (c[4] + tau * c[5]))));
    let qd = c[1] + tau * (2.0 * c[2] + tau * (3.0 * c[3] + tau * (4.0 * c[4] + tau * 5.0 * c[5])));
    let qdd = 2.0 * c[2] + tau * (6.0 * c[3] + tau * (12.0 * c[4] + tau * 20.0 * c[5]));
    (q, qd, qdd)
}

impl Sinusoid {
    pub fn new(joints: Vec<SineJoint>) -> Result<Self, TrajectoryError> {
        check_dof("sinusoid.joint", joints.len())?;
        for (j, s) in joints.iter().enumerate() {
            finite(
                || format!("sinusoid.joint[{j}].amplitude_rad"),
                s.amplitude_rad,
            )?;
            finite(
                || format!("sinusoid.joint[{j}].frequency_hz"),
                s.frequency_hz,
            )?;
            finite(|| format!("sinusoid.joint[{j}].phase_rad"), s.phase_rad)?;
            finite(|| format!("sinusoid.joint[{j}].offset_rad"), s.offset_rad)?;
            if s.frequency_hz < 0.0 {
                return Err(err(
                    format!("sinusoid.joint[{j}].frequency_hz"),
                    format!("must be ≥ 0, got {}", s.frequency_hz),
                ));
            }
        }
        Ok(Self { joints })
    }

    pub fn joints(&self) -> &[SineJoint] {
        &self.joints
    }
}

impl Waypoints {
    pub fn new(points: &[Waypoint]) -> Result<Self, TrajectoryError> {
        if points.is_empty() {
            return Err(err("waypoint", "at least one waypoint is needed"));
        }
        let n = points[0].q_rad.len();
        check_dof("waypoint[0].q_rad", n)?;
        for (k, p) in points.iter().enumerate() {
            finite(|| format!("waypoint[{k}].t_s"), p.t_s)?;
            if k > 0 && p.t_s <= points[k - 1].t_s {
                return Err(err(
                    format!("waypoint[{k}].t_s"),
                    format!(
                        "times must be strictly increasing: {} after {}",
                        p.t_s,
                        points[k - 1].t_s
                    ),
                ));
            }
            let fields = [
                ("q_rad", Some(&p.q_rad)),
                ("qd_rad_s", p.qd_rad_s.as_ref()),
                ("qdd_rad_s2", p.qdd_rad_s2.as_ref()),
            ];
            for (name, values) in fields {
                let Some(values) = values else { continue };
                if values.len() != n {
                    return Err(err(
                        format!("waypoint[{k}].{name}"),
                        format!("expected {n} joints, got {}", values.len()),
                    ));
                }
                for (j, v) in values.iter().enumerate() {
                    finite(|| format!("waypoint[{k}].{name}[{j}]"), *v)?;
                }
            }
        }
        let m = points.len();
        let mut pos = vec![[0.0; MAX_JOINTS]; m];
        let mut vel = vec![[0.0; MAX_JOINTS]; m];
        let mut acc = vec![[0.0; MAX_JOINTS]; m];
        for k in 0..m {
            for j in 0..n {
                pos[k][j] = points[k].q_rad[j];
            }
        }
        for k in 0..m {
            for j in 0..n {
                vel[k][j] = match &points[k].qd_rad_s {
                    Some(v) => v[j],
                    None if k == 0 || k + 1 == m => 0.0,
                    None => {
                        let s0 = (pos[k][j] - pos[k - 1][j]) / (points[k].t_s - points[k - 1].t_s);
                        let s1 = (pos[k + 1][j] - pos[k][j]) / (points[k + 1].t_s - points[k].t_s);
                        if s0 * s1 > 0.0 {
                            0.5 * (s0 + s1)
                        } else {
                            0.0
                        }
                    }
                };
                acc[k][j] = points[k].qdd_rad_s2.as_ref().map_or(0.0, |a| a[j]);
            }
        }
        let segments = (0..m.saturating_sub(1))
            .map(|k| {
                let t = points[k + 1].t_s - points[k].t_s;
                let mut seg = [[0.0; 6]; MAX_JOINTS];
                for (j, c) in seg.iter_mut().enumerate().take(n) {
                    *c = quintic(
                        t,
                        pos[k][j],
                        vel[k][j],
                        acc[k][j],
                        pos[k + 1][j],
                        vel[k + 1][j],
                        acc[k + 1][j],
                    );
                }
                seg
            })
            .collect();
        Ok(Self {
            n,
            times_s: points.iter().map(|p| p.t_s).collect(),
            segments,
            points: pos,
        })
    }

    fn sample(&self, t: f64, out: &mut RefSample) {
        let last = self.times_s.len() - 1;
        let hold = |k: usize, out: &mut RefSample| {
            out.q[..self.n].copy_from_slice(&self.points[k][..self.n]);
            out.qd = [0.0; MAX_JOINTS];
            out.qdd = [0.0; MAX_JOINTS];
        };
        if self.segments.is_empty() || t >= self.times_s[last] {
            return hold(last, out);
        }
        if t <= self.times_s[0] {
            return hold(0, out);
        }
        // Segment k with times[k] ≤ t < times[k+1].
        let k = self.times_s.partition_point(|&ts| ts <= t) - 1;
        let tau = t - self.times_s[k];
        for j in 0..self.n {
            let (q, qd, qdd) = eval_quintic(&self.segments[k][j], tau);
            out.q[j] = q;
            out.qd[j] = qd;
            out.qdd[j] = qdd;
        }
    }
}

impl Trajectory {
    /// A minimum-jerk move from `from` to `to`, starting at `start_s` and taking `duration_s`
    /// (q = from + (to − from)(10τ³ − 15τ⁴ + 6τ⁵)); at rest at both ends.
    pub fn min_jerk(
        from: &[f64],
        to: &[f64],
        start_s: f64,
        duration_s: f64,
    ) -> Result<Self, TrajectoryError> {
        finite(|| "min_jerk.duration_s".into(), duration_s)?;
        if duration_s <= 0.0 {
            return Err(err(
                "min_jerk.duration_s",
                format!("must be > 0, got {duration_s}"),
            ));
        }
        if from.len() != to.len() {
            return Err(err(
                "min_jerk.to_rad",
                format!(
                    "expected {} joints like from_rad, got {}",
                    from.len(),
                    to.len()
                ),
            ));
        }
        let points = [
            Waypoint {
                t_s: start_s,
                q_rad: from.to_vec(),
                qd_rad_s: None,
                qdd_rad_s2: None,
            },
            Waypoint {
                t_s: start_s + duration_s,
                q_rad: to.to_vec(),
                qd_rad_s: None,
                qdd_rad_s2: None,
            },
        ];
        Waypoints::new(&points)
            .map(Trajectory::Waypoints)
            .map_err(|e| TrajectoryError {
                field: e
                    .field
                    .replace("waypoint[0].q_rad", "min_jerk.from_rad")
                    .replace("waypoint[1].q_rad", "min_jerk.to_rad")
                    .replace("waypoint[0].t_s", "min_jerk.start_s")
                    .replace("waypoint[1].t_s", "min_jerk.duration_s"),
                reason: e.reason,
            })
    }

    pub fn dof(&self) -> usize {
        match self {
            Trajectory::Sinusoid(s) => s.joints.len(),
            Trajectory::Waypoints(w) => w.n,
        }
    }

    /// The time after which the reference holds still, if any.
    pub fn end_s(&self) -> Option<f64> {
        match self {
            Trajectory::Sinusoid(_) => None,
            Trajectory::Waypoints(w) => w.times_s.last().copied(),
        }
    }

    /// q_d, q̇_d, q̈_d at time `t_s` (entries past `dof()` are left as they were).
    pub fn sample(&self, t_s: f64, out: &mut RefSample) {
        match self {
            Trajectory::Sinusoid(s) => {
                for (j, p) in s.joints.iter().enumerate() {
                    let w = TAU * p.frequency_hz;
                    let (sin, cos) = (w * t_s + p.phase_rad).sin_cos();
                    out.q[j] = p.offset_rad + p.amplitude_rad * sin;
                    out.qd[j] = p.amplitude_rad * w * cos;
                    out.qdd[j] = -p.amplitude_rad * w * w * sin;
                }
            }
            Trajectory::Waypoints(w) => w.sample(t_s, out),
        }
    }

    /// Checks the joint count against the model and the positions (and, for sinusoids, the peak
    /// velocities) against the model's limits. Waypoint paths are checked at the waypoints.
    /// Whatever the model says, positions beyond ±[`REFERENCE_MAX_RAD`] and sinusoids faster than
    /// [`REFERENCE_MAX_RAD_S`] or [`REFERENCE_MAX_RAD_S2`] are refused: finite but absurd
    /// references would drive the controller to non-finite torques.
    pub fn check_limits(&self, model: &ArmModel) -> Result<(), TrajectoryError> {
        if self.dof() != model.dof() {
            return Err(err(
                "trajectory",
                format!(
                    "has {} joints, the model {} has {}",
                    self.dof(),
                    model.name(),
                    model.dof()
                ),
            ));
        }
        let within = |field: String, j: usize, lo: f64, hi: f64| -> Result<(), TrajectoryError> {
            if lo < -REFERENCE_MAX_RAD || hi > REFERENCE_MAX_RAD {
                return Err(err(
                    field,
                    format!("reaches [{lo:e}, {hi:e}] rad, beyond ±{REFERENCE_MAX_RAD:e} rad"),
                ));
            }
            if let Some((min, max)) = model.joints()[j].limits.position_rad {
                if lo < min || hi > max {
                    return Err(err(
                        field,
                        format!("reaches [{lo:.4}, {hi:.4}] rad, joint {j} is limited to [{min:.4}, {max:.4}]"),
                    ));
                }
            }
            Ok(())
        };
        match self {
            Trajectory::Sinusoid(s) => {
                for (j, p) in s.joints.iter().enumerate() {
                    let a = p.amplitude_rad.abs();
                    within(
                        format!("sinusoid.joint[{j}]"),
                        j,
                        p.offset_rad - a,
                        p.offset_rad + a,
                    )?;
                    let (v, acc) = (a * TAU * p.frequency_hz, a * (TAU * p.frequency_hz).powi(2));
                    if v > REFERENCE_MAX_RAD_S || acc > REFERENCE_MAX_RAD_S2 {
                        return Err(err(
                            format!("sinusoid.joint[{j}]"),
                            format!(
                                "peak velocity {v:e} rad/s or acceleration {acc:e} rad/s² beyond \
                                 {REFERENCE_MAX_RAD_S:e} rad/s / {REFERENCE_MAX_RAD_S2:e} rad/s²"
                            ),
                        ));
                    }
                    if let Some(vmax) = model.joints()[j].limits.velocity_rad_s {
                        if v > vmax {
                            return Err(err(
                                format!("sinusoid.joint[{j}]"),
                                format!("peak velocity {v:.4} rad/s exceeds joint {j}'s limit {vmax:.4}"),
                            ));
                        }
                    }
                }
            }
            Trajectory::Waypoints(w) => {
                for (k, p) in w.points.iter().enumerate() {
                    for (j, q) in p.iter().enumerate().take(w.n) {
                        within(format!("waypoint[{k}].q_rad[{j}]"), j, *q, *q)?;
                    }
                }
            }
        }
        Ok(())
    }
}

/// A benchmark case: a trajectory, the arm's initial state (at rest) and a duration.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    pub name: &'static str,
    pub trajectory: Trajectory,
    pub initial_q_rad: Vec<f64>,
    pub duration_s: f64,
}

impl Case {
    /// Names of the built-in cases.
    pub const PRESETS: &'static [&'static str] = &["paper-benchmark", "offset-start"];

    /// `paper-benchmark`: q_d,i = A_i sin(2π·0.25 Hz·t), A = (0.5, 0.4, 0.6, 0.8) rad, 10 s, from
    /// rest at q = 0 (paper-notes item 13: the paper does not give its trajectory). `offset-start`: the
    /// same from rest at q = −5° on every joint.
    pub fn preset(name: &str) -> Option<Case> {
        let sine = Sinusoid::new(
            [0.5, 0.4, 0.6, 0.8]
                .map(|a| SineJoint {
                    amplitude_rad: a,
                    frequency_hz: 0.25,
                    phase_rad: 0.0,
                    offset_rad: 0.0,
                })
                .to_vec(),
        )
        .ok()?;
        let start = match name {
            "paper-benchmark" => 0.0,
            "offset-start" => (-5.0f64).to_radians(),
            _ => return None,
        };
        Some(Case {
            name: if start == 0.0 {
                "paper-benchmark"
            } else {
                "offset-start"
            },
            trajectory: Trajectory::Sinusoid(sine),
            initial_q_rad: vec![start; 4],
            duration_s: 10.0,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wp(t: f64, q: &[f64]) -> Waypoint {
        Waypoint {
            t_s: t,
            q_rad: q.to_vec(),
            qd_rad_s: None,
            qdd_rad_s2: None,
        }
    }

    #[test]
    fn quintic_meets_its_boundary_conditions() {
        let c = quintic(2.0, 0.1, -0.3, 0.7, 1.2, 0.4, -0.2);
        let (q0, v0, a0) = eval_quintic(&c, 0.0);
        let (q1, v1, a1) = eval_quintic(&c, 2.0);
        for (got, want) in [
            (q0, 0.1),
            (v0, -0.3),
            (a0, 0.7),
            (q1, 1.2),
            (v1, 0.4),
            (a1, -0.2),
        ] {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
    }

    #[test]
    fn waypoints_are_c2_and_hit_every_point() {
        let pts = [
            wp(0.0, &[0.0, 1.0]),
            wp(1.0, &[0.5, 0.0]),
            wp(1.5, &[1.5, -0.5]),
            wp(3.0, &[1.0, 0.5]),
        ];
        let traj = Trajectory::Waypoints(Waypoints::new(&pts).unwrap());
        let mut a = RefSample::default();
        let mut b = RefSample::default();
        for p in &pts {
            traj.sample(p.t_s, &mut a);
            assert!((a.q[0] - p.q_rad[0]).abs() < 1e-12 && (a.q[1] - p.q_rad[1]).abs() < 1e-12);
        }
        // Continuity of q, q̇, q̈ across the interior waypoints.
        for t in [1.0, 1.5] {
            traj.sample(t - 1e-9, &mut a);
            traj.sample(t + 1e-9, &mut b);
            for j in 0..2 {
                assert!((a.q[j] - b.q[j]).abs() < 1e-7);
                assert!((a.qd[j] - b.qd[j]).abs() < 1e-6);
                assert!((a.qdd[j] - b.qdd[j]).abs() < 1e-5);
            }
        }
        // The velocity is the derivative of the position.
        let h = 1e-6;
        for t in [0.3, 1.2, 2.2] {
            traj.sample(t + h, &mut a);
            let qp = a.q;
            traj.sample(t - h, &mut a);
            let qm = a.q;
            traj.sample(t, &mut b);
            assert!(((qp[0] - qm[0]) / (2.0 * h) - b.qd[0]).abs() < 1e-6);
        }
        // After the end it holds the last point at rest.
        traj.sample(10.0, &mut a);
        assert_eq!((a.q[0], a.qd[0], a.qdd[0]), (1.0, 0.0, 0.0));
    }

    #[test]
    fn min_jerk_matches_the_closed_form() {
        let traj = Trajectory::min_jerk(&[0.0, 1.0], &[1.0, -1.0], 1.0, 2.0).unwrap();
        let mut r = RefSample::default();
        for &t in &[1.0, 1.5, 2.0, 2.7, 3.0] {
            traj.sample(t, &mut r);
            let s = (t - 1.0) / 2.0;
            let shape = 10.0 * s.powi(3) - 15.0 * s.powi(4) + 6.0 * s.powi(5);
            assert!((r.q[0] - shape).abs() < 1e-12, "t={t}");
            assert!((r.q[1] - (1.0 - 2.0 * shape)).abs() < 1e-12);
        }
        assert_eq!(traj.end_s(), Some(3.0));
    }

    #[test]
    fn errors_name_the_point_and_the_joint() {
        let e = Waypoints::new(&[wp(0.0, &[0.0, 0.0]), wp(0.0, &[1.0, 1.0])]).unwrap_err();
        assert_eq!(e.field, "waypoint[1].t_s");
        let e = Waypoints::new(&[wp(0.0, &[0.0, 0.0]), wp(1.0, &[1.0, f64::NAN])]).unwrap_err();
        assert_eq!(e.field, "waypoint[1].q_rad[1]");
        let e = Waypoints::new(&[wp(0.0, &[0.0, 0.0]), wp(1.0, &[1.0])]).unwrap_err();
        assert_eq!(e.field, "waypoint[1].q_rad");
        let e = Trajectory::min_jerk(&[0.0], &[1.0], 0.0, 0.0).unwrap_err();
        assert_eq!(e.field, "min_jerk.duration_s");
    }

    #[test]
    fn limits_and_joint_count_are_checked_against_the_model() {
        let arm = ArmModel::paper_arm();
        let two = Trajectory::min_jerk(&[0.0, 0.0], &[1.0, 1.0], 0.0, 1.0).unwrap();
        assert_eq!(two.check_limits(&arm).unwrap_err().field, "trajectory");
        let mut joints = arm.joints().to_vec();
        joints[2].limits.position_rad = Some((-0.5, 0.5));
        let limited = ArmModel::new("l", joints, arm.gravity_m_s2(), *arm.tool()).unwrap();
        let case = Case::preset("paper-benchmark").unwrap();
        assert!(case.trajectory.check_limits(&arm).is_ok());
        assert_eq!(
            case.trajectory.check_limits(&limited).unwrap_err().field,
            "sinusoid.joint[2]"
        );
    }
}
