//! What `torqued tune` optimises: a controller's search space and the objective of one run.
//!
//! The optimiser itself (CMA-ES) lives outside the core (`torqued::tune`); this module is the
//! pure part — a point of the search space made into gains, one simulated run, one number — so
//! the same function scores a candidate in the CLI, in a queue worker, and in a test.
//!
//! **Search space.** Per joint, the three gains that set how hard each controller pushes, as
//! natural logarithms of multipliers on a start preset (so every candidate is positive and the
//! step size is relative): FONTSM `k, k1, k2`; FONTSM-STA `k, ρ1, ρ3`; DFONTSM-STA `k0, ρ1, ρ3`.
//! The exponents (α, λ, b) and DFONTSM-STA's manifold shape (δ0, ρ0, ακ) stay at the preset's
//! values: the same dimension (3 per joint) for every controller, so the budgets are comparable.
//! Each log-multiplier is clamped to ±[`MAX_LOG_MULTIPLIER`] (a factor of e⁷ ≈ 1100 either way);
//! the excess is penalised so the search stays inside.
//!
//! **Objective** (lower is better), in millimetres:
//! `J = terminal RMSE (distance, mm) + w · mean_j chattering_j (N·m)
//!      + 1000 · Σ_j max(0, max|τ_j| / limit_j − 1) + 1000 · Σ excess²`,
//! with the chattering index of eq. (31) over the whole run (the paper's tables), `w` =
//! [`Objective::chattering_weight_mm_per_nm`] and `limit_j` the joint's torque limit (none: no
//! constraint). A run that fails (the plant diverged) scores [`FAILED_OBJECTIVE`].

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::closed_loop::{self, ClosedLoopConfig};
use crate::control::{
    Controller, ControllerConfig, ControllerGains, ControllerKind, StabilityWarning,
};
use crate::figures::{self, Figures, FiguresConfig};
use crate::model::ArmModel;

/// Gains searched per joint.
pub const GAINS_PER_JOINT: usize = 3;
/// The largest |log-multiplier| of a candidate.
pub const MAX_LOG_MULTIPLIER: f64 = 7.0;
/// The objective of a run that could not be completed (finite: optimisers need an order).
pub const FAILED_OBJECTIVE: f64 = 1.0e9;
/// Objective units per unit of constraint violation.
const PENALTY: f64 = 1000.0;

/// The names of the searched gains of `kind`, in the order of a candidate's coordinates.
pub fn searched_gains(kind: ControllerKind) -> [&'static str; GAINS_PER_JOINT] {
    match kind {
        ControllerKind::Fontsm => ["k", "k1", "k2"],
        ControllerKind::FontsmSta => ["k", "rho1", "rho3"],
        ControllerKind::DfontsmSta => ["k0", "rho1", "rho3"],
    }
}

/// A candidate's coordinates do not fit the start gains.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("candidate: {0}")]
pub struct CandidateError(String);

/// The search dimension for `start`: [`GAINS_PER_JOINT`] per joint.
pub fn dimension(start: &ControllerGains) -> usize {
    start.dof() * GAINS_PER_JOINT
}

/// The gains at point `x` (log-multipliers, clamped) of the search space around `start`.
pub fn gains_at(start: &ControllerGains, x: &[f64]) -> Result<ControllerGains, CandidateError> {
    if x.len() != dimension(start) {
        return Err(CandidateError(format!(
            "{} coordinates, the search space has {}",
            x.len(),
            dimension(start)
        )));
    }
    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
        return Err(CandidateError(format!("coordinate {i} is not finite")));
    }
    let m = |j: usize, i: usize| {
        x[j * GAINS_PER_JOINT + i]
            .clamp(-MAX_LOG_MULTIPLIER, MAX_LOG_MULTIPLIER)
            .exp()
    };
    let mut g = start.clone();
    match &mut g {
        ControllerGains::Fontsm(js) => js.iter_mut().enumerate().for_each(|(j, g)| {
            g.k *= m(j, 0);
            g.k1 *= m(j, 1);
            g.k2 *= m(j, 2);
        }),
        ControllerGains::FontsmSta(js) => js.iter_mut().enumerate().for_each(|(j, g)| {
            g.k *= m(j, 0);
            g.rho1 *= m(j, 1);
            g.rho3 *= m(j, 2);
        }),
        ControllerGains::DfontsmSta(js) => js.iter_mut().enumerate().for_each(|(j, g)| {
            g.k0 *= m(j, 0);
            g.rho1 *= m(j, 1);
            g.rho3 *= m(j, 2);
        }),
    }
    Ok(g)
}

