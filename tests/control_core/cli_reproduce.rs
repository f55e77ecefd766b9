//! `torqued reproduce` end to end: the JSON contract, determinism, files written, bad input.

use std::process::Command;

fn torqued(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_torqued"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn json_has_the_documented_shape_and_is_deterministic() {
    let args = ["reproduce", "--duration", "2", "--json"];
    let a = torqued(&args);
    assert!(a.status.success(), "{}", String::from_utf8_lossy(&a.stderr));
    let v: serde_json::Value = serde_json::from_slice(&a.stdout).unwrap();
    assert_eq!(v["case"], "paper-benchmark");
    assert_eq!(v["gains"], "paper-sim");
    assert_eq!(v["sensor"], "ideal");
    assert_eq!(v["duration_s"], 2.0);
    for id in ["dfontsm_sta", "fontsm_sta", "fontsm"] {
        let run = &v["runs"][id];
        for key in [
            "convergence_s",
            "chattering_nm",
            "chattering_after_1s_nm",
            "joint_rmse_deg",
            "max_abs_torque_nm",
        ] {
            assert_eq!(run[key].as_array().map(Vec::len), Some(4), "{id}.{key}");
        }
        for key in ["x", "y", "z", "distance"] {
            assert!(
                run["terminal_rmse_mm"][key].as_f64().unwrap() >= 0.0,
                "{id}.terminal_rmse_mm.{key}"
            );
        }
        // Every convergence entry is a number or null (never converged).
        for c in run["convergence_s"].as_array().unwrap() {
            assert!(c.is_null() || c.as_f64().is_some());
        }
    }
    assert_eq!(v["claims"].as_array().unwrap().len(), 3);
    // The simulator and controllers are deterministic: the same command, the same bytes.
    let b = torqued(&args);
    assert_eq!(a.stdout, b.stdout);
}

#[test]
fn tables_name_the_paper_tables_and_the_claims() {
    let out = torqued(&[
        "reproduce",
        "--duration",
        "1.5",
        "--gains",
        "paper-experiment",
        "--sensor",
        "hall",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    for t in [
        "Table 12.",
        "Table 13.",
        "Table 14.",
        "Claims of the paper on our model",
    ] {
        assert!(text.contains(t), "missing {t}:\n{text}");
    }
}

#[test]
fn out_writes_csvs_and_plots() {
    let dir = std::env::temp_dir().join(format!("torqued-reproduce-{}", std::process::id()));
    let out = torqued(&[
        "reproduce",
        "--duration",
        "0.5",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in ["dfontsm_sta.csv", "fontsm_sta.csv", "fontsm.csv"] {
        let text = std::fs::read_to_string(dir.join(f)).unwrap();
        let mut lines = text.lines();
        let header = lines.next().unwrap();
        assert!(
            header.starts_with("t_s,q_d1_rad,q1_rad,e1_rad,tau1_nm,s1,k_star1"),
            "{header}"
        );
        assert_eq!(
            lines.count(),
            501,
            "{f}: one row per 1 ms sample from 0 to 0.5 s"
        );
    }
    for f in [
        "joint_tracking.png",
        "joint_errors.png",
        "torques.png",
        "terminal_error.png",
        "terminal_path.png",
    ] {
        let bytes = std::fs::read(dir.join(f)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{f} is not a PNG");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_arguments_are_refused_with_the_flag_named() {
    let out = torqued(&["reproduce", "--duration", "-1"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--duration"));
    let out = torqued(&["reproduce", "--gains", "mine"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--gains"));
}
