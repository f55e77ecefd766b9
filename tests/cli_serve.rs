//! `torqued serve` as a process: it prints its address, answers gRPC, refuses non-loopback
//! addresses without --insecure, and stops on SIGTERM.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use torqued::proto::v1 as pb;
use torqued::proto::v1::control_service_client::ControlServiceClient;

#[test]
fn refuses_a_non_loopback_address_without_insecure() {
    let out = common::torqued(&["serve", "--listen", "0.0.0.0:0"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("listen 0.0.0.0:0: not a loopback address"),
        "{err}"
    );
}

#[test]
fn serves_on_an_ephemeral_port_and_stops_on_sigterm() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_torqued"))
        .args(["serve", "--listen", "127.0.0.1:0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .trim()
        .strip_prefix("torqued serve: listening on ")
        .expect(&line)
        .to_string();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let echoed = rt.block_on(async {
        let mut client = ControlServiceClient::connect(format!("http://{addr}"))
            .await
            .unwrap();
        client
            .echo(pb::EchoRequest {
                payload: b"ping".to_vec(),
            })
            .await
            .unwrap()
            .into_inner()
            .payload
    });
    assert_eq!(echoed, b"ping");
    // SIGTERM: a clean stop, exit code 0, within a bounded time.
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    for _ in 0..200 {
        if let Some(status) = child.try_wait().unwrap() {
            assert!(status.success(), "exit status {status}");
            return;
        }
        std::thread::sleep(Duration::from_millis(25));
    }
    let _ = child.kill();
    panic!("torqued serve did not stop within 5 s of SIGTERM");
}
