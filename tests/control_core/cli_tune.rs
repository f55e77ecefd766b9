//! `torqued tune` end to end: the JSON contract, the same seed giving the same gains, the gains
//! file re-run by `reproduce --gains tuned` scoring what the tuning reported, bad input.

use std::process::Command;

fn torqued(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_torqued"))
        .args(args)
        .output()
        .unwrap()
}

const SMALL: [&str; 6] = ["--budget", "22", "--duration", "0.6", "--seed", "5"];

fn tune(controller: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec!["tune", "--controller", controller];
    args.extend_from_slice(&SMALL);
    args.extend_from_slice(extra);
    torqued(&args)
}

#[test]
fn json_has_the_documented_shape_and_the_same_seed_gives_the_same_gains() {
    let a = tune("dfontsm_sta", &["--json", "--threads", "2"]);
    assert!(a.status.success(), "{}", String::from_utf8_lossy(&a.stderr));
    let v: serde_json::Value = serde_json::from_slice(&a.stdout).unwrap();
    assert_eq!(v["controller"], "dfontsm_sta");
    let joints = v["gains"]["dfontsm_sta"]["joints"].as_array().unwrap();
    assert_eq!(joints.len(), 4);
    for key in [
        "k0",
        "delta0",
        "rho0",
        "alpha_kappa",
        "alpha",
        "lambda",
        "rho1",
        "rho3",
    ] {
        assert!(joints[2][key].as_f64().unwrap() > 0.0, "{key}");
    }
    // λ = 11 in 12 dimensions: two generations of the budget of 22.
    assert_eq!(v["runs"], 22);
    assert_eq!(v["population"], 11);
    for key in ["x", "y", "z", "distance"] {
        assert!(v["terminal_rmse_mm"][key].as_f64().unwrap() >= 0.0);
    }
    assert_eq!(v["chattering_nm"].as_array().unwrap().len(), 4);
    let objective = v["objective"].as_f64().unwrap();
    let rmse = v["terminal_rmse_mm"]["distance"].as_f64().unwrap();
    let chat: f64 = v["chattering_nm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_f64().unwrap())
        .sum::<f64>()
        / 4.0;
    // No torque limit on paper-arm: the objective is RMSE + 1 × mean chattering.
    assert!(
        (objective - rmse - chat).abs() < 1e-9,
        "{objective} vs {rmse} + {chat}"
    );
    assert_eq!(v["settings"]["seed"], 5);
    assert_eq!(v["settings"]["budget"], 22);
    // Deterministic: the same command, the same bytes; the thread count does not matter.
    let b = tune("dfontsm_sta", &["--json", "--threads", "1"]);
    assert!(b.status.success(), "{}", String::from_utf8_lossy(&b.stderr));
    assert_eq!(a.stdout, b.stdout);
    // Another seed searches elsewhere.
    let c = torqued(&[
        "tune",
        "--controller",
        "dfontsm_sta",
        "--budget",
        "22",
        "--duration",
        "0.6",
        "--seed",
        "6",
        "--json",
    ]);
    assert!(c.status.success());
    let w: serde_json::Value = serde_json::from_slice(&c.stdout).unwrap();
    assert_ne!(w["gains"], v["gains"]);
}

#[test]
fn tuned_gains_rerun_by_reproduce_give_the_objective_the_tuning_reported() {
    let dir = std::env::temp_dir().join(format!("torqued-tune-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("gains.toml");
    let out = tune("all", &["--out", file.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&file).unwrap();
    assert!(
        text.contains("[[controllers]]") && text.contains("seed = 5"),
        "{text}"
    );
    let r = torqued(&[
        "reproduce",
        "--gains",
        "tuned",
        "--tuned-file",
        file.to_str().unwrap(),
        "--json",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(v["duration_s"], 0.6);
    for id in ["dfontsm_sta", "fontsm_sta", "fontsm"] {
        let t = &v["tuned"][id];
        // Bit for bit: the gains file's floats round-trip and the simulation is deterministic.
        assert_eq!(t["objective"], t["reported_objective"], "{id}");
        assert!(v["preset"][id]["objective"].as_f64().is_some());
    }
    // The tuning kept the best candidate it saw; the start preset is one point it did not
    // necessarily see, so no order is asserted between the two.
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_committed_gains_file_reproduces_its_reported_objectives() {
    let r = torqued(&["reproduce", "--gains", "tuned", "--json"]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    for id in ["dfontsm_sta", "fontsm_sta", "fontsm"] {
        let t = &v["tuned"][id];
        assert_eq!(
            t["objective"], t["reported_objective"],
            "{id}: re-run torqued tune (README, Tuning)"
        );
    }
}

#[test]
fn bad_input_is_refused_with_the_flag_named() {
    for (args, want) in [
        (vec!["--controller", "pid"], "--controller: unknown 'pid'"),
        (
            vec!["--controller", "fontsm", "--budget", "3"],
            "budget: 3 runs is less than one generation",
        ),
        (
            vec!["--controller", "fontsm", "--model", "/nope.toml"],
            "--model: '/nope.toml' is neither",
        ),
        (
            vec!["--controller", "fontsm", "--sensor", "lidar"],
            "--sensor: unknown 'lidar'",
        ),
        (
            vec!["--controller", "fontsm", "--start", "mine"],
            "--start: unknown gain preset 'mine'",
        ),
        (
            vec!["--controller", "fontsm", "--duration", "-1"],
            "--duration: must be in (0, 3600]",
        ),
        (
            vec!["--controller", "fontsm", "--delay-periods", "40"],
            "control_delay_periods",
        ),
    ] {
        let mut a = vec!["tune"];
        a.extend(args.iter());
        let out = torqued(&a);
        assert!(!out.status.success(), "{a:?} succeeded");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{a:?}: {err}");
    }
    let out = torqued(&["reproduce", "--tuned-file", "x.toml"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--tuned-file: only with --gains tuned"));
}
