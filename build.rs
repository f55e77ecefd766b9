//! Generates the gRPC code from `proto/` without a system `protoc` (protox parses the files), and
//! writes the file descriptor set for reflection.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = [
        "proto/torqued/v1/control.proto",
        "proto/torqued/v1/experiment.proto",
        "proto/torqued/v1/agent.proto",
    ];
    for p in protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("torqued_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    tonic_prost_build::configure().compile_fds(fds.clone())?;

    // The server's side of ControlService once more, in a module of its own, with the four
    // messages of its two hot streams read and written by `wire::stream_messages` (which reuse
    // their buffers from sample to sample) instead of prost's generated types; every other
    // message is the one generated above. Clients keep the generated types: the bytes are the
    // same.
    let server_out = out.join("server");
    std::fs::create_dir_all(&server_out)?;
    let messages = "crate::wire::stream_messages";
    tonic_prost_build::configure()
        .build_client(false)
        .build_server(true)
        .out_dir(&server_out)
        .extern_path(".torqued.v1", "crate::wire::proto::v1")
        .extern_path(
            ".torqued.v1.ControlRequest",
            format!("{messages}::ControlRequestIn"),
        )
        .extern_path(
            ".torqued.v1.ControlResponse",
            format!("{messages}::ControlResponseOut"),
        )
        .extern_path(
            ".torqued.v1.BatchRequest",
            format!("{messages}::BatchRequestIn"),
        )
        .extern_path(
            ".torqued.v1.BatchResponse",
            format!("{messages}::BatchResponseOut"),
        )
        .compile_fds(fds)?;
    Ok(())
}
