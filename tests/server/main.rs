//! The server from outside: the ControlService over gRPC (sessions, streams, security, message properties), the framed Control stream, `torqued serve`, `health`, `loadgen`, and the deployment files.
//!
//! One test binary per theme (a link each against tonic, SQLite, PostgreSQL and ring is what
//! makes a build slow); each file of this folder is a module.

#[path = "../common/mod.rs"]
mod common;

mod cli_loadgen;
mod cli_serve;
mod deploy_files;
mod frames;
mod grpc_batch;
mod grpc_security;
mod grpc_service;
mod limits;
mod proptest_messages;
