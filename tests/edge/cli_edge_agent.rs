//! `torqued edge run` as a process, on the `sim` transport, against a `torqued serve` process:
//! the operator's commands, and the safe stop when the server dies (no re-enable until an
//! arm, even after the server is back).

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::common;
struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts the binary with `args`; returns the child and the first stdout line.
fn spawn(args: &[&str], log: &std::path::Path) -> (Killed, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_torqued"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::from(std::fs::File::create(log).unwrap()))
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    (Killed(child), line.trim().to_string())
}

fn status(agent: &str) -> serde_json::Value {
    let out = common::torqued(&["edge", "status", "--agent", agent]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Polls the status until `pred` holds (at most 60 s: this machine may be slow).
fn wait_for(
    agent: &str,
    what: &str,
    pred: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let until = Instant::now() + Duration::from_secs(60);
    loop {
        let s = status(agent);
        if pred(&s) {
            return s;
        }
        assert!(Instant::now() < until, "never {what}: {s}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn operator(agent: &str, cmd: &str) {
    let out = common::torqued(&["edge", cmd, "--agent", agent]);
    assert!(
        out.status.success(),
        "{cmd}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn the_agent_stops_when_the_server_dies_and_waits_for_an_arm() {
    stops_when_the_server_dies_and_waits_for_an_arm(false);
}

/// The same on the server's Unix socket, where the agent's stream is framed (a unix: url's
/// default): the server's death is seen on that stream too, and the link resumes on it.
#[test]
fn the_agent_on_a_framed_stream_stops_when_the_server_dies_and_waits_for_an_arm() {
    stops_when_the_server_dies_and_waits_for_an_arm(true);
}

fn stops_when_the_server_dies_and_waits_for_an_arm(unix: bool) {
    let dir = std::env::temp_dir().join(format!(
        "torqued-cli-edge-{}-{}",
        std::process::id(),
        if unix { "unix" } else { "tcp" }
    ));
    std::fs::create_dir_all(&dir).unwrap();
    let listen = if unix {
        format!("unix:{}", dir.join("torqued.sock").display())
    } else {
        "127.0.0.1:0".to_string()
    };
    let (server, line) = spawn(&["serve", "--listen", &listen], &dir.join("serve1.log"));
    let server_addr = line
        .strip_prefix("torqued serve: listening on ")
        .unwrap_or_else(|| panic!("{line}"))
        .to_string();
    let url = if unix {
        server_addr.clone()
    } else {
        format!("http://{server_addr}")
    };
    let example = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/edge-sim.toml"
    ))
    .unwrap();
    // Lockstep: the cycle waits for each answer, so a loaded machine cannot cause misses.
    let config = example
        .replace(
            "url = \"http://127.0.0.1:50051\"",
            &format!("url = \"{url}\""),
        )
        .replace(
            "control_listen = \"127.0.0.1:9310\"",
            "control_listen = \"127.0.0.1:0\"",
        )
        .replace("lockstep = false", "lockstep = true");
    assert!(config.contains("lockstep = true") && config.contains("127.0.0.1:0\""));
    let path = dir.join("edge.toml");
    std::fs::write(&path, config).unwrap();
    let (mut agent, line) = spawn(
        &["edge", "run", "--config", path.to_str().unwrap()],
        &dir.join("edge.log"),
    );
    let agent_addr = line
        .rsplit("control endpoint on ")
        .next()
        .filter(|_| line.starts_with("torqued edge: 4 drives ready"))
        .unwrap_or_else(|| panic!("{line}"))
        .to_string();

    let s = wait_for(&agent_addr, "linked", |s| s["link_up"] == true);
    assert_eq!(s["phase"], "disarmed", "never armed by itself: {s}");
    operator(&agent_addr, "arm");
    wait_for(&agent_addr, "running", |s| s["phase"] == "running");

    // A server that hangs (SIGSTOP: alive, silent) is lost as a dead one is, within the
    // link's silence limit (2 s), not at gRPC's keepalive (10–30 s) or never (a framed stream
    // has no keepalive).
    let signal = |sig: &str, pid: u32| {
        assert!(Command::new("kill")
            .args([sig, &pid.to_string()])
            .status()
            .unwrap()
            .success());
    };
    let hung_at = Instant::now();
    signal("-STOP", server.0.id());
    let s = wait_for(&agent_addr, "stopped by a silent server", |s| {
        s["phase"] == "stopped" && s["link_up"] == false
    });
    assert_eq!(s["stop_reason"], "the server stream was lost", "{s}");
    assert!(
        hung_at.elapsed() < Duration::from_secs(10),
        "noticed after {:?}",
        hung_at.elapsed()
    );
    signal("-CONT", server.0.id());
    drop(server);
    assert!(s["applied_nm"]
        .as_array()
        .unwrap()
        .iter()
        .all(|t| t.as_f64() == Some(0.0)));

    // The server comes back on the same address: the link resumes, the arm does not.
    let (_server, _) = spawn(
        &["serve", "--listen", &server_addr],
        &dir.join("serve2.log"),
    );
    wait_for(&agent_addr, "relinked", |s| s["link_up"] == true);
    std::thread::sleep(Duration::from_millis(300));
    let s = status(&agent_addr);
    assert_eq!(s["phase"], "stopped", "re-enabled by itself: {s}");
    operator(&agent_addr, "arm");
    wait_for(&agent_addr, "running again", |s| s["phase"] == "running");
    operator(&agent_addr, "stop");
    let s = wait_for(&agent_addr, "stopped by the operator", |s| {
        s["phase"] == "stopped"
    });
    assert_eq!(s["stop_reason"], "stopped by the operator");

    // SIGTERM: a clean exit.
    let pid = agent.0.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    let until = Instant::now() + Duration::from_secs(30);
    let code = loop {
        if let Some(c) = agent.0.try_wait().unwrap() {
            break c;
        }
        assert!(Instant::now() < until, "the agent did not exit on SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(code.success(), "{code:?}");
    // Which stream the link was on, as its log says at each attach.
    let log = without_ansi(&std::fs::read_to_string(dir.join("edge.log")).unwrap());
    let attached: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("Control stream attached"))
        .collect();
    assert!(attached.len() >= 2, "attached once per server: {log}");
    let framed = if unix { "framed=true" } else { "framed=false" };
    assert!(attached.iter().all(|l| l.contains(framed)), "{attached:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_edge_config_names_file_line_and_key_and_a_dead_agent_is_a_clear_error() {
    let dir = std::env::temp_dir().join(format!("torqued-cli-edge-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let example = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/edge-epos4.toml"
    ))
    .unwrap();
    let bad = example.replace("rt_priority = 80", "rt_priority = 120");
    assert_ne!(bad, example);
    let path = dir.join("bad.toml");
    std::fs::write(&path, &bad).unwrap();
    let out = common::torqued(&["edge", "run", "--config", path.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    let line = bad
        .lines()
        .position(|l| l.contains("rt_priority = 120"))
        .unwrap()
        + 1;
    assert!(
        err.contains(&format!("{}:{line}: agent.rt_priority", path.display())),
        "{err}"
    );
    // lockstep on a real bus is refused.
    let bad = example.replace("lock_memory = true", "lock_memory = true\nlockstep = true");
    std::fs::write(&path, &bad).unwrap();
    let out = common::torqued(&["edge", "check", "--config", path.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("agent.lockstep: only with transport = \"sim\""),
        "{err}"
    );
    // Cores the host lacks are refused before anything starts.
    let sim = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/edge-sim.toml");
    let out = common::torqued(&["edge", "run", "--config", sim, "--cpus", "1023"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--cpus 1023: cannot run on these cores"),
        "{err}"
    );
    // Nothing listens on port 9 of loopback.
    let out = common::torqued(&["edge", "status", "--agent", "127.0.0.1:9"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("is `torqued edge run` running there?"),
        "{err}"
    );
}

/// A log's text without its colour codes (ESC [ … m).
fn without_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for d in chars.by_ref() {
                if d == 'm' {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}
