//! The paper's three sliding-mode controllers behind one type: FONTSM (eq. 29), FONTSM-STA
//! (eq. 30) and DFONTSM-STA (eqs. 8–14). A controller knows nothing of transports: the simulator,
//! a gRPC session and the edge agent all call [`Controller::step`] once per control period with
//! the time, the reference and the measured state.
//!
//! Per step, for each joint i (e = q_d − q, ė = q̇_d − q̇, x = sig(e)^α = |e|^α sgn(e)):
//!
//! * D^λ x and D^(λ−1) x from one fractional integral of order 1 − λ ([`crate::fractional`],
//!   paper-notes item 6), time origin at the controller's start;
//! * the manifold s = ė + k·D^(λ−1) x, with k constant (FONTSM, FONTSM-STA) or k* of eq. (9);
//! * the law τ = M(q)·v + C(q, q̇)q̇ + G(q) of the nominal model at the measured state, computed as
//!   one inverse-dynamics pass ([`crate::dynamics::rnea`] at q̈ = v), with
//!   v = q̈_d + k D^λ x + [k̇* D^(λ−1) x] + reaching term: k2 sig(s)^b + k1 s (FONTSM) or
//!   ρ1|s|^½ sgn(s) + ρ3 ∫ sgn(s) dt (the STA variants). Friction is not compensated (paper-notes item 12).
//!
//! **dk*/dt (paper-notes item 1).** Differentiating eq. (9) gives
//! dk*/dt = **+** k0 ρ0 δ0 ακ e^(−ακ|e|) sgn(e) ė / (δ0 + ρ0 δ0 e^(−ακ|e|))². The paper's eq. (12)
//! prints a leading minus; the default here is the correct sign, and
//! [`DkSign::AsPrinted`] reproduces the paper's form.
//!
//! **Torque limits and anti-windup (a departure from the paper).** With limits set, τ is clipped
//! per joint, and while joint i is clipped the integral ∫ sgn(s_i) dt is frozen in the saturating
//! direction (∂τ_i/∂integral_i = ρ3 M_ii > 0), so it cannot wind up.
//!
//! **Start.** A controller starts, and restarts on [`Controller::reset`], with empty fractional
//! memory and zero integral, so the paper's laws are exactly what runs. A bumpless start is the
//! session's business, not the law's: [`crate::session::Start::FromState`] starts the reference
//! at the measured state, so the same laws begin with e = ė = 0.
//!
//! ```
//! use torqued_core::control::{Controller, ControllerConfig, ControllerGains, ControllerKind, ControlOutput};
//! use torqued_core::model::ArmModel;
//! use torqued_core::trajectory::RefSample;
//! let arm = ArmModel::paper_arm();
//! let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
//! let (mut ctl, warnings) = Controller::new(&arm, ControllerConfig::new(gains, 1e-3)).unwrap();
//! assert_eq!(warnings.len(), 4); // paper-notes item 5: the simulation gains break Section 4's condition
//! let mut out = ControlOutput::default();
//! ctl.step(&RefSample::default(), &[0.0; 4], &[0.0; 4], &mut out);
//! assert!(out.tau_nm[1] > 20.0); // gravity compensation of joint 2 at q = 0
//! ```

mod gains;

pub use gains::{
    rho3_bound, ControllerGains, ControllerKind, DfontsmStaGains, FontsmGains, FontsmStaGains,
    GainError, StabilityWarning,
};

use thiserror::Error;

use crate::dynamics::{self, Workspace};
use crate::fractional::{FractionalDerivative, FractionalError};
use crate::linalg::JointArray;
use crate::math::{sig, sign};
use crate::model::{ArmModel, MAX_JOINTS};
use crate::trajectory::RefSample;

/// The sign used for dk*/dt in DFONTSM-STA.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DkSign {
    /// The derivative of eq. (9) (paper-notes item 1).
    #[default]
    Correct,
    /// Eq. (12) as printed, with its leading minus.
    AsPrinted,
}

