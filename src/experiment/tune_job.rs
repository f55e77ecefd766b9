//! A tuning job (`spec.tune`) on the queue: CMA-ES over the one controller's gains
//! ([`crate::tune`]), each candidate one run that any worker of any replica may score.
//!
//! **Nothing but the candidates is stored.** [`crate::tune::ask`] rebuilds the optimiser from
//! the seed and the objectives known so far, so a worker needs only the stored runs to know the
//! current generation: it asks, claims one of that generation's candidates that is neither
//! stored nor claimed ([`Store::claim_candidate`], an atomic insert), scores it, stores it
//! ([`Store::add_candidate`]) and steps again. Whoever finds the budget spent (`Ask::Done`) ends
//! the job. A job interrupted anywhere resumes from its stored candidates: a half-done
//! generation is asked again whole and only its missing candidates are scored.
//!
//! A candidate's run keeps its figures and objective (run index = candidate index, metrics =
//! [`Candidate`] as JSON) but **no time series** (a 10 s run's is 1.1 MB, times the budget);
//! the tuned gains, re-run in a comparison, give it back.

use std::collections::HashSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::closed_loop::Go;
use crate::control::ControllerGains;
use crate::figures::Figures;
use crate::tune::{self, Ask};
use crate::tuning;
use crate::wire::convert;
use crate::wire::proto::v1 as pb;

use super::plan::{Plan, TunePlan};
use super::runner::Outcome;
use super::store::{Record, RunRow, State, Store, StoreError};

/// How often a worker scoring a candidate renews its claim and reads the cancel flag.
const RENEW_EVERY: Duration = Duration::from_millis(250);

/// One scored candidate as stored (a run's `metrics_json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// Its coordinates: log-multipliers on the start gains ([`crate::tuning::gains_at`]).
    pub x: Vec<f64>,
    /// The search's value ([`crate::tuning::Evaluation::objective`]).
    pub objective: f64,
    pub figures: Option<Figures>,
    pub failure: Option<String>,
}

impl Candidate {
    pub fn parse(row: &RunRow) -> Result<Self, StoreError> {
        serde_json::from_str(&row.metrics_json)
            .map_err(|e| StoreError::Corrupt(format!("candidate {}: {e}", row.index)))
    }
}

/// What one [`step`] did.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// Scored and stored one candidate.
    Scored(u32),
    /// Nothing to claim now: the current generation's candidates are all stored or being scored
    /// by others (or this worker's claim was taken over).
    Waiting,
    /// The job is over: `Some` when this worker ended it (or stopped, `Interrupted`, leaving the
    /// store as it is), `None` when someone else had.
    Ended(Option<Outcome>),
}

/// The objectives known in candidate order: the stored candidates `0..k` without a gap (a gap
/// is a candidate still being scored; the replay uses whole generations only).
pub fn known(candidates: &[(u32, Candidate)]) -> Vec<f64> {
    candidates
        .iter()
        .enumerate()
        .take_while(|(i, (index, _))| *index as usize == *i)
        .map(|(_, (_, c))| c.objective)
        .collect()
}

/// One step of `worker` on the running tuning job `id`: claims and scores at most one
/// candidate, or ends the job when the budget is spent. `changed()` is called after a stored
/// change.
pub fn step(
    store: &dyn Store,
    id: &str,
    plan: &Plan,
    worker: &str,
    stopping: &AtomicBool,
    changed: &dyn Fn(),
) -> Result<Step, StoreError> {
    let Some(tp) = &plan.tune else {
        return Err(StoreError::Corrupt(format!("{id}: not a tuning job")));
    };
    let Some(rec) = store.get(id)? else {
        return Ok(Step::Ended(None));
    };
    if rec.state != State::Running {
        return Ok(Step::Ended(None));
    }
    if rec.cancel_requested {
        return end(
            store,
            id,
            State::Cancelled,
            "cancelled by its owner",
            changed,
        );
    }
    let rows = store.runs(id)?;
    let candidates = rows
        .iter()
        .map(|r| Ok((r.index, Candidate::parse(r)?)))
        .collect::<Result<Vec<_>, StoreError>>()?;
    let ask = match tune::ask(&tp.shape, &tp.settings, &known(&candidates)) {
        Ok(a) => a,
        Err(e) => {
            let reason = format!("the optimiser: {e}");
            return end(store, id, State::Failed, &reason, changed);
        }
    };
    let (generation, first_index, xs) = match ask {
        Ask::Done { early } => {
            let reason = early.map_or_else(String::new, |why| {
                format!(
                    "CMA-ES stopped early after {} of {} runs: {why}",
                    rows.len(),
                    tp.shape.runs()
                )
            });
            return end(store, id, State::Succeeded, &reason, changed);
        }
        Ask::Evaluate {
            generation,
            first_index,
            candidates,
        } => (generation, first_index, candidates),
    };
    let stored: HashSet<u32> = rows.iter().map(|r| r.index).collect();
    for (k, x) in xs.into_iter().enumerate() {
        let index = (first_index + k) as u32;
        if stored.contains(&index) {
            continue;
        }
        if stopping.load(Ordering::Relaxed) {
            return Ok(Step::Ended(Some(Outcome::Interrupted)));
        }
        if !store.claim_candidate(id, index, worker)? {
            continue;
        }
        return score(
            store, &rec, tp, worker, index, generation, x, stopping, changed,
        );
    }
    Ok(Step::Waiting)
}

