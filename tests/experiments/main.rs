//! The experiment queue: the ExperimentService, runs on an arm through its agent (and when they fail), durability across a SIGKILL, the PostgreSQL store (`--ignored`, needs a server: `bash .ci/run` starts one), and the `experiment` / `demo` commands.
//!
//! One test binary per theme (a link each against tonic, SQLite, PostgreSQL and ring is what
//! makes a build slow); each file of this folder is a module.

#[path = "../common/mod.rs"]
mod common;

mod arm;
mod arm_access;
mod arm_failures;
mod cli;
mod durability;
mod postgres;
mod service;
mod tuning;
