//! CMA-ES over the core's tuning problem ([`crate::tuning`]), as a replayable ask/tell.
//!
//! **Why the `cmaes` crate.** The issue names CMA-ES; argmin has no CMA-ES solver (its
//! derivative-free ones are Nelder–Mead and particle swarm, which do not adapt a covariance and
//! need far more runs in 12 dimensions). `cmaes` 0.2 is a complete implementation (Hansen's
//! tutorial, with restarts available), seeded (ChaCha12), pure Rust on nalgebra; its default
//! `plotters` feature is switched off.
//!
//! **Replay instead of a saved optimiser.** CMA-ES is deterministic given its seed and the
//! objective values it is told, and a generation's λ candidates are drawn before any of them is
//! scored. So [`ask`] rebuilds the optimiser from the seed and the objectives already known, in
//! candidate order, and returns the next generation's candidates — nothing but the candidates'
//! results has to be stored, a tuning job resumes after a crash from those alone, and any worker
//! may score any candidate. The replay costs a few CMA-ES updates per generation (microseconds
//! in 12 dimensions) against a simulated run per candidate (≈ 0.2 s).

use std::cell::RefCell;

use cmaes::{CMAESOptions, DVector};
use serde::Serialize;
use thiserror::Error;

use crate::control::{ControllerGains, ControllerKind};
use crate::figures::Figures;
use crate::tuning::{self, Evaluation, Problem, FAILED_OBJECTIVE};

/// The optimiser's settings: a tuning job's whole identity besides the problem.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Settings {
    /// Simulated runs in all (the budget); a whole number of generations is used.
    pub budget_runs: usize,
    pub seed: u64,
    /// Initial step size in log-multiplier units (1: a factor of e either way).
    pub sigma0: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            budget_runs: 200,
            seed: 1,
            sigma0: 1.0,
        }
    }
}

/// A tuning job that cannot be set up.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TuneError {
    #[error("budget: {budget} runs is less than one generation of {population} candidates")]
    Budget { budget: usize, population: usize },
    #[error("sigma0: must be a finite number > 0, got {0}")]
    Sigma(f64),
    #[error("the optimiser refused its options: {0}")]
    Options(String),
}

/// How the budget is spent: `generations × population` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Shape {
    pub dimension: usize,
    /// λ = 4 + ⌊3 ln n⌋ (CMA-ES's default population).
    pub population: usize,
    pub generations: usize,
}

impl Shape {
    pub fn runs(&self) -> usize {
        self.population * self.generations
    }
}

/// The shape of a job in `dimension` with `settings`.
pub fn shape(dimension: usize, settings: &Settings) -> Result<Shape, TuneError> {
    if !(settings.sigma0.is_finite() && settings.sigma0 > 0.0) {
        return Err(TuneError::Sigma(settings.sigma0));
    }
    let population = 4 + (3.0 * (dimension.max(1) as f64).ln()).floor() as usize;
    let generations = settings.budget_runs / population;
    if generations == 0 {
        return Err(TuneError::Budget {
            budget: settings.budget_runs,
            population,
        });
    }
    Ok(Shape {
        dimension,
        population,
        generations,
    })
}

/// What to do next.
#[derive(Debug, Clone, PartialEq)]
pub enum Ask {
    /// Score these candidates (indices `first_index..`, one generation) and ask again.
    Evaluate {
        generation: usize,
        first_index: usize,
        candidates: Vec<Vec<f64>>,
    },
    /// The budget is spent, or CMA-ES stopped early (`early`: its termination reasons).
    Done { early: Option<String> },
}

