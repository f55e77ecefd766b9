//! The control core through the command line: `torqued model`, `torqued reproduce`,
//! `torqued tune` and `torqued sweep` (and the sweep's thread pool under it). The core's own tests (dynamics,
//! fractional operators, simulator, sweeps) are in `crates/torqued-core/tests/core/`, built
//! without the server's dependencies.
//!
//! One test binary per theme (a link each against tonic, SQLite, PostgreSQL and ring is what
//! makes a build slow); each file of this folder is a module.

mod cli_model;
mod cli_reproduce;
mod cli_sweep;
mod cli_tune;
mod sweep_pool;