#[allow(clippy::too_many_arguments)]
fn score(
    store: &dyn Store,
    rec: &Record,
    tp: &TunePlan,
    worker: &str,
    index: u32,
    generation: usize,
    x: Vec<f64>,
    stopping: &AtomicBool,
    changed: &dyn Fn(),
) -> Result<Step, StoreError> {
    let id = rec.id.as_str();
    let mut last = Instant::now();
    let (mut cancelled, mut lost, mut store_error) = (false, false, None);
    let mut observe = |_fraction: f64| {
        if stopping.load(Ordering::Relaxed) {
            return Go::Stop;
        }
        if last.elapsed() < RENEW_EVERY {
            return Go::On;
        }
        last = Instant::now();
        match store.get(id) {
            Ok(Some(r)) if r.cancel_requested => {
                cancelled = true;
                return Go::Stop;
            }
            Ok(_) => {}
            Err(e) => {
                store_error = Some(e);
                return Go::Stop;
            }
        }
        match store.renew_candidate(id, index, worker) {
            Ok(true) => Go::On,
            Ok(false) => {
                lost = true;
                Go::Stop
            }
            Err(e) => {
                store_error = Some(e);
                Go::Stop
            }
        }
    };
    let evaluation = tp.problem.evaluate_observed(&x, &mut observe);
    if let Some(e) = store_error {
        return Err(e);
    }
    let Some(e) = evaluation else {
        if cancelled {
            return end(
                store,
                id,
                State::Cancelled,
                "cancelled by its owner",
                changed,
            );
        }
        if lost {
            tracing::warn!(%id, index, "candidate claim lost (expired, or the job ended)");
            return Ok(Step::Waiting);
        }
        return Ok(Step::Ended(Some(Outcome::Interrupted)));
    };
    let candidate = Candidate {
        x,
        objective: e.objective,
        figures: e.figures,
        failure: e.failure,
    };
    let row = RunRow {
        index,
        controller: 0,
        repetition: generation as u32,
        metrics_json: serde_json::to_string(&candidate)
            .map_err(|e| StoreError::Corrupt(format!("candidate {index}: {e}")))?,
        warnings: candidate.failure.iter().cloned().collect(),
    };
    store.add_candidate(id, &row)?;
    changed();
    Ok(Step::Scored(index))
}

fn end(
    store: &dyn Store,
    id: &str,
    state: State,
    reason: &str,
    changed: &dyn Fn(),
) -> Result<Step, StoreError> {
    if !store.finish_shared(id, state, reason)? {
        return Ok(Step::Ended(None));
    }
    changed();
    Ok(Step::Ended(Some(match state {
        State::Succeeded => Outcome::Succeeded,
        State::Cancelled => Outcome::Cancelled,
        _ => Outcome::Failed(reason.to_string()),
    })))
}

/// The best stored candidate: the lowest search objective, the first of equals (as
/// [`crate::tune::run_local`] picks it).
pub fn best(candidates: &[(u32, Candidate)]) -> Option<&(u32, Candidate)> {
    candidates.iter().fold(None, |best, c| match best {
        Some(b) if b.1.objective <= c.1.objective => Some(b),
        _ => Some(c),
    })
}

/// The best candidate's gains and its run's objective (without the search's bounds penalty,
/// as `torqued tune` reports it).
pub fn tuned(tp: &TunePlan, best: &(u32, Candidate)) -> Option<(ControllerGains, f64)> {
    let gains = tuning::gains_at(&tp.problem.start, &best.1.x).ok()?;
    let objective = best
        .1
        .figures
        .as_ref()
        .map_or(best.1.objective, |m| tp.problem.objective.score(m));
    Some((gains, objective))
}

