//! Threads that each run a current-thread tokio runtime, for work that should stay on one
//! thread: a connection's socket, its HTTP/2 connection task and its streams' tasks polled by
//! the same thread, so that a message crosses no thread between them.
//!
//! On tokio's multi-thread runtime, a task woken by epoll on one worker makes the runtime wake
//! a second worker to look for work (two futex calls per message on an otherwise idle server,
//! counted with `strace -f -c`), and a connection's tasks can move between workers. Several
//! current-thread runtimes (one per core, say) keep the cores busy without either: each
//! connection is given to one thread for its whole life. Used by the server for the
//! connections it accepts ([`crate::server::connection_threads`]) and by `torqued loadgen` for
//! the connections it opens.

use std::time::Duration;

use tokio::runtime::Handle;
use tokio::sync::oneshot;

/// One thread per available core.
pub fn default_count() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// How long a runtime being stopped gives the blocking work its tasks started (a store read)
/// before its thread ends anyway.
const BLOCKING_GRACE: Duration = Duration::from_secs(1);

/// The running threads; dropping them stops every runtime (see [`RuntimeThreads::stop`]).
pub struct RuntimeThreads {
    threads: Vec<Thread>,
}

struct Thread {
    handle: Handle,
    stop: Option<oneshot::Sender<()>>,
    done: oneshot::Receiver<()>,
}

impl RuntimeThreads {
    /// Starts `count` threads (at least one) named `{name}-{i}`, each running a current-thread
    /// runtime with I/O and timers until stopped.
    pub fn spawn(count: usize, name: &str) -> std::io::Result<Self> {
        let mut threads = Vec::with_capacity(count.max(1));
        for i in 0..count.max(1) {
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?;
            let handle = runtime.handle().clone();
            let (stop, stopped) = oneshot::channel::<()>();
            let (finished, done) = oneshot::channel();
            std::thread::Builder::new()
                .name(format!("{name}-{i}"))
                .spawn(move || {
                    // Polls whatever is spawned on `handle` until told to stop (or the
                    // `RuntimeThreads` is gone).
                    let _ = runtime.block_on(stopped);
                    runtime.shutdown_timeout(BLOCKING_GRACE);
                    let _ = finished.send(());
                })?;
            threads.push(Thread {
                handle,
                stop: Some(stop),
                done,
            });
        }
        Ok(Self { threads })
    }

    /// The handles, thread by thread: spawn on one to run a task there.
    pub fn handles(&self) -> impl Iterator<Item = &Handle> {
        self.threads.iter().map(|t| &t.handle)
    }

    /// Thread `i` modulo their number (round robin).
    pub fn handle(&self, i: usize) -> &Handle {
        &self.threads[i % self.threads.len()].handle
    }

    /// Stops every runtime, dropping the tasks still on it, and waits for the threads to end
    /// (up to [`BLOCKING_GRACE`] each, for blocking work in flight).
    pub async fn stop(mut self) {
        for t in &mut self.threads {
            t.stop.take().map(|s| s.send(()));
        }
        for t in std::mem::take(&mut self.threads) {
            let _ = t.done.await;
        }
    }
}

impl Drop for RuntimeThreads {
    fn drop(&mut self) {
        for t in &mut self.threads {
            t.stop.take().map(|s| s.send(()));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn tasks_run_on_their_thread_and_stop_with_it() {
        let threads = RuntimeThreads::spawn(2, "test-rt").unwrap();
        let names: Vec<String> = futures_util::future::join_all((0..4).map(|i| {
            threads
                .handle(i)
                .spawn(async { std::thread::current().name().unwrap_or("").to_string() })
        }))
        .await
        .into_iter()
        .map(Result::unwrap)
        .collect();
        assert_eq!(names, ["test-rt-0", "test-rt-1", "test-rt-0", "test-rt-1"]);
        // A task that would never end is dropped when its runtime stops.
        let forever = threads.handle(0).spawn(std::future::pending::<()>());
        threads.stop().await;
        assert!(forever.await.unwrap_err().is_cancelled());
    }
}
