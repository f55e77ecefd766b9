//! `torqued edge bus-load`: the worst-case load of the cyclic exchange, as a process.

mod common;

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
