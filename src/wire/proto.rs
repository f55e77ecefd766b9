//! The generated `torqued.v1` messages and services (from `proto/torqued/v1/*.proto`).

#![allow(clippy::all, missing_docs)]

/// `torqued.v1`.
pub mod v1 {
    tonic::include_proto!("torqued.v1");
}

/// The server's side of `torqued.v1.ControlService` again, with the Control and ControlBatch
/// streams' messages from [`super::stream_messages`] (see `build.rs`); every other type is
/// [`v1`]'s.
pub mod server_v1 {
    include!(concat!(env!("OUT_DIR"), "/server/torqued.v1.rs"));
}

/// The encoded file descriptor set of the API, for gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/torqued_descriptor.bin"));