/// The next generation after the objectives `known` (candidate order; only whole generations
/// count, so a job interrupted mid-generation re-asks that generation).
pub fn ask(shape: &Shape, settings: &Settings, known: &[f64]) -> Result<Ask, TuneError> {
    let whole = known.len() / shape.population * shape.population;
    let known = &known[..whole];
    let pending: RefCell<Vec<Vec<f64>>> = RefCell::new(Vec::new());
    let mut told = 0usize;
    let objective = |x: &DVector<f64>| {
        let v = if let Some(v) = known.get(told) {
            *v
        } else {
            pending.borrow_mut().push(x.as_slice().to_vec());
            // A placeholder: this generation's update is thrown away with the optimiser.
            FAILED_OBJECTIVE
        };
        told += 1;
        v
    };
    let mut es = CMAESOptions::new(vec![0.0; shape.dimension], settings.sigma0)
        .population_size(shape.population)
        .seed(settings.seed)
        .build(objective)
        .map_err(|e| TuneError::Options(format!("{e:?}")))?;
    for generation in 0..shape.generations {
        let ended = es.next();
        if !pending.borrow().is_empty() {
            return Ok(Ask::Evaluate {
                generation,
                first_index: generation * shape.population,
                candidates: pending.take(),
            });
        }
        if let Some(t) = ended {
            if generation + 1 < shape.generations {
                return Ok(Ask::Done {
                    early: Some(format!("{:?}", t.reasons)),
                });
            }
        }
    }
    Ok(Ask::Done { early: None })
}

/// Progress of a local job, after each generation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    pub runs_done: usize,
    pub runs_total: usize,
    pub best_objective: f64,
}

/// The best candidate of a job.
#[derive(Debug, Clone, PartialEq)]
pub struct Tuned {
    pub kind: ControllerKind,
    /// The best candidate's gains, and its run's [`crate::tuning::Objective::score`].
    pub gains: ControllerGains,
    pub objective: f64,
    pub figures: Option<Figures>,
    /// Its index among the job's candidates, and its coordinates.
    pub index: usize,
    pub x: Vec<f64>,
    /// Runs scored.
    pub runs: usize,
    pub shape: Shape,
    pub settings: Settings,
    /// Why CMA-ES stopped before the budget, if it did.
    pub stopped_early: Option<String>,
    /// Section 4's sufficient condition on the tuned gains.
    pub stability_warnings: Vec<String>,
}

/// Tunes `problem` here, scoring each generation's candidates on `threads` threads;
/// `progress` is called after every generation.
pub fn run_local(
    problem: &Problem,
    settings: &Settings,
    threads: usize,
    progress: &mut dyn FnMut(Progress),
) -> Result<Tuned, TuneError> {
    let shape = shape(tuning::dimension(&problem.start), settings)?;
    let mut known: Vec<f64> = Vec::with_capacity(shape.runs());
    let mut best: Option<(usize, Vec<f64>, Evaluation)> = None;
    let stopped_early = loop {
        match ask(&shape, settings, &known)? {
            Ask::Done { early } => break early,
            Ask::Evaluate {
                first_index,
                candidates,
                ..
            } => {
                let scored = evaluate_all(problem, &candidates, threads);
                for (i, (x, e)) in candidates.into_iter().zip(scored).enumerate() {
                    known.push(e.objective);
                    if best.as_ref().is_none_or(|b| e.objective < b.2.objective) {
                        best = Some((first_index + i, x, e));
                    }
                }
                progress(Progress {
                    runs_done: known.len(),
                    runs_total: shape.runs(),
                    best_objective: best.as_ref().map_or(f64::NAN, |b| b.2.objective),
                });
            }
        }
    };
    let (index, x, eval) = best.ok_or(TuneError::Budget {
        budget: settings.budget_runs,
        population: shape.population,
    })?;
    let gains = tuning::gains_at(&problem.start, &x)
        .map_err(|e| TuneError::Options(format!("the best candidate: {e}")))?;
    Ok(Tuned {
        kind: problem.kind(),
        stability_warnings: Problem::stability_warnings(&gains)
            .iter()
            .map(ToString::to_string)
            .collect(),
        gains,
        // The run's own score (the same as the search's unless the point lay outside the bounds).
        objective: eval
            .figures
            .as_ref()
            .map_or(eval.objective, |m| problem.objective.score(m)),
        figures: eval.figures,
        index,
        x,
        runs: known.len(),
        shape,
        settings: *settings,
        stopped_early,
    })
}

