//! `torqued sweep` end to end: the JSON contract, the zero-delay point against `reproduce`, the
//! same bytes on one thread or two, the files written, bad input refused naming the flag.

use std::process::Command;

fn torqued(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_torqued"))
        .args(args)
        .output()
        .unwrap()
}

fn json(args: &[&str]) -> serde_json::Value {
    let out = torqued(args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn json_is_the_grid_in_order_and_its_zero_delay_point_is_reproduce() {
    let args = [
        "sweep",
        "--param",
        "delay-periods=0:1:1",
        "--duration",
        "0.5",
        "--json",
    ];
    let v = json(&args);
    assert_eq!(v["case"], "paper-benchmark");
    assert_eq!(v["model"], "paper-arm");
    assert_eq!(v["sensor"], "ideal");
    assert_eq!(v["gains"], "paper-sim");
    assert_eq!(v["duration_s"], 0.5);
    assert_eq!(v["axes"][0]["param"], "delay-periods");
    assert_eq!(v["axes"][0]["values"], serde_json::json!([0.0, 1.0]));
    let ids = ["dfontsm_sta", "fontsm_sta", "fontsm"];
    assert_eq!(v["controllers"], serde_json::json!(ids));
    let cells = v["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 6);
    for (i, c) in cells.iter().enumerate() {
        assert_eq!(c["point"], i / 3);
        assert_eq!(c["controller"], ids[i % 3]);
        assert_eq!(c["values"]["delay-periods"], [0.0, 1.0][i / 3]);
        assert_eq!(c["status"], "ran");
    }
    // With no delay a cell is the plain run: reproduce's figures, to the last bit.
    let r = json(&["reproduce", "--duration", "0.5", "--json"]);
    for (i, id) in ids.iter().enumerate() {
        for key in [
            "terminal_rmse_mm",
            "chattering_nm",
            "chattering_after_1s_nm",
            "joint_rmse_deg",
            "convergence_s",
        ] {
            assert_eq!(cells[i]["figures"][key], r["runs"][id][key], "{id}.{key}");
        }
        // A period of delay changes the run.
        assert_ne!(
            cells[3 + i]["figures"]["terminal_rmse_mm"],
            r["runs"][id]["terminal_rmse_mm"]
        );
    }
    // The threads change the wall time, nothing else.
    let one = torqued(&[&args[..], &["--threads", "1"]].concat());
    let two = torqued(&[&args[..], &["--threads", "2"]].concat());
    assert!(one.status.success() && two.status.success());
    assert_eq!(one.stdout, two.stdout);
}

#[test]
fn out_writes_the_csv_and_a_png_per_metric_in_one_and_two_dimensions() {
    let dir = std::env::temp_dir().join(format!("torqued-sweep-{}", std::process::id()));
    let d = dir.to_str().unwrap();
    let out = torqued(&[
        "sweep",
        "--param",
        "mismatch-pct=-10,10",
        "--param2",
        "delay-periods=0,0.5",
        "--sensor",
        "hall",
        "--duration",
        "0.3",
        "--out",
        d,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    assert!(
        header.starts_with(
            "mismatch_pct,delay_periods,controller,status,terminal_rmse_x_mm,terminal_rmse_y_mm,\
             terminal_rmse_z_mm,terminal_rmse_distance_mm,chattering_max_nm"
        ),
        "{header}"
    );
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 2 * 2 * 3, "one row per point × controller");
    assert!(rows[0].starts_with("-10,0,dfontsm_sta,ran,"), "{}", rows[0]);
    assert!(rows[11].starts_with("10,0.5,fontsm,ran,"), "{}", rows[11]);
    let columns = header.split(',').count();
    for r in &rows {
        assert_eq!(r.split(',').count(), columns, "{r}");
    }
    for f in [
        "terminal_rmse.png",
        "chattering.png",
        "chattering_after_1s.png",
    ] {
        let bytes = std::fs::read(dir.join(f)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{f} is not a PNG");
    }
    let _ = std::fs::remove_dir_all(&dir);
    let out = torqued(&[
        "sweep",
        "--param",
        "disturbance-nm=0,1",
        "--duration",
        "0.3",
        "--out",
        d,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("Terminal RMSE (distance)"), "{text}");
    for f in [
        "terminal_rmse.png",
        "chattering.png",
        "chattering_after_1s.png",
    ] {
        assert!(dir.join(f).exists(), "{f}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_arguments_are_refused_with_the_flag_named() {
    let refused = |args: &[&str], expected: &str| {
        let out = torqued(&[&["sweep", "--duration", "0.1"], args].concat());
        assert!(!out.status.success(), "{args:?} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(expected), "{args:?}: {err}");
    };
    refused(
        &["--param", "delay-periods=0:3:0"],
        "--param: delay-periods=0:3:0: STEP must be > 0, got 0",
    );
    refused(
        &[
            "--param",
            "delay-periods=0:1:1",
            "--param2",
            "mismatch-pct=-100:0:10",
        ],
        "--param2: mismatch-pct=-100:0:10: mismatch-pct must be > -100, got -100",
    );
    refused(
        &["--param", "delay-periods=0", "--param2", "delay-periods=1"],
        "--param2: delay-periods is already --param's",
    );
    refused(
        &["--param", "latency=0:1:1"],
        "--param: latency=0:1:1: unknown parameter 'latency'",
    );
    refused(
        &[
            "--param",
            "delay-periods=0",
            "--param2",
            "hall-resolution-deg=0.1",
        ],
        "--param2: hall-resolution-deg: needs the hall sensor, the sweep's sensor is ideal",
    );
    refused(
        &["--param", "drive-increments=12,48"],
        "--param: drive-increments: needs a drive sensor (drive, drive-rpm), the sweep's sensor is ideal",
    );
    refused(
        &["--param", "delay-periods=0", "--sensor", "drive"],
        "--sensor drive on --model paper-arm: sensor.drive: joint[0]",
    );
    refused(
        &["--param", "delay-periods=0", "--model", "no-such-arm"],
        "--model: 'no-such-arm' is neither a built-in model (paper-arm, paper-arm-geared) nor a file",
    );
    refused(
        &["--param", "delay-periods=0", "--threads", "0"],
        "--threads: must be ≥ 1, got 0",
    );
    refused(
        &["--param", "disturbance-nm=1", "--disturbance-hz", "-1"],
        "--disturbance-hz: must be > 0, got -1",
    );
    let out = torqued(&["sweep", "--param", "delay-periods=0", "--duration", "-1"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--duration"));
}
