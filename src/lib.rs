//! torqued: the DFONTSM-STA sliding-mode controller of Hu et al. (2022) and its baselines as a
//! service, with the edge agent that drives a real arm's EPOS4 drives and an experiment queue.
//!
//! The layout shows the direction of every dependency (ARCHITECTURE.md draws it):
//!
//! - the control core is its own crate, `torqued-core` (re-exported here module by module:
//!   [`model`], [`dynamics`], [`control`], [`session`], …): no I/O, no async;
//! - the drive layer is `torqued-canopen` ([`canopen`], [`cia402`], [`epos4`], [`drive`]):
//!   sans-IO protocol code;
//! - this crate holds the edges: [`wire`] (the generated proto and its conversions), [`server`]
//!   (the gRPC handlers), [`experiment`] (queue, stores, scheduler, arm orchestration),
//!   [`edge`] (the agent next to the arm: transports, cycle, link), [`telemetry`] (counters,
//!   histograms, Prometheus), [`tune`] (CMA-ES over the core's tuning problem), [`client`] and
//!   [`sweep_pool`] (a sweep's cells on the machine's cores).

// No unwrap() in library code (CODE_STYLE.md): a value that cannot be absent says why with
// expect(), everything else is an error the caller handles.
#![cfg_attr(not(test), deny(clippy::unwrap_used))]
// Index loops mirror the equations (M_ij, q_i) and read better than zipped iterators here.
#![allow(clippy::needless_range_loop)]

// The control core, under the paths the project has always used.
pub use torqued_core::{
    closed_loop, control, differentiator, dynamics, figures, fractional, kinematics, linalg, math,
    model, model_file, reproduce, safety, session, sim, sweep, trajectory, tuning,
};
// The drive layer.
pub use torqued_canopen::{canopen, cia402, drive, epos4};

pub mod affinity;
pub mod client;
pub mod config_file;
pub mod edge;
pub mod experiment;
pub mod http;
pub mod runtime_threads;
pub mod server;
pub mod sweep_pool;
pub mod telemetry;
pub mod tune;
pub mod unix_stream;
pub mod wire;
