//! The worker pool: `workers` tasks each take the next runnable simulated experiment from the
//! store (priority, then submission order, earliest start respected) and run it on a blocking
//! thread. Changes are announced on a broadcast channel (the experiment's id) for `Watch`.
//!
//! A running tuning job ([`super::tune_job`]) comes before starting another experiment: a free
//! worker scores one of its candidates per turn, then looks again, so every worker of every
//! replica shares it. A worker with no candidate to claim (the rest of a generation is being
//! scored by others) starts the next queued experiment if there is one, else waits at most
//! [`SHARED_POLL`], or until a candidate of this replica is stored — never a busy loop.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{broadcast, Notify};

use super::plan;
use super::runner::{self, Outcome};
use super::store::{now_ms, State, Store};
use super::tune_job;
use crate::wire::arm_name::SIM_TARGET;

/// What the service and the workers share.
pub struct Queue {
    pub store: Arc<dyn Store>,
    /// The id of every experiment that changed.
    pub changes: broadcast::Sender<String>,
    /// Woken on every submit (a worker may be waiting).
    pub wake: Notify,
    /// Set when the server stops: runs in flight end without finishing.
    pub stopping: AtomicBool,
}

impl Queue {
    pub fn new(store: Arc<dyn Store>) -> Arc<Self> {
        let (changes, _) = broadcast::channel(1024);
        Arc::new(Self {
            store,
            changes,
            wake: Notify::new(),
            stopping: AtomicBool::new(false),
        })
    }

    pub(crate) fn announce(&self, id: &str) {
        // No receiver (nobody watching) is not an error.
        let _ = self.changes.send(id.to_string());
    }
}

/// The default worker count: cores − 1, at least 1.
pub fn default_workers() -> usize {
    std::thread::available_parallelism()
        .map_or(1, |n| n.get().saturating_sub(1))
        .max(1)
}

/// Starts `workers` workers; they stop when `queue.stopping` is set and `shutdown` fires.
pub fn spawn(
    queue: Arc<Queue>,
    workers: usize,
    shutdown: tokio::sync::watch::Receiver<bool>,
) -> Vec<tokio::task::JoinHandle<()>> {
    (0..workers.max(1))
        .map(|w| tokio::spawn(worker(queue.clone(), w, shutdown.clone())))
        .collect()
}

/// How long a worker with no candidate to claim waits before it looks again at a running tuning
/// job (the other replicas' workers store candidates without waking this one; this replica's
/// wake it at once).
const SHARED_POLL: Duration = Duration::from_millis(100);

/// What a worker found on a pass over the running tuning jobs.
enum Shared {
    /// It scored a candidate (or ended a job): look again at once.
    Worked,
    /// Jobs run, but every candidate of their current generations is stored or being scored.
    Waiting,
    /// No tuning job runs.
    None,
}

/// One step of worker `w` on the first running tuning job that has work for it.
async fn shared_pass(queue: &Arc<Queue>, w: usize) -> Shared {
    let q = queue.clone();
    let pass = tokio::task::spawn_blocking(move || -> Result<Shared, super::store::StoreError> {
        let jobs = q.store.shared_running(SIM_TARGET)?;
        if jobs.is_empty() {
            return Ok(Shared::None);
        }
        let worker = format!("w{w}");
        for rec in jobs {
            let plan = match plan::plan(&rec.spec) {
                Ok(p) if p.tune.is_some() => p,
                // Validated on submission; a newer server may be stricter.
                Ok(_) => continue,
                Err(e) => {
                    let reason = format!("the spec is no longer valid: {e}");
                    q.store.finish_shared(&rec.id, State::Failed, &reason)?;
                    q.announce(&rec.id);
                    return Ok(Shared::Worked);
                }
            };
            let changed = || {
                q.announce(&rec.id);
                // A stored candidate may complete a generation: this replica's idle workers
                // can claim the next one.
                q.wake.notify_waiters();
            };
            match tune_job::step(q.store.as_ref(), &rec.id, &plan, &worker, &q.stopping, &changed) {
                Ok(tune_job::Step::Scored(index)) => {
                    tracing::debug!(worker = w, id = %rec.id, index, "candidate scored");
                    return Ok(Shared::Worked);
                }
                Ok(tune_job::Step::Waiting) => {}
                Ok(tune_job::Step::Ended(Some(o))) => {
                    tracing::info!(worker = w, id = %rec.id, outcome = ?o, "tuning job ended");
                    return Ok(Shared::Worked);
                }
                Ok(tune_job::Step::Ended(None)) => return Ok(Shared::Worked),
                Err(e) => {
                    let reason = format!("the store failed: {e}");
                    tracing::error!(worker = w, id = %rec.id, error = %e, "tuning job store error");
                    if let Err(e) = q.store.finish_shared(&rec.id, State::Failed, &reason) {
                        tracing::error!(id = %rec.id, error = %e, "cannot record the end of an experiment");
                    }
                    q.announce(&rec.id);
                    return Ok(Shared::Worked);
                }
            }
        }
        Ok(Shared::Waiting)
    })
    .await;
    match pass {
        Ok(Ok(s)) => s,
        Ok(Err(e)) => {
            tracing::error!(worker = w, error = %e, "cannot read the running tuning jobs");
            Shared::Waiting
        }
        Err(e) => {
            tracing::error!(worker = w, error = %e, "tuning worker task failed");
            Shared::Waiting
        }
    }
}

