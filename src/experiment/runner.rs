//! Runs one claimed experiment on the simulated arm (blocking: call it from a worker thread):
//! each run not yet stored is simulated, measured, its series written, and recorded in one
//! transaction, so a server killed mid-experiment loses at most the run in flight.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::closed_loop::{self, Go};
use crate::control::Controller;
use crate::figures::{self, FiguresConfig};

use super::plan::{Plan, RunPlan};
use super::store::{Record, RunRow, Store, StoreError};

/// How a run of [`run`] ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Succeeded,
    Cancelled,
    Failed(String),
    /// The server is stopping, or (PostgreSQL) another replica took the experiment over after
    /// this one's lease ran out: the store is left as it is (re-queued when the SQLite store is
    /// next opened, or when the lease expires).
    Interrupted,
}

/// A finished run as the store keeps it.
pub fn run_row(
    run: &RunPlan,
    m: &figures::Figures,
    warnings: Vec<String>,
) -> Result<RunRow, StoreError> {
    Ok(RunRow {
        index: run.index,
        controller: run.controller,
        repetition: run.repetition,
        metrics_json: serde_json::to_string(m)
            .map_err(|e| StoreError::Corrupt(format!("metrics: {e}")))?,
        warnings,
    })
}

/// How often progress is written and the cancel flag read.
const PROGRESS_EVERY: Duration = Duration::from_millis(250);

/// Runs `plan` for `rec`; `changed()` is called after every stored change (progress, a run
/// done); `stopping` ends the work early without touching the store.
pub fn run(
    store: &dyn Store,
    rec: &Record,
    plan: &Plan,
    stopping: &AtomicBool,
    changed: &dyn Fn(),
) -> Result<Outcome, StoreError> {
    let done: Vec<u32> = store.runs(&rec.id)?.iter().map(|r| r.index).collect();
    let total = plan.runs.len() as f64;
    let metrics_cfg = FiguresConfig::paper(plan.model.dof());
    let mut last = Instant::now();
    let mut cancelled = false;
    let mut lost = false;
    let mut store_error = None;
    for run in &plan.runs {
        if done.contains(&run.index) {
            continue;
        }
        if stopping.load(Ordering::Relaxed) {
            return Ok(Outcome::Interrupted);
        }
        if store.get(&rec.id)?.is_some_and(|r| r.cancel_requested) {
            return Ok(Outcome::Cancelled);
        }
        let finished = store.runs(&rec.id)?.len() as f64;
        let c = &plan.controllers[run.controller as usize];
        let (mut ctl, warnings) = match Controller::new(&plan.model, c.config.clone()) {
            Ok(x) => x,
            Err(e) => {
                return Ok(Outcome::Failed(format!(
                    "run {} ({}): {e}",
                    run.index,
                    c.kind.label()
                )))
            }
        };
        let mut observe = |fraction: f64| {
            if stopping.load(Ordering::Relaxed) {
                return Go::Stop;
            }
            if last.elapsed() < PROGRESS_EVERY {
                return Go::On;
            }
            last = Instant::now();
            match store.get(&rec.id) {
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
            match store.set_progress(&rec.id, 100.0 * (finished + fraction) / total) {
                Ok(true) => {}
                Ok(false) => {
                    lost = true;
                    return Go::Stop;
                }
                Err(e) => {
                    store_error = Some(e);
                    return Go::Stop;
                }
            }
            changed();
            Go::On
        };
        let recording =
            closed_loop::run_observed(&plan.model, &mut ctl, &plan.closed_loop, &mut observe);
        if let Some(e) = store_error {
            return Err(e);
        }
        let recording = match recording {
            Ok(Some(r)) => r,
            Ok(None) if cancelled => return Ok(Outcome::Cancelled),
            Ok(None) => {
                if lost {
                    tracing::warn!(id = %rec.id, "another server took this experiment over (lease expired)");
                }
                return Ok(Outcome::Interrupted);
            }
            Err(e) => {
                return Ok(Outcome::Failed(format!(
                    "run {} ({}): simulation failed: {e}",
                    run.index,
                    c.kind.label()
                )))
            }
        };
        let m = figures::compute(&recording, &metrics_cfg);
        let row = run_row(run, &m, warnings.iter().map(ToString::to_string).collect())?;
        store.add_run(&rec.id, &row, &recording, 100.0 * (finished + 1.0) / total)?;
        changed();
    }
    Ok(Outcome::Succeeded)
}