/// How a run is scored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Objective {
    /// Millimetres of objective per N·m of mean chattering index.
    pub chattering_weight_mm_per_nm: f64,
    /// |τ| limit per joint (N·m); `None`: no torque constraint on that joint.
    pub torque_limits_nm: Vec<Option<f64>>,
}

impl Objective {
    /// The default weight (1 mm per N·m) and the model's own joint torque limits.
    pub fn for_model(model: &ArmModel) -> Self {
        Self {
            chattering_weight_mm_per_nm: 1.0,
            torque_limits_nm: model.joints().iter().map(|j| j.limits.torque_nm).collect(),
        }
    }

    /// The objective of a run's figures (see the module docs), without the search's bounds
    /// penalty ([`outside_bounds_penalty`]): what a re-run of the same gains scores.
    pub fn score(&self, m: &Figures) -> f64 {
        let n = m.chattering_nm.len().max(1) as f64;
        let chattering = m.chattering_nm.iter().sum::<f64>() / n;
        let over_torque: f64 = m
            .max_abs_torque_nm
            .iter()
            .zip(&self.torque_limits_nm)
            .filter_map(|(t, l)| l.map(|l| (t / l - 1.0).max(0.0)))
            .sum();
        let j = m.terminal_rmse_mm.distance
            + self.chattering_weight_mm_per_nm * chattering
            + PENALTY * over_torque;
        if j.is_finite() {
            j.min(FAILED_OBJECTIVE)
        } else {
            FAILED_OBJECTIVE
        }
    }
}

/// What a candidate pays for coordinates beyond ±[`MAX_LOG_MULTIPLIER`] (its gains are
/// clamped, so without it the search would drift outside at no cost).
pub fn outside_bounds_penalty(x: &[f64]) -> f64 {
    PENALTY
        * x.iter()
            .map(|v| (v.abs() - MAX_LOG_MULTIPLIER).max(0.0).powi(2))
            .sum::<f64>()
}

/// One scored candidate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// The search's value: the run's [`Objective::score`] plus [`outside_bounds_penalty`].
    pub objective: f64,
    /// `None` when the run failed (then `failure` says why).
    pub figures: Option<Figures>,
    pub failure: Option<String>,
}

/// What a tuning run is about: the same for every candidate.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    /// The controller's nominal model.
    pub model: ArmModel,
    pub start: ControllerGains,
    /// Case, sensor, plant (period, delay), mismatch, disturbance.
    pub closed_loop: ClosedLoopConfig,
    pub objective: Objective,
}

impl Problem {
    pub fn kind(&self) -> ControllerKind {
        self.start.kind()
    }

    /// Simulates the candidate at `x` and scores it. Deterministic: the same `x` gives the same
    /// bits.
    pub fn evaluate(&self, x: &[f64]) -> Evaluation {
        self.evaluate_observed(x, &mut |_| closed_loop::Go::On)
            .expect("an observer that never stops lets the run finish")
    }

    /// [`Problem::evaluate`] with an observer called during the run with the fraction done (a
    /// queue worker renews its claim and reads the cancel flag there); `None` when it stopped
    /// the run. The same bits as `evaluate` when it does not.
    pub fn evaluate_observed(
        &self,
        x: &[f64],
        observe: &mut dyn FnMut(f64) -> closed_loop::Go,
    ) -> Option<Evaluation> {
        let failed = |why: String| Evaluation {
            objective: FAILED_OBJECTIVE,
            figures: None,
            failure: Some(why),
        };
        let gains = match gains_at(&self.start, x) {
            Ok(g) => g,
            Err(e) => return Some(failed(e.to_string())),
        };
        match self.run_observed(gains, observe) {
            Ok(Some(m)) => Some(Evaluation {
                objective: (self.objective.score(&m) + outside_bounds_penalty(x))
                    .min(FAILED_OBJECTIVE),
                figures: Some(m),
                failure: None,
            }),
            Ok(None) => None,
            Err(why) => Some(failed(why)),
        }
    }

    /// One run of `gains` on this problem, and its figures.
    pub fn run(&self, gains: ControllerGains) -> Result<Figures, String> {
        self.run_observed(gains, &mut |_| closed_loop::Go::On)
            .map(|m| m.expect("an observer that never stops lets the run finish"))
    }

    fn run_observed(
        &self,
        gains: ControllerGains,
        observe: &mut dyn FnMut(f64) -> closed_loop::Go,
    ) -> Result<Option<Figures>, String> {
        let cfg = ControllerConfig::new(gains, self.closed_loop.plant.control_period_s);
        let (mut ctl, _) = Controller::new(&self.model, cfg).map_err(|e| e.to_string())?;
        let rec = closed_loop::run_observed(&self.model, &mut ctl, &self.closed_loop, observe)
            .map_err(|e| format!("simulation failed: {e}"))?;
        Ok(rec.map(|rec| figures::compute(&rec, &FiguresConfig::paper(self.model.dof()))))
    }

