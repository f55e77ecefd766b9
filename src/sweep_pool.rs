//! A sweep's cells on the machine's cores: the core's [`sweep::Sweep`] cut into cells, taken
//! one at a time by scoped threads, put back in index order. The result is the one
//! [`sweep::run`] gives on one thread, bit for bit (each cell is a function of its index alone),
//! so the thread count changes the wall time and nothing else. Kept out of the core, which
//! starts no thread (CODE_STYLE.md).
//!
//! `progress` is called on the calling thread, once per finished cell, in completion order.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

use crate::control::ControllerGains;
use crate::model::ArmModel;
use crate::sweep::{self, Cell, Progress, SweepConfig, SweepError, SweepResult};

/// Worker threads for `threads: None`: the machine's cores (1 if unknown).
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// [`sweep::run`] on `threads` threads (at least 1, at most one per cell).
pub fn run(
    model: &ArmModel,
    gains: &[ControllerGains],
    cfg: &SweepConfig,
    threads: usize,
    progress: &mut dyn FnMut(Progress),
) -> Result<SweepResult, SweepError> {
    let sweep = sweep::Sweep::new(model, gains, cfg)?;
    let total = sweep.cells();
    let next = AtomicUsize::new(0);
    let mut slots: Vec<Option<Cell>> = vec![None; total];
    std::thread::scope(|scope| {
        let (tx, rx) = mpsc::channel::<(usize, Cell)>();
        for _ in 0..threads.clamp(1, total.max(1)) {
            let (tx, next, sweep) = (tx.clone(), &next, &sweep);
            scope.spawn(move || loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                // The receiver lives until every sender is gone, so a send fails only if the
                // calling thread panicked; then there is nobody to give the cell to.
                if i >= total || tx.send((i, sweep.run_cell(i))).is_err() {
                    break;
                }
            });
        }
        drop(tx);
        for (done, (i, cell)) in rx.iter().enumerate() {
            slots[i] = Some(cell);
            progress(Progress {
                done: done + 1,
                total,
            });
        }
    });
    let cells = slots
        .into_iter()
        .map(|c| c.expect("every index below total was taken by a worker, and a worker's panic would have ended the scope"))
        .collect();
    Ok(sweep.finish(cells))
}
