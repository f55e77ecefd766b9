//! `torqued model` end to end: the binary, its JSON, and its errors.

use std::process::Command;

fn torqued(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_torqued"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn json_has_exactly_the_documented_keys_and_the_tip_at_zero() {
    let out = torqued(&["model", "--q", "0,0,0,0", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(keys, ["M", "c", "friction", "g", "tip_m"]);
    let tip: Vec<f64> = serde_json::from_value(v["tip_m"].clone()).unwrap();
    assert!((tip[0] - 0.754).abs() < 1e-12 && tip[1].abs() < 1e-12 && tip[2].abs() < 1e-12);
    assert_eq!(v["M"].as_array().unwrap().len(), 4);
}

#[test]
fn qdd_adds_the_rnea_torque_equal_to_m_qdd_plus_c_plus_g() {
    let out = torqued(&[
        "model",
        "--q",
        "0.1,-0.2,0.3,0.4",
        "--qd",
        "1,0,-1,0.5",
        "--qdd",
        "0,1,-2,0",
        "--json",
    ]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let m: Vec<Vec<f64>> = serde_json::from_value(v["M"].clone()).unwrap();
    let c: Vec<f64> = serde_json::from_value(v["c"].clone()).unwrap();
    let g: Vec<f64> = serde_json::from_value(v["g"].clone()).unwrap();
    let tau: Vec<f64> = serde_json::from_value(v["tau"].clone()).unwrap();
    let qdd = [0.0, 1.0, -2.0, 0.0];
    for i in 0..4 {
        let mq: f64 = (0..4).map(|j| m[i][j] * qdd[j]).sum();
        assert!((tau[i] - (mq + c[i] + g[i])).abs() < 1e-9);
    }
    let f: Vec<f64> = serde_json::from_value(v["friction"].clone()).unwrap();
    assert_eq!(f, [2.25, 0.0, -0.225, 1.75]);
}

#[test]
fn model_file_gives_the_same_numbers_as_the_preset() {
    let a = torqued(&["model", "--q", "0.3,0.2,0.1,0", "--json"]);
    let file = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/paper-arm.toml");
    let b = torqued(&["model", "--model", file, "--q", "0.3,0.2,0.1,0", "--json"]);
    assert!(b.status.success(), "{}", String::from_utf8_lossy(&b.stderr));
    assert_eq!(a.stdout, b.stdout);
}

#[test]
fn bad_input_gets_a_precise_message_and_a_failure_code() {
    let out = torqued(&["model", "--q", "0,0,0"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--q: expected 4 values"));
    let out = torqued(&["model", "--q", "0,0,0,NaN"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a finite number"));
    let out = torqued(&["model", "--preset", "nope", "--q", "0,0,0,0"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown model 'nope'"));
    let dir = std::env::temp_dir().join(format!("torqued-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/paper-arm.toml"
    ))
    .unwrap();
    std::fs::write(&bad, text.replacen("mass_kg = 7.01649", "mass_kg = 0.0", 1)).unwrap();
    let out = torqued(&["model", "--model", bad.to_str().unwrap(), "--q", "0,0,0,0"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.toml:") && err.contains("joint[1].mass_kg: must be > 0"),
        "{err}"
    );
}
