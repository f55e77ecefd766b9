//! The worker pool: `workers` tasks each take the next runnable simulated experiment from the
//! store (priority, then submission order, earliest start respected) and run it on a blocking
//! thread. Changes are announced on a broadcast channel (the experiment's id) for `Watch`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{broadcast, Notify};

use super::plan;
use super::runner::{self, Outcome};
use super::store::{now_ms, State, Store};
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

async fn worker(queue: Arc<Queue>, w: usize, mut shutdown: tokio::sync::watch::Receiver<bool>) {
    loop {
        if *shutdown.borrow() {
            return;
        }
        let store = queue.store.clone();
        let claimed = tokio::task::spawn_blocking(move || store.claim(SIM_TARGET, now_ms())).await;
        match claimed {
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
                let wait_ms = next.map_or(1000, |t| (t - now_ms()).clamp(10, 1000));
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
