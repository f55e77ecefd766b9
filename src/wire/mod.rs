//! The wire: the `torqued.v1` messages as generated from `proto/` ([`proto`]), their conversion
//! to and from the core's types ([`convert`], every error a [`convert::FieldError`] naming the
//! field), the message size limit every client and server shares, arm names ([`arm_name`]),
//! how long a run on an arm may take ([`run_timing`]) and the framed Control stream's format for
//! clients on the server's host ([`frames`]).
//!
//! Both sides of every gRPC connection use this module: the server (`crate::server`), the Rust
//! client (`crate::client`), the edge agent (`crate::edge`) and the experiment planner
//! (`crate::experiment`). It knows tonic only through the generated code; it has no handlers.

pub mod arm_name;
pub mod convert;
pub mod frames;
pub mod proto;
pub mod run_timing;
pub mod stream_messages;

/// Largest message a client or server may send or accept (a TOML model or a long waypoint list
/// fits easily).
pub const MAX_MESSAGE_BYTES: usize = 1 << 20;

/// `unix:PATH` (a Unix domain socket, for a server and an agent on one host) → the path; any
/// other address is not one. The server listens on it and the client connects to it.
pub fn unix_path(addr: &str) -> Option<std::path::PathBuf> {
    addr.strip_prefix("unix:")
        .filter(|p| !p.is_empty())
        .map(std::path::PathBuf::from)
}