async fn worker(queue: Arc<Queue>, w: usize, mut shutdown: tokio::sync::watch::Receiver<bool>) {
    loop {
        if *shutdown.borrow() || queue.stopping.load(Ordering::Relaxed) {
            return;
        }
        // A running tuning job first: every free worker of every replica scores its candidates.
        let shared = shared_pass(&queue, w).await;
        if matches!(shared, Shared::Worked) {
            continue;
        }
        let store = queue.store.clone();
        let claimed = tokio::task::spawn_blocking(move || store.claim(SIM_TARGET, now_ms())).await;
        match claimed {
            Ok(Ok(Some(rec))) if rec.spec.tune.is_some() => {
                // Running now: the next pass over the shared jobs starts scoring it.
                tracing::info!(worker = w, id = %rec.id, name = %rec.spec.name, attempt = rec.attempts, runs = rec.runs_total, "tuning job started");
                queue.announce(&rec.id);
                queue.wake.notify_waiters();
            }
            Ok(Ok(Some(rec))) => {
                tracing::info!(worker = w, id = %rec.id, name = %rec.spec.name, attempt = rec.attempts, "experiment started");
                queue.announce(&rec.id);
                let q = queue.clone();
                let id = rec.id.clone();
                let outcome = tokio::task::spawn_blocking(move || {
                    let result = match plan::plan(&rec.spec) {
                        // Validated on submission; a newer server may be stricter.
                        Err(e) => Ok(Outcome::Failed(format!("the spec is no longer valid: {e}"))),
                        Ok(p) => runner::run(
                            q.store.as_ref(),
                            &rec,
                            &p,
                            &q.stopping,
                            &|| q.announce(&rec.id),
                        ),
                    };
                    let end = match &result {
                        Ok(Outcome::Succeeded) => Some((State::Succeeded, String::new())),
                        Ok(Outcome::Cancelled) => Some((State::Cancelled, "cancelled by its owner".into())),
                        Ok(Outcome::Failed(reason)) => Some((State::Failed, reason.clone())),
                        Ok(Outcome::Interrupted) => None,
                        Err(e) => Some((State::Failed, format!("the store failed: {e}"))),
                    };
                    if let Some((state, reason)) = end {
                        if let Err(e) = q.store.finish(&rec.id, state, &reason) {
                            tracing::error!(id = %rec.id, error = %e, "cannot record the end of an experiment");
                        }
                    }
                    result
                })
                .await;
                match outcome {
                    Ok(Ok(o)) => tracing::info!(worker = w, %id, outcome = ?o, "experiment ended"),
                    Ok(Err(e)) => {
                        tracing::error!(worker = w, %id, error = %e, "experiment store error")
                    }
                    Err(e) => {
                        tracing::error!(worker = w, %id, error = %e, "experiment worker panicked")
                    }
                }
                queue.announce(&id);
            }
            Ok(Ok(None)) => {
                // Nothing runnable: wait for a submit, the earliest start, or a second.
                let store = queue.store.clone();
                let next = tokio::task::spawn_blocking(move || store.next_start_ms(SIM_TARGET))
                    .await
                    .ok()
                    .and_then(Result::ok)
                    .flatten();
                let mut wait_ms = next.map_or(1000, |t| (t - now_ms()).clamp(10, 1000));
                if matches!(shared, Shared::Waiting) {
                    wait_ms = wait_ms.min(SHARED_POLL.as_millis() as i64);
                }
                tokio::select! {
                    _ = queue.wake.notified() => {}
                    _ = tokio::time::sleep(Duration::from_millis(wait_ms as u64)) => {}
                    _ = shutdown.changed() => {}
                }
            }
            Ok(Err(e)) => {
                tracing::error!(worker = w, error = %e, "cannot read the experiment queue; retrying in 1 s");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
            Err(e) => {
                tracing::error!(worker = w, error = %e, "experiment queue task failed");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
        if queue.stopping.load(Ordering::Relaxed) {
            return;
        }
    }
}