    /// Section 4's sufficient condition on `gains` (the tuned ones are reported with it).
    pub fn stability_warnings(gains: &ControllerGains) -> Vec<StabilityWarning> {
        gains.stability_warnings(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::SensorModel;
    use crate::trajectory::Case;

    fn problem(kind: ControllerKind, duration_s: f64) -> Problem {
        let model = ArmModel::paper_arm();
        let mut case = Case::preset("paper-benchmark").expect("preset");
        case.duration_s = duration_s;
        Problem {
            objective: Objective::for_model(&model),
            model,
            start: ControllerGains::preset(kind, "paper-sim").expect("preset"),
            closed_loop: ClosedLoopConfig::new(case, SensorModel::Ideal),
        }
    }

    #[test]
    fn the_origin_is_the_start_preset_and_coordinates_scale_the_named_gains() {
        for kind in ControllerKind::ALL {
            let start = ControllerGains::preset(kind, "paper-sim").expect("preset");
            assert_eq!(gains_at(&start, &[0.0; 12]).expect("fits"), start);
            let mut x = vec![0.0; 12];
            x[3 + 1] = 2f64.ln(); // joint 2, second searched gain
            let g = gains_at(&start, &x).expect("fits");
            let second = |g: &ControllerGains| match g {
                ControllerGains::Fontsm(v) => v[1].k1,
                ControllerGains::FontsmSta(v) => v[1].rho1,
                ControllerGains::DfontsmSta(v) => v[1].rho1,
            };
            assert!(
                (second(&g) - 2.0 * second(&start)).abs() < 1e-12,
                "{kind:?}"
            );
            // Everything else is untouched.
            let mut back = g.clone();
            match &mut back {
                ControllerGains::Fontsm(v) => v[1].k1 = second(&start),
                ControllerGains::FontsmSta(v) => v[1].rho1 = second(&start),
                ControllerGains::DfontsmSta(v) => v[1].rho1 = second(&start),
            }
            assert_eq!(back, start);
        }
    }

    #[test]
    fn a_candidate_of_the_wrong_size_or_not_finite_is_refused() {
        let start = ControllerGains::preset(ControllerKind::Fontsm, "paper-sim").expect("preset");
        assert!(gains_at(&start, &[0.0; 11]).is_err());
        let mut x = vec![0.0; 12];
        x[5] = f64::NAN;
        assert!(gains_at(&start, &x)
            .expect_err("NaN")
            .to_string()
            .contains("coordinate 5"));
    }

    #[test]
    fn the_score_adds_chattering_and_penalises_torque_beyond_the_limit() {
        let p = problem(ControllerKind::DfontsmSta, 0.5);
        let e = p.evaluate(&[0.0; 12]);
        let m = e.figures.expect("ran");
        let mean_chat = m.chattering_nm.iter().sum::<f64>() / 4.0;
        assert!((e.objective - (m.terminal_rmse_mm.distance + mean_chat)).abs() < 1e-9);
        // A limit at half the largest torque seen on joint 1 adds 1000 × (2 − 1).
        let mut limited = p.objective.clone();
        limited.torque_limits_nm[0] = Some(m.max_abs_torque_nm[0] / 2.0);
        let j = limited.score(&m);
        assert!(
            (j - e.objective - 1000.0).abs() < 1e-6,
            "{j} vs {}",
            e.objective
        );
    }

    #[test]
    fn evaluation_is_deterministic_and_matches_a_plain_run() {
        let p = problem(ControllerKind::FontsmSta, 0.5);
        let mut x = vec![0.1; 12];
        x[0] = -0.3;
        let a = p.evaluate(&x);
        let b = p.evaluate(&x);
        assert_eq!(a, b);
        let plain = p.run(gains_at(&p.start, &x).expect("fits")).expect("runs");
        assert_eq!(a.figures.as_ref(), Some(&plain));
    }

    #[test]
    fn outside_the_bounds_costs_more_than_the_clamped_point() {
        let p = problem(ControllerKind::Fontsm, 0.3);
        let mut inside = vec![0.0; 12];
        inside[0] = MAX_LOG_MULTIPLIER;
        let mut outside = inside.clone();
        outside[0] = MAX_LOG_MULTIPLIER + 1.0;
        let (a, b) = (p.evaluate(&inside), p.evaluate(&outside));
        // Same gains (clamped), so the same run, plus 1000 × 1².
        assert_eq!(a.figures, b.figures);
        assert!((b.objective - a.objective - 1000.0).abs() < 1e-6);
    }
}