/// Scores `candidates` on up to `threads` threads, in order.
pub fn evaluate_all(problem: &Problem, candidates: &[Vec<f64>], threads: usize) -> Vec<Evaluation> {
    let threads = threads.clamp(1, candidates.len().max(1));
    let chunk = candidates.len().div_ceil(threads).max(1);
    std::thread::scope(|s| {
        let handles: Vec<_> = candidates
            .chunks(chunk)
            .map(|part| {
                s.spawn(move || part.iter().map(|x| problem.evaluate(x)).collect::<Vec<_>>())
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| {
                h.join().unwrap_or_else(|_| {
                    // A panicking simulation is a bug; score its chunk as failed rather than
                    // lose the job.
                    vec![
                        Evaluation {
                            objective: FAILED_OBJECTIVE,
                            figures: None,
                            failure: Some("the evaluation panicked".into()),
                        };
                        chunk
                    ]
                })
            })
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sphere(x: &[f64]) -> f64 {
        x.iter().map(|v| (v - 0.5) * (v - 0.5)).sum()
    }

    fn drive(shape: &Shape, s: &Settings, f: &dyn Fn(&[f64]) -> f64) -> (Vec<Vec<f64>>, Vec<f64>) {
        let (mut xs, mut known) = (Vec::new(), Vec::new());
        while let Ask::Evaluate { candidates, .. } = ask(shape, s, &known).expect("asks") {
            for x in candidates {
                known.push(f(&x));
                xs.push(x);
            }
        }
        (xs, known)
    }

    #[test]
    fn the_population_and_generations_spend_the_budget() {
        let s = Settings::default();
        let sh = shape(12, &s).expect("shape");
        assert_eq!(sh.population, 4 + (3.0 * 12f64.ln()).floor() as usize);
        assert_eq!(sh.population, 11);
        assert_eq!(sh.generations, 200 / 11);
        let small = Settings {
            budget_runs: 5,
            ..s
        };
        assert!(matches!(shape(12, &small), Err(TuneError::Budget { .. })));
    }

    #[test]
    fn replayed_ask_tell_minimises_a_sphere_and_is_deterministic() {
        let s = Settings {
            budget_runs: 600,
            seed: 7,
            sigma0: 0.5,
        };
        let sh = shape(4, &s).expect("shape");
        let (xs, known) = drive(&sh, &s, &sphere);
        let best = known.iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(best < 1e-6, "best {best}");
        assert!(known.len() <= sh.runs());
        let (xs2, known2) = drive(&sh, &s, &sphere);
        assert_eq!(xs, xs2);
        assert_eq!(known, known2);
        // Another seed explores other points.
        let (xs3, _) = drive(&sh, &Settings { seed: 8, ..s }, &sphere);
        assert_ne!(xs[0], xs3[0]);
    }

    #[test]
    fn a_half_done_generation_is_asked_again_whole() {
        let s = Settings {
            budget_runs: 60,
            seed: 3,
            sigma0: 1.0,
        };
        let sh = shape(4, &s).expect("shape");
        let Ask::Evaluate { candidates: g0, .. } = ask(&sh, &s, &[]).expect("asks") else {
            panic!("the first ask evaluates");
        };
        let known: Vec<f64> = g0.iter().map(|x| sphere(x)).collect();
        let Ask::Evaluate {
            generation,
            first_index,
            candidates: g1,
        } = ask(&sh, &s, &known).expect("asks")
        else {
            panic!("a second generation");
        };
        assert_eq!((generation, first_index), (1, sh.population));
        // Two of generation 1 known: generation 1 is asked again, the same points.
        let mut partial = known.clone();
        partial.extend(g1[..2].iter().map(|x| sphere(x)));
        let Ask::Evaluate {
            candidates: again, ..
        } = ask(&sh, &s, &partial).expect("asks")
        else {
            panic!("generation 1 again");
        };
        assert_eq!(again, g1);
    }
}
