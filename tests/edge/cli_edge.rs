//! `torqued edge bus-load`: the worst-case load of the cyclic exchange, as a process.

use crate::common;
#[test]
fn bus_load_of_four_drives_matches_the_worst_case_formula() {
    let out = common::torqued(&[
        "edge", "bus-load", "--drives", "4", "--rate", "1000", "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // SYNC 55 + 4 × (RPDO 4 B: 95 + two TPDOs 6 B: 115 each).
    assert_eq!(v["bits_per_cycle"], 1355);
    assert!((v["load_percent"].as_f64().unwrap() - 135.5).abs() < 1e-9);
    assert_eq!(v["verdict"], "refuse");
    let out = common::torqued(&["edge", "bus-load", "--rate", "500", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["verdict"], "warn");
}

#[test]
fn bad_bus_parameters_name_the_flag() {
    for (args, flag) in [
        (&["edge", "bus-load", "--drives", "0"][..], "--drives"),
        (
            &["edge", "bus-load", "--bitrate", "2000000"][..],
            "--bitrate",
        ),
        (&["edge", "bus-load", "--rate", "0"][..], "--rate"),
    ] {
        let out = common::torqued(args);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(flag), "{args:?}: {err}");
    }
}

#[test]
fn the_example_edge_configs_check_and_a_bad_one_names_file_line_and_key() {
    let root = env!("CARGO_MANIFEST_DIR");
    for name in ["edge-epos4.toml", "edge-sim.toml"] {
        let path = format!("{root}/examples/{name}");
        let out = common::torqued(&["edge", "check", "--config", &path]);
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            stdout.contains(": ok — ") && stdout.contains("4 joints"),
            "{stdout}"
        );
        let out = common::torqued(&["edge", "bus-load", "--config", &path, "--json"]);
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(
            v["bits_per_cycle"], 1355,
            "{name}: four drives, full feedback"
        );
    }
    let text = std::fs::read_to_string(format!("{root}/examples/edge-epos4.toml")).unwrap();
    let bad = text.replacen("direction = -1.0", "direction = 0.5", 1);
    let dir = std::env::temp_dir().join(format!("torqued-edge-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.toml");
    std::fs::write(&path, &bad).unwrap();
    let out = common::torqued(&["edge", "check", "--config", path.to_str().unwrap()]);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    // The line of the second [[joint]] header (joint[1]).
    let line = bad
        .lines()
        .enumerate()
        .filter(|(_, l)| *l == "[[joint]]")
        .nth(1)
        .unwrap()
        .0
        + 1;
    assert!(
        err.contains(&format!(
            "bad.toml:{line}: joint[1].direction: must be 1 or -1"
        )),
        "{err}"
    );
}
