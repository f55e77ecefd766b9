//! `torqued serve` as a process: it prints its address, answers gRPC, refuses non-loopback
//! addresses without TLS and tokens (or --insecure), reads its config file (errors with file and
//! line), and stops on SIGTERM.

use crate::common;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use torqued::wire::proto::v1 as pb;
use torqued::wire::proto::v1::control_service_client::ControlServiceClient;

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
fn a_repeated_listen_serves_tcp_and_a_unix_socket_alike_and_checks_each() {
    let dir = std::env::temp_dir().join(format!("torqued-cli-serve-two-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let sock = dir.join("torqued.sock");
    let unix = format!("unix:{}", sock.display());
    let mut child = Command::new(env!("CARGO_BIN_EXE_torqued"))
        .args(["serve", "--listen", "127.0.0.1:0", "--listen", &unix])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // One line per address, in the order given.
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut addrs = Vec::new();
    for _ in 0..2 {
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        let a = line
            .trim()
            .strip_prefix("torqued serve: listening on ")
            .unwrap_or_else(|| panic!("no address in {line:?}"));
        addrs.push(a.to_string());
    }
    assert!(addrs[0].starts_with("127.0.0.1:"), "{addrs:?}");
    assert_eq!(addrs[1], unix);
    for url in [format!("http://{}", addrs[0]), unix.clone()] {
        let out = common::torqued(&["health", "--url", &url]);
        assert!(
            out.status.success(),
            "{url}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let _ = child.kill();
    let _ = child.wait();
    // The second address is held to the exposure rule like the first.
    let out = common::torqued(&["serve", "--listen", "127.0.0.1:0", "--listen", "0.0.0.0:0"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("listen 0.0.0.0:0: not a loopback address"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn serves_on_an_ephemeral_port_and_stops_on_sigterm() {
    let (mut child, addr) = spawn_server(&["--listen", "127.0.0.1:0"]);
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

/// Starts `torqued serve` with `args`; returns the child and its address.
fn spawn_server(args: &[&str]) -> (std::process::Child, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_torqued"))
        .arg("serve")
        .args(args)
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
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();
    (child, addr)
}

#[test]
fn a_config_file_turns_on_tokens_and_its_errors_carry_file_and_line() {
    let dir = std::env::temp_dir().join(format!("torqued-cli-serve-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[server]\nmax_sessions = 0\n").unwrap();
    let out = common::torqued(&["serve", "--config", bad.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("{}:2: server.max_sessions", bad.display())),
        "{err}"
    );
    let good = dir.join("good.toml");
    std::fs::write(
        &good,
        "[server]\nlisten = \"127.0.0.1:0\"\n\n[[tokens]]\nprincipal = \"ci\"\n\
         token = \"ci-token-0123456789abcdef\"\n",
    )
    .unwrap();
    let (mut child, addr) = spawn_server(&["--config", good.to_str().unwrap()]);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (refused, listed) = rt.block_on(async {
        use torqued::client::{Client, ClientConfig};
        let url = format!("http://{addr}");
        let mut anonymous = Client::connect(&ClientConfig::plaintext(&url))
            .await
            .unwrap();
        let refused = anonymous.list_sessions().await.unwrap_err().code();
        let mut ci =
            Client::connect(&ClientConfig::plaintext(&url).with_token("ci-token-0123456789abcdef"))
                .await
                .unwrap();
        (refused, ci.list_sessions().await.map(|l| l.len()))
    });
    // The CLI takes the token from a file (a --token shows in `ps`) or the environment.
    let token_file = dir.join("ci.token");
    std::fs::write(&token_file, "ci-token-0123456789abcdef\n").unwrap();
    let url = format!("http://{addr}");
    let with_file = common::torqued(&[
        "experiment",
        "list",
        "--server",
        &url,
        "--token-file",
        token_file.to_str().unwrap(),
    ]);
    let without = common::torqued(&["experiment", "list", "--server", &url]);
    let _ = child.kill();
    let _ = child.wait();
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(refused, tonic::Code::Unauthenticated);
    assert_eq!(listed.unwrap(), 0);
    // This server runs no experiments: with the token the call gets that far (past the
    // authentication), without it the server refuses to say.
    let with_file = String::from_utf8_lossy(&with_file.stderr).to_string();
    let without = String::from_utf8_lossy(&without.stderr).to_string();
    assert!(with_file.contains("experiments are off"), "{with_file}");
    assert!(!without.contains("experiments are off"), "{without}");
}

#[test]
fn health_answers_for_a_serving_server_and_fails_clearly_without_one() {
    let (mut child, addr) = spawn_server(&["--listen", "127.0.0.1:0"]);
    let url = format!("http://{addr}");
    let out = common::torqued(&["health", "--url", &url]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("serving"));
    let out = common::torqued(&["health", "--url", &url, "--service", "no.such.Service"]);
    assert!(!out.status.success());
    let _ = child.kill();
    let _ = child.wait();
    let out = common::torqued(&["health", "--url", &url, "--timeout-s", "5"]);
    assert!(!out.status.success(), "a dead server is not healthy");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&url), "{err}");
}

#[test]
fn cpus_pins_every_thread_of_the_server_and_a_core_the_host_lacks_is_refused() {
    let core = *torqued::affinity::current_thread_cores()
        .unwrap()
        .last()
        .unwrap();
    let (mut child, url) = common::serve(
        &["--cpus".as_ref(), core.to_string().as_ref()],
        Stdio::null(),
    );
    // Serving, so the runtime's workers and the connection threads exist by now.
    let out = common::torqued(&["health", "--url", &url]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let tasks = std::path::PathBuf::from(format!("/proc/{}/task", child.id()));
    let mut threads = 0;
    for task in std::fs::read_dir(&tasks).unwrap() {
        let status = std::fs::read_to_string(task.unwrap().path().join("status")).unwrap();
        let allowed = status
            .lines()
            .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
            .unwrap()
            .trim()
            .to_string();
        assert_eq!(allowed, core.to_string(), "{status}");
        threads += 1;
    }
    assert!(threads > 1, "only {threads} thread");
    let _ = child.kill();
    let _ = child.wait();
    // The last core a CPU set can name (no machine this runs on has it), alone and beside a
    // core the host has: that one is not kept while the other is dropped silently.
    for (list, reason) in [
        ("1023".to_string(), "the host refused cores [1023]"),
        (
            format!("{core},1023"),
            "cores [1023] are not online or not allowed to this process",
        ),
    ] {
        let out = common::torqued(&["serve", "--listen", "127.0.0.1:0", "--cpus", &list]);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(&format!("--cpus {list}: cannot run on these cores"))
                && err.contains(reason),
            "{err}"
        );
    }
}
