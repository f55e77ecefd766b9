//! The live reference of a session: a held pose, a trajectory, or a splice from one trajectory
//! into another with a blend that keeps q_d, q̇_d and q̈_d continuous.
//!
//! A splice keeps the current reference until `at_s`, then follows the new trajectory plus a
//! quintic correction that starts at the old reference's position, velocity and acceleration
//! offset at `at_s` and fades to zero, at rest, over `blend_s`: C² through the splice whatever the
//! kinds of the two trajectories. The correction is fixed by the first sample at or after `at_s`
//! and then costs one quintic evaluation per joint and step, allocation-free.

use super::{eval_quintic, quintic, RefSample, Trajectory, Waypoint, Waypoints};
use crate::linalg::JointArray;
use crate::model::MAX_JOINTS;

/// The quintic correction of a splice: δ(t) for t in [at, at + blend], per joint.
#[derive(Debug, Clone, PartialEq)]
struct Blend {
    at_s: f64,
    blend_s: f64,
    /// δ(τ) = Σ c_k τ^k with δ(0) = offset, δ'(0), δ''(0) given, zero at τ = blend.
    coeffs: [[f64; 6]; MAX_JOINTS],
}

/// The old trajectory until `at_s`, then the new one plus a fading correction.
#[derive(Debug, Clone, PartialEq)]
pub struct Splice {
    before: Trajectory,
    after: Trajectory,
    /// Fixed by the first sample at or after `at_s`.
    blend: Option<Blend>,
    at_s: f64,
    blend_s: f64,
}

/// The active reference: a hold, a trajectory, or a pending or running splice.
#[derive(Debug, Clone, PartialEq)]
pub enum Reference {
    /// Hold q at rest (set by the first sample when no trajectory was given).
    Hold(Option<JointArray>),
    Follow(Trajectory),
    Spliced(Box<Splice>),
}

impl Reference {
    /// A hold not yet placed takes `q_rad` (the first accepted sample's position).
    pub fn hold_if_unset(&mut self, q_rad: &[f64]) {
        if let Reference::Hold(q @ None) = self {
            let mut held = [0.0; MAX_JOINTS];
            held[..q_rad.len()].copy_from_slice(q_rad);
            *q = Some(held);
        }
    }

    /// Splices `after` in at `at_s`, blending over `blend_s` (both checked by the caller).
    pub fn splice(&mut self, after: Trajectory, at_s: f64, blend_s: f64, n: usize) {
        let before = self.current_trajectory(n);
        *self = Reference::Spliced(Box::new(Splice {
            before,
            after,
            blend: None,
            at_s,
            blend_s,
        }));
    }

    /// The reference as a trajectory (a hold becomes a one-point trajectory).
    fn current_trajectory(&self, n: usize) -> Trajectory {
        match self {
            Reference::Follow(t) => t.clone(),
            Reference::Spliced(sp) => sp.after.clone(),
            Reference::Hold(q) => {
                // One waypoint: held at rest for all t.
                let q = q.unwrap_or([0.0; MAX_JOINTS]);
                let point = Waypoint {
                    t_s: 0.0,
                    q_rad: q[..n].to_vec(),
                    qd_rad_s: None,
                    qdd_rad_s2: None,
                };
                Waypoints::new(&[point])
                    .map(Trajectory::Waypoints)
                    .unwrap_or_else(|_| {
                        unreachable!("a hold of accepted, finite values is a valid waypoint")
                    })
            }
        }
    }

    /// The reference at `t` for the first `n` joints.
    pub fn sample(&mut self, t: f64, n: usize, out: &mut RefSample) {
        match self {
            Reference::Hold(q) => {
                out.q = q.unwrap_or([0.0; MAX_JOINTS]);
                out.qd = [0.0; MAX_JOINTS];
                out.qdd = [0.0; MAX_JOINTS];
            }
            Reference::Follow(tr) => tr.sample(t, out),
            Reference::Spliced(sp) => {
                let Splice {
                    before,
                    after,
                    blend,
                    at_s,
                    blend_s,
                } = sp.as_mut();
                if t < *at_s {
                    before.sample(t, out);
                    return;
                }
                if blend.is_none() {
                    // First sample past the splice: fix the correction from the offset at at_s.
                    let (mut old, mut new) = (RefSample::default(), RefSample::default());
                    before.sample(*at_s, &mut old);
                    after.sample(*at_s, &mut new);
                    let mut coeffs = [[0.0; 6]; MAX_JOINTS];
                    for j in 0..n {
                        // From the offset at the splice to zero offset, at rest, after blend_s.
                        coeffs[j] = quintic(
                            *blend_s,
                            old.q[j] - new.q[j],
                            old.qd[j] - new.qd[j],
                            old.qdd[j] - new.qdd[j],
                            0.0,
                            0.0,
                            0.0,
                        );
                    }
                    *blend = Some(Blend {
                        at_s: *at_s,
                        blend_s: *blend_s,
                        coeffs,
                    });
                }
                after.sample(t, out);
                if let Some(b) = blend {
                    let tau = t - b.at_s;
                    if tau < b.blend_s {
                        for j in 0..n {
                            let (d, dd, ddd) = eval_quintic(&b.coeffs[j], tau);
                            out.q[j] += d;
                            out.qd[j] += dd;
                            out.qdd[j] += ddd;
                        }
                    }
                }
            }
        }
    }

    /// When the reference stops moving; `None` for a hold.
    pub fn end_s(&self) -> Option<f64> {
        match self {
            Reference::Hold(_) => None,
            Reference::Follow(t) => t.end_s(),
            Reference::Spliced(sp) => sp.after.end_s().map(|e| e.max(sp.at_s + sp.blend_s)),
        }
    }
}