/// Everything a controller needs besides the model.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerConfig {
    pub gains: ControllerGains,
    /// The control period h: the fractional operators' step and the integral's dt.
    pub period_s: f64,
    /// Optional |τ| limit per joint (N·m).
    pub torque_limits_nm: Option<Vec<f64>>,
    /// Bound δε on |dε/dt| used by the stability check (0 when unknown).
    pub delta_epsilon: f64,
    pub dk_sign: DkSign,
}

impl ControllerConfig {
    pub fn new(gains: ControllerGains, period_s: f64) -> Self {
        Self {
            gains,
            period_s,
            torque_limits_nm: None,
            delta_epsilon: 0.0,
            dk_sign: DkSign::Correct,
        }
    }
}

/// A controller could not be built.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ControllerError {
    #[error("gains: {0}")]
    Gains(#[from] GainError),
    #[error("period_s: must be a positive finite number, got {0}")]
    Period(f64),
    #[error("torque_limits_nm: {0}")]
    TorqueLimits(String),
    #[error("fractional operator: {0}")]
    Fractional(#[from] FractionalError),
}

/// Torque and diagnostics of one step, per joint (entries past the arm's joint count are unused).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControlOutput {
    /// The commanded torque, after clipping.
    pub tau_nm: JointArray,
    /// Tracking error e = q_d − q.
    pub e_rad: JointArray,
    /// Sliding variable s.
    pub s: JointArray,
    /// Manifold gain: k* for DFONTSM-STA, the constant k otherwise.
    pub k_star: JointArray,
    /// Whether a torque limit clipped this joint.
    pub clipped: [bool; MAX_JOINTS],
}

/// One joint's memory: its fractional operator and the super-twisting integral.
#[derive(Debug, Clone)]
struct JointState {
    frac: FractionalDerivative,
    /// ∫₀^t sgn(s) dt.
    sgn_integral_s: f64,
    /// The last step's fractional input sig(e)^α and the integral's last increment, held over
    /// missed periods by [`Controller::hold`].
    last_x: f64,
    last_increment: f64,
}

/// A running controller: gains, nominal model, and per-joint memory.
#[derive(Debug, Clone)]
pub struct Controller {
    model: ArmModel,
    ws: Workspace,
    cfg: ControllerConfig,
    n: usize,
    joints: Vec<JointState>,
    limits: JointArray,
    steps: u64,
}

impl Controller {
    /// The nominal model the controller computes with.
    pub fn model(&self) -> &ArmModel {
        &self.model
    }

    /// Validates the configuration against the model and builds the controller. Returns the
    /// stability warnings of Section 4 (never a refusal: paper-notes item 5).
    pub fn new(
        model: &ArmModel,
        cfg: ControllerConfig,
    ) -> Result<(Self, Vec<StabilityWarning>), ControllerError> {
        let n = model.dof();
        cfg.gains.validate(n)?;
        if !(cfg.period_s.is_finite() && cfg.period_s > 0.0) {
            return Err(ControllerError::Period(cfg.period_s));
        }
        let mut limits = [f64::INFINITY; MAX_JOINTS];
        if let Some(l) = &cfg.torque_limits_nm {
            if l.len() != n {
                return Err(ControllerError::TorqueLimits(format!(
                    "expected {n} limits, got {}",
                    l.len()
                )));
            }
            for (j, v) in l.iter().enumerate() {
                if v.is_nan() || *v <= 0.0 {
                    return Err(ControllerError::TorqueLimits(format!(
                        "joint[{j}]: must be > 0, got {v}"
                    )));
                }
                limits[j] = *v;
            }
        }
        let lambdas: Vec<f64> = match &cfg.gains {
            ControllerGains::Fontsm(g) => g.iter().map(|g| g.lambda).collect(),
            ControllerGains::FontsmSta(g) => g.iter().map(|g| g.lambda).collect(),
            ControllerGains::DfontsmSta(g) => g.iter().map(|g| g.lambda).collect(),
        };
        let mut joints: Vec<JointState> = Vec::with_capacity(lambdas.len());
        for &l in &lambdas {
            // Joints of the same λ share the operator's tables: one copy in the cache per step.
            let same = joints
                .iter()
                .find(|j| j.frac.lambda().to_bits() == l.to_bits());
            let frac = match same {
                Some(j) => j.frac.empty_like(),
                None => FractionalDerivative::new(l, cfg.period_s)?,
            };
            joints.push(JointState {
                frac,
                sgn_integral_s: 0.0,
                last_x: 0.0,
                last_increment: 0.0,
            });
        }
        let warnings = cfg.gains.stability_warnings(cfg.delta_epsilon);
        Ok((
            Self {
                model: model.clone(),
                ws: Workspace::new(model),
                cfg,
                n,
                joints,
                limits,
                steps: 0,
            },
            warnings,
        ))
    }