/// What `Results` answers for a tuning job.
#[derive(Debug, Clone, PartialEq)]
pub struct TuneResults {
    /// One per stored candidate.
    pub runs: Vec<pb::RunResult>,
    pub tables: Vec<pb::Table>,
    /// The best candidate so far.
    pub tuned: Option<pb::TunedGains>,
}

/// A tuning job's results: per candidate its run, and the tables — the job's settings and best
/// candidate, the tuned gains per joint, and the paper's three tables of the best candidate's
/// run.
pub fn results(rec: &Record, plan: &Plan, rows: &[RunRow]) -> Result<TuneResults, StoreError> {
    let Some(tp) = &plan.tune else {
        return Err(StoreError::Corrupt(format!("{}: not a tuning job", rec.id)));
    };
    let candidates = rows
        .iter()
        .map(|r| Ok((r.index, Candidate::parse(r)?)))
        .collect::<Result<Vec<_>, StoreError>>()?;
    let kind = rec.spec.controllers.first().map_or(0, |c| c.kind);
    let runs: Vec<pb::RunResult> = rows
        .iter()
        .zip(&candidates)
        .map(|(row, (_, c))| pb::RunResult {
            index: row.index,
            controller: 0,
            kind,
            repetition: row.repetition,
            metrics: c.figures.as_ref().map(super::metrics_to_proto),
            warnings: row.warnings.clone(),
            objective: c.objective,
            candidate: c.x.clone(),
            failure: c.failure.clone().unwrap_or_default(),
        })
        .collect();
    let label = super::column_labels(&rec.spec)
        .into_iter()
        .next()
        .unwrap_or_default();
    let best = best(&candidates);
    let tuned = best.and_then(|b| tuned(tp, b).map(|t| (b.0, t)));
    let cell = |v: String| pb::TableRow {
        name: String::new(),
        cells: vec![v],
    };
    let row = |name: &str, v: String| pb::TableRow {
        name: name.into(),
        ..cell(v)
    };
    let mut summary = vec![
        row("budget (runs)", tp.settings.budget_runs.to_string()),
        row("population", tp.shape.population.to_string()),
        row("generations", tp.shape.generations.to_string()),
        row("seed", tp.settings.seed.to_string()),
        row("sigma0", format!("{}", tp.settings.sigma0)),
        row(
            "chattering weight (mm per N·m)",
            format!("{}", tp.problem.objective.chattering_weight_mm_per_nm),
        ),
        row("runs scored", candidates.len().to_string()),
    ];
    if let Some((index, (_, objective))) = &tuned {
        summary.push(row("best run", index.to_string()));
        summary.push(row("best objective", format!("{objective:.4}")));
    }
    let mut tables = vec![pb::Table {
        title: "Tuning (CMA-ES)".into(),
        columns: vec![label.clone()],
        rows: summary,
    }];
    let mut tuned_gains = None;
    if let Some((index, (gains, objective))) = tuned {
        let (names, per_joint) = gains.table();
        tables.push(pb::Table {
            title: "Tuned gains".into(),
            columns: names.iter().map(|n| n.to_string()).collect(),
            rows: per_joint
                .iter()
                .enumerate()
                .map(|(j, vals)| pb::TableRow {
                    name: format!("Joint {}", j + 1),
                    cells: vals.iter().map(|v| format!("{v:.6}")).collect(),
                })
                .collect(),
        });
        if let Some(r) = runs.iter().find(|r| r.index == index) {
            tables.extend(super::tables(&rec.spec, std::slice::from_ref(r)));
        }
        tuned_gains = Some(pb::TunedGains {
            controller: Some(convert::gains_to_proto(&gains)),
            objective,
            run_index: index,
        });
    }
    Ok(TuneResults {
        runs,
        tables,
        tuned: tuned_gains,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(objective: f64) -> Candidate {
        Candidate {
            x: vec![],
            objective,
            figures: None,
            failure: None,
        }
    }

    #[test]
    fn the_known_objectives_stop_at_the_first_gap() {
        let cs = vec![(0, c(3.0)), (1, c(2.0)), (3, c(1.0))];
        assert_eq!(known(&cs), [3.0, 2.0]);
        assert_eq!(known(&cs[1..]), Vec::<f64>::new());
    }

    #[test]
    fn the_best_is_the_lowest_objective_and_the_first_of_equals() {
        let cs = vec![(0, c(3.0)), (1, c(1.0)), (2, c(1.0)), (3, c(2.0))];
        assert_eq!(best(&cs).map(|b| b.0), Some(1));
        assert!(best(&[]).is_none());
    }
}
