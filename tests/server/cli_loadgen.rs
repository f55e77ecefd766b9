//! `torqued loadgen` as a process: it starts its own server child, drives it, and prints one JSON
//! object with the documented keys. Only counts are asserted (every sample answered, in order);
//! latencies are measured by the tool, never asserted by a test.

use crate::common;
#[test]
fn a_short_run_prints_one_json_object_with_every_sample_answered() {
    let out = common::torqued(&[
        "loadgen",
        "--sessions",
        "2",
        "--rate",
        "200",
        "--duration",
        "0.5",
        "--json",
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        stdout.trim().lines().count(),
        1,
        "exactly one line: {stdout}"
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    for key in ["rtt_us", "echo_rtt_us", "tcp_rtt_us"] {
        for p in ["p50", "p90", "p99", "p999", "max"] {
            let x = v[key][p]
                .as_f64()
                .unwrap_or_else(|| panic!("{key}.{p} in {v}"));
            assert!(x > 0.0, "{key}.{p} = {x}");
        }
        assert!(v[key]["p50"].as_f64() <= v[key]["max"].as_f64());
    }
    assert_eq!(v["sent"], 200, "2 sessions × 200 Hz × 0.5 s");
    assert_eq!(v["received"], 200);
    assert_eq!(v["lost"], 0);
    assert_eq!(v["reordered"], 0);
    assert_eq!(v["rejected"], 0);
    assert_eq!(v["echo_lost"], 0);
    assert_eq!(
        v["tcp_lost"], 0,
        "the floor's ping-pong answered every frame"
    );
    for r in [
        "control_over_echo_p50",
        "echo_over_tcp_p50",
        "control_over_tcp_p50",
        "control_over_echo_p99",
        "echo_over_tcp_p99",
        "control_over_tcp_p99",
    ] {
        let x = v["ratios"][r]
            .as_f64()
            .unwrap_or_else(|| panic!("ratios.{r} in {v}"));
        assert!(x.is_finite() && x > 0.0, "ratios.{r} = {x}");
    }
    // 0.5 s at the default 1 s slice: one slice of each phase.
    assert_eq!(v["slices"], 1);
    assert!(v["late"].as_u64().is_some());
    assert!(v["achieved_hz"].as_f64().unwrap() > 0.0);
    // Without --unix, none of its keys.
    let keys = v.as_object().unwrap();
    assert!(
        keys.keys().all(|k| !k.starts_with("unix")),
        "no unix keys by default: {v}"
    );
    assert!(v["ratios"]
        .as_object()
        .unwrap()
        .keys()
        .all(|k| !k.starts_with("unix")));
}

#[test]
fn batch_puts_each_connections_sessions_on_one_stream_and_answers_every_sample() {
    // With --unix, also over the socket and in a framed batch per connection.
    let out = common::torqued(&[
        "loadgen",
        "--unix",
        "--sessions",
        "5",
        "--connections",
        "2",
        "--batch",
        "--rate",
        "200",
        "--duration",
        "0.5",
        "--json",
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["batch"], true);
    assert_eq!(
        v["streams"], 2,
        "a ControlBatch stream per connection (3 + 2 sessions)"
    );
    assert_eq!(v["sent"], 500, "5 sessions × 200 Hz × 0.5 s");
    assert_eq!(v["received"], 500);
    assert_eq!(v["lost"], 0);
    assert_eq!(v["reordered"], 0);
    assert_eq!(v["rejected"], 0);
    assert_eq!(v["echo_lost"], 0);
    assert_eq!(v["tcp_lost"], 0);
    for (sent, received, lost) in [
        ("unix_sent", "unix_received", "unix_lost"),
        (
            "unix_frames_sent",
            "unix_frames_received",
            "unix_frames_lost",
        ),
    ] {
        assert_eq!(v[sent], 500, "{sent} in {v}");
        assert_eq!(v[received], 500, "{received} in {v}");
        assert_eq!(v[lost], 0, "{lost} in {v}");
    }
    assert_eq!(v["unix_frames_reordered"], 0);
    for key in [
        "server_cpu_us_per_sample",
        "echo_server_cpu_us_per_sample",
        "unix_frames_server_cpu_us_per_sample",
    ] {
        assert!(v[key].as_f64().is_some_and(|x| x >= 0.0), "{key} in {v}");
    }
}

#[test]
fn unix_adds_the_three_phases_over_unix_sockets_and_the_framed_stream_in_the_same_run() {
    let out = common::torqued(&[
        "loadgen",
        "--unix",
        "--sessions",
        "2",
        "--rate",
        "200",
        "--duration",
        "1",
        "--slice",
        "0.5",
        "--json",
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    for key in [
        "rtt_us",
        "echo_rtt_us",
        "tcp_rtt_us",
        "unix_rtt_us",
        "unix_echo_rtt_us",
        "unix_floor_rtt_us",
        "unix_frames_rtt_us",
    ] {
        for p in ["p50", "p90", "p99", "p999", "max"] {
            let x = v[key][p]
                .as_f64()
                .unwrap_or_else(|| panic!("{key}.{p} in {v}"));
            assert!(x > 0.0, "{key}.{p} = {x}");
        }
    }
    let target = v["unix_target"].as_str().unwrap();
    assert!(target.starts_with("unix:"), "{target}");
    // Two slices of each of the seven phases, every sample answered on every transport.
    assert_eq!(v["slices"], 2);
    assert_eq!(v["sent"], 400, "2 sessions × 200 Hz × 1 s");
    assert_eq!(v["received"], 400);
    assert_eq!(v["unix_sent"], 400);
    assert_eq!(v["unix_received"], 400);
    assert_eq!(v["unix_frames_sent"], 400);
    assert_eq!(v["unix_frames_received"], 400);
    for zero in [
        "lost",
        "reordered",
        "rejected",
        "echo_lost",
        "tcp_lost",
        "unix_lost",
        "unix_reordered",
        "unix_rejected",
        "unix_echo_lost",
        "unix_floor_lost",
        "unix_frames_lost",
        "unix_frames_reordered",
        "unix_frames_rejected",
    ] {
        assert_eq!(v[zero], 0, "{zero} in {v}");
    }
    assert!(v["unix_late"].as_u64().is_some());
    for r in [
        "control_over_tcp_p50",
        "unix_control_over_unix_echo_p50",
        "unix_echo_over_unix_floor_p50",
        "unix_control_over_unix_floor_p50",
        "unix_control_over_control_p50",
        "unix_floor_over_tcp_p50",
        "unix_control_over_unix_echo_p99",
        "unix_echo_over_unix_floor_p99",
        "unix_control_over_unix_floor_p99",
        "unix_control_over_control_p99",
        "unix_floor_over_tcp_p99",
        "unix_frames_over_unix_floor_p50",
        "unix_frames_over_unix_control_p50",
        "unix_frames_over_unix_floor_p99",
        "unix_frames_over_unix_control_p99",
    ] {
        let x = v["ratios"][r]
            .as_f64()
            .unwrap_or_else(|| panic!("ratios.{r} in {v}"));
        assert!(x.is_finite() && x > 0.0, "ratios.{r} = {x}");
    }
    // The run's sockets are gone with it.
    let dir = std::path::Path::new(target.trim_start_matches("unix:"))
        .parent()
        .unwrap();
    assert!(!dir.exists(), "{} left behind", dir.display());
}

#[test]
fn bad_arguments_name_the_flag() {
    for (args, flag) in [
        (&["loadgen", "--sessions", "0"][..], "--sessions"),
        (&["loadgen", "--rate", "0.5"][..], "--rate"),
        (&["loadgen", "--duration=-1"][..], "--duration"),
        (
            &["loadgen", "--sessions", "2", "--connections", "3"][..],
            "--connections",
        ),
        (
            &["loadgen", "--unix", "--target", "http://127.0.0.1:1"][..],
            "--unix",
        ),
        (
            &[
                "loadgen",
                "--sessions",
                "130",
                "--connections",
                "2",
                "--batch",
            ][..],
            "--batch",
        ),
    ] {
        let out = common::torqued(args);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(flag), "{args:?}: {err}");
    }
}