    pub fn kind(&self) -> ControllerKind {
        self.cfg.gains.kind()
    }
    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }
    pub fn dof(&self) -> usize {
        self.n
    }
    /// Steps taken since the start or the last reset.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Empties the fractional memory and zeroes the integrals: the next step is t = 0.
    pub fn reset(&mut self) {
        for j in &mut self.joints {
            j.frac.reset();
            j.sgn_integral_s = 0.0;
            j.last_x = 0.0;
            j.last_increment = 0.0;
        }
        self.steps = 0;
    }

    /// Carries the memory over `periods` control periods for which no measurement came: the
    /// fractional operators receive the last input again (a zero-order hold of sig(e)^α, so their
    /// uniform time grid stays true) and the super-twisting integral takes the last increment
    /// again. Costs `periods` fractional pushes per joint; no torque is computed. Does nothing
    /// before the first step.
    pub fn hold(&mut self, periods: u32) {
        if self.steps == 0 {
            return;
        }
        for j in &mut self.joints {
            for _ in 0..periods {
                j.frac.push(j.last_x);
                j.sgn_integral_s += j.last_increment;
            }
        }
        self.steps += u64::from(periods);
    }

    /// One control period: the reference and the measured q, q̇ (length `dof()`) in, the torque
    /// and diagnostics out. No allocation.
    pub fn step(&mut self, r: &RefSample, q: &[f64], qd: &[f64], out: &mut ControlOutput) {
        let n = self.n;
        let h = self.cfg.period_s;
        // τ = M v + C q̇ + G with v from the sliding law.
        let mut v = [0.0; MAX_JOINTS];
        let mut sgn_s = [0.0; MAX_JOINTS];
        self.accelerations(r, q, qd, &mut v, &mut sgn_s, out);
        // M v + C q̇ + G is the inverse dynamics at q̈ = v: one RNEA pass, O(n). CRBA's M(q), M v
        // and a second pass for C q̇ + G made the whole step 28 % more instructions (6,590 against
        // 5,143, `examples/step_cost.rs`). Equal to M v + nle up to rounding (test
        // `computed_torque_is_m_v_plus_c_plus_g`).
        dynamics::rnea(
            &self.model,
            &mut self.ws,
            q,
            qd,
            &v[..n],
            &mut out.tau_nm[..n],
        );
        let uses_integral = self.kind() != ControllerKind::Fontsm;
        for i in 0..n {
            let tau = out.tau_nm[i];
            let lim = self.limits[i];
            let clipped = tau.abs() > lim;
            out.tau_nm[i] = tau.clamp(-lim, lim);
            out.clipped[i] = clipped;
            // Explicit Euler: the integral used above covers [0, t); add this step's h·sgn(s)
            // unless the joint saturates in the direction the increment would push.
            let increment = if uses_integral && !(clipped && sgn_s[i] * tau > 0.0) {
                h * sgn_s[i]
            } else {
                0.0
            };
            self.joints[i].sgn_integral_s += increment;
            self.joints[i].last_increment = increment;
        }
        self.steps += 1;
    }

    /// The sliding law's half of a step: pushes sig(e)^α into each joint's fractional memory and
    /// writes the commanded acceleration v_i = q̈_d + k* D^λ x + k̇* D^(λ−1) x + reaching law,
    /// sign(s_i), and e, s, k* into `out`. The integral is left for [`Controller::step`], which
    /// needs the clipped torque to decide the increment.
    fn accelerations(
        &mut self,
        r: &RefSample,
        q: &[f64],
        qd: &[f64],
        v: &mut JointArray,
        sgn_s: &mut JointArray,
        out: &mut ControlOutput,
    ) {
        for i in 0..self.n {
            let e = r.q[i] - q[i];
            let ed = r.qd[i] - qd[i];
            let js = &mut self.joints[i];
            let (alpha, k_star, k_star_dot) = match &self.cfg.gains {
                ControllerGains::Fontsm(g) => (g[i].alpha, g[i].k, 0.0),
                ControllerGains::FontsmSta(g) => (g[i].alpha, g[i].k, 0.0),
                ControllerGains::DfontsmSta(g) => {
                    let g = &g[i];
                    let decay = (-g.alpha_kappa * e.abs()).exp();
                    let den = g.delta0 + g.rho0 * g.delta0 * decay;
                    let k_star = g.k0 / den;
                    // paper-notes item 1: + sign (the derivative of eq. 9); the paper prints −.
                    let mut dk = g.k0 * g.rho0 * g.delta0 * g.alpha_kappa * decay * sign(e) * ed
                        / (den * den);
                    if self.cfg.dk_sign == DkSign::AsPrinted {
                        dk = -dk;
                    }
                    (g.alpha, k_star, dk)
                }
            };
            let x = sig(e, alpha);
            js.last_x = x;
            let frac = js.frac.push(x);
            let s = ed + k_star * frac.d_lambda_minus_1;
            let reaching = match &self.cfg.gains {
                ControllerGains::Fontsm(g) => g[i].k2 * sig(s, g[i].b) + g[i].k1 * s,
                ControllerGains::FontsmSta(g) => {
                    g[i].rho1 * s.abs().sqrt() * sign(s) + g[i].rho3 * js.sgn_integral_s
                }
                ControllerGains::DfontsmSta(g) => {
                    g[i].rho1 * s.abs().sqrt() * sign(s) + g[i].rho3 * js.sgn_integral_s
                }
            };
            v[i] =
                r.qdd[i] + k_star * frac.d_lambda + k_star_dot * frac.d_lambda_minus_1 + reaching;
            sgn_s[i] = sign(s);
            out.e_rad[i] = e;
            out.s[i] = s;
            out.k_star[i] = k_star;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn controller(kind: ControllerKind) -> Controller {
        let arm = ArmModel::paper_arm();
        let gains = ControllerGains::preset(kind, "paper-sim").unwrap();
        Controller::new(&arm, ControllerConfig::new(gains, 1e-3))
            .unwrap()
            .0
    }

    #[test]
    fn at_zero_error_and_rest_the_torque_is_gravity() {
        let arm = ArmModel::paper_arm();
        let mut ws = Workspace::new(&arm);
        let q = [0.2, -0.4, 0.3, 0.9];
        let mut g = [0.0; 4];
        dynamics::gravity(&arm, &mut ws, &q, &mut g);
        let mut r = RefSample::default();
        r.q[..4].copy_from_slice(&q);
        for kind in ControllerKind::ALL {
            let mut c = controller(kind);
            let mut out = ControlOutput::default();
            for _ in 0..10 {
                c.step(&r, &q, &[0.0; 4], &mut out);
                for i in 0..4 {
                    assert!((out.tau_nm[i] - g[i]).abs() < 1e-9, "{kind:?} joint {i}");
                    assert_eq!(out.s[i], 0.0);
                }
            }
        }
    }

    #[test]
    fn computed_torque_is_m_v_plus_c_plus_g() {
        // The step's one RNEA pass against the textbook form: M(q) from CRBA times the sliding
        // law's v, plus c + g from a second pass, on the rigid and the geared arm (armature on
        // M's diagonal), every controller, 300 steps of a moving reference.
        for arm in [ArmModel::paper_arm(), ArmModel::paper_arm_geared()] {
            for kind in ControllerKind::ALL {
                let gains = ControllerGains::preset(kind, "paper-sim").unwrap();
                let cfg = ControllerConfig::new(gains, 1e-3);
                let (mut c, _) = Controller::new(&arm, cfg).unwrap();
                let mut ws = Workspace::new(&arm);
                let (mut out, mut scratch) = (ControlOutput::default(), ControlOutput::default());
                let mut r = RefSample::default();
                for k in 0..300 {
                    let t = k as f64 * 1e-3;
                    for i in 0..4 {
                        let w = 1.0 + i as f64;
                        r.q[i] = 0.4 * (w * t).sin();
                        r.qd[i] = 0.4 * w * (w * t).cos();
                        r.qdd[i] = -0.4 * w * w * (w * t).sin();
                    }
                    let q = [0.1 - t, 0.3 * t, -0.2, 0.5 + t];
                    let qd = [-1.0, 0.3, 0.2 * t, 1.0];
                    let (mut v, mut sgn_s) = ([0.0; MAX_JOINTS], [0.0; MAX_JOINTS]);
                    c.clone()
                        .accelerations(&r, &q, &qd, &mut v, &mut sgn_s, &mut scratch);
                    c.step(&r, &q, &qd, &mut out);
                    let mut mv = [0.0; 4];
                    dynamics::crba(&arm, &mut ws, &q).mul_vec(&v[..4], &mut mv);
                    let mut nle = [0.0; 4];
                    dynamics::nonlinear_effects(&arm, &mut ws, &q, &qd, &mut nle);
                    for i in 0..4 {
                        let expected: f64 = mv[i] + nle[i];
                        let scale = mv[i].abs() + nle[i].abs() + 1.0;
                        assert!(
                            (out.tau_nm[i] - expected).abs() <= 1e-12 * scale,
                            "{} {kind:?} step {k} joint {i}: {} vs {expected}",
                            arm.name(),
                            out.tau_nm[i]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn k_star_follows_eq_9() {
        let mut c = controller(ControllerKind::DfontsmSta);
        let mut out = ControlOutput::default();
        let mut r = RefSample::default();
        r.q[0] = 0.3;
        c.step(&r, &[0.0; 4], &[0.0; 4], &mut out);
        // Joint 0: k0 = 2, δ0 = 0.1, ρ0 = 2, ακ = 1.
        let expected = 2.0 / (0.1 + 2.0 * 0.1 * (-0.3f64).exp());
        assert!((out.k_star[0] - expected).abs() < 1e-12);
        // At e = 0, k* = k0 / (δ0 (1 + ρ0)).
        assert!((out.k_star[1] - 2.0 / (0.1 * 3.0)).abs() < 1e-12);
    }

    #[test]
    fn dk_star_term_uses_the_derivative_of_k_star() {
        // Two controllers, correct and printed sign, on the same ramp e = 0.1 + 0.5 t (ė = 0.5,
        // q = q̇ = 0). Their torques differ by M·(2 k̇* D^(λ−1)x) on joint 0 only; k̇* is taken
        // from the finite difference of the controller's own k* output.
        let arm = ArmModel::paper_arm();
        let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
        let mut cfg = ControllerConfig::new(gains, 1e-3);
        let (mut correct, _) = Controller::new(&arm, cfg.clone()).unwrap();
        cfg.dk_sign = DkSign::AsPrinted;
        let (mut printed, _) = Controller::new(&arm, cfg).unwrap();
        let mut frac = FractionalDerivative::new(0.9, 1e-3).unwrap();
        let (mut a, mut b) = (ControlOutput::default(), ControlOutput::default());
        let mut r = RefSample::default();
        let mut prev_k = None;
        let mut ws = Workspace::new(&arm);
        let m = *dynamics::crba(&arm, &mut ws, &[0.0; 4]);
        for n in 0..200 {
            let t = n as f64 * 1e-3;
            r.q[0] = 0.1 + 0.5 * t;
            r.qd[0] = 0.5;
            correct.step(&r, &[0.0; 4], &[0.0; 4], &mut a);
            printed.step(&r, &[0.0; 4], &[0.0; 4], &mut b);
            let d_minus_1 = frac.push(sig(r.q[0], 0.8)).d_lambda_minus_1;
            if let Some(k_prev) = prev_k {
                let k_dot: f64 = (a.k_star[0] - k_prev) / 1e-3;
                assert!(k_dot > 0.0, "k* rises as |e| grows");
                // Δv = (2 k̇* D^(λ−1)x, 0, 0, 0), so Δτ = M's first column times it.
                for j in 0..4 {
                    let diff: f64 = a.tau_nm[j] - b.tau_nm[j];
                    let expected: f64 = m.get(j, 0) * 2.0 * k_dot * d_minus_1;
                    assert!(
                        (diff - expected).abs() < 2e-3 * expected.abs() + 1e-9,
                        "step {n} joint {j}: {diff} vs {expected}"
                    );
                }
            }
            prev_k = Some(a.k_star[0]);
        }
    }

    #[test]
    fn limits_clip_and_freeze_the_integral_in_the_saturating_direction() {
        let arm = ArmModel::paper_arm();
        let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
        let mut cfg = ControllerConfig::new(gains, 1e-3);
        cfg.torque_limits_nm = Some(vec![1.0, 30.0, 1.0, 1.0]);
        let (mut c, _) = Controller::new(&arm, cfg).unwrap();
        let mut r = RefSample::default();
        r.q[0] = 0.5; // a large positive error on joint 0: τ_0 saturates at +1
        let mut out = ControlOutput::default();
        for _ in 0..100 {
            c.step(&r, &[0.0; 4], &[0.0; 4], &mut out);
        }
        assert!(out.clipped[0] && out.tau_nm[0] == 1.0);
        assert_eq!(
            c.joints[0].sgn_integral_s, 0.0,
            "integral wound up while saturated"
        );
        // Joint 1 is not clipped and integrates normally (s = 0 there: nothing to add).
        assert!(!out.clipped[1]);
    }

    #[test]
    fn hold_is_the_same_as_repeating_the_last_input() {
        // Holding k periods equals k steps fed the same error and velocity as the last one, as
        // far as the memory is concerned: the next real step gives the same torque.
        let mut a = controller(ControllerKind::DfontsmSta);
        let mut b = controller(ControllerKind::DfontsmSta);
        let mut r = RefSample::default();
        let (q, qd) = ([0.02, -0.01, 0.03, 0.0], [0.1, 0.0, -0.2, 0.05]);
        let mut out = ControlOutput::default();
        for k in 0..20 {
            r.q[0] = 0.01 * k as f64;
            a.step(&r, &q, &qd, &mut out);
            b.step(&r, &q, &qd, &mut out);
        }
        a.hold(5);
        for _ in 0..5 {
            b.step(&r, &q, &qd, &mut out);
        }
        let (mut oa, mut ob) = (ControlOutput::default(), ControlOutput::default());
        r.q[0] = 0.3;
        a.step(&r, &q, &qd, &mut oa);
        b.step(&r, &q, &qd, &mut ob);
        assert_eq!(oa, ob);
        assert_eq!(a.steps(), b.steps());
    }

    #[test]
    fn reset_restarts_bit_for_bit() {
        let mut c = controller(ControllerKind::DfontsmSta);
        let mut r = RefSample::default();
        let run = |c: &mut Controller, r: &mut RefSample| {
            let mut taus = Vec::new();
            let mut out = ControlOutput::default();
            for k in 0..50 {
                r.q[0] = (k as f64 * 0.01).sin();
                c.step(r, &[0.0; 4], &[0.1; 4], &mut out);
                taus.push(out.tau_nm);
            }
            taus
        };
        let a = run(&mut c, &mut r);
        c.reset();
        let b = run(&mut c, &mut r);
        assert_eq!(a, b);
    }
}
