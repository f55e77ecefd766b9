//! The generated `torqued.v1` messages and services (from `proto/torqued/v1/*.proto`).

#![allow(clippy::all, missing_docs)]

/// `torqued.v1`.
pub mod v1 {
    tonic::include_proto!("torqued.v1");
}

/// The encoded file descriptor set of the API, for gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/torqued_descriptor.bin"));
